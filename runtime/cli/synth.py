"""``vo-synth``: write synthetic driving sequences in the KITTI odometry layout."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..camera.intrinsics import KITTI_INTRINSICS
from ..errors import InputError
from ..synth import generate_dataset, load_path
from ..synth.dashcam import UDACITY_DISTORTION, VIDEO_CODECS, DashcamConfig, render_dashcam
from .common import make_app, reports_errors

app = make_app("Render synthetic KITTI-format driving sequences.")
DEFAULT_FRAMES = 300
DASHCAM = DashcamConfig()  # --dashcam's defaults

COMMAND_HELP = """Render synthetic driving sequences in the KITTI odometry layout and print their folders.

OUT/sequences/XX/: image_0/NNNNNN.png (camera 0, gray), image_2/NNNNNN.png (camera 2, colour),
calib.txt (P0..P3), times.txt (10 Hz). OUT/poses/XX.txt: camera-0 poses.

--video: OUT/videos/XX.mp4, camera 2 at 10 fps ('mp4v', size rounded down to even).

--flow: OUT/sequences/XX/flow_0/NNNNNN.npy, camera-0 flow from frame N to N+1 as (2, H, W)
float32 (dx, dy), NaN where there is none (sky, leaving the image, occluded).

--dashcam: OUT/sequences/XX/ gets image_0 (gray, as the lens gives it), calib.txt (P0 = [K | 0]),
calib.yaml (OpenCV: camera_matrix, distortion_coefficients), camera.json, truth.json (what the
poses mean; the true pitch, roll, height and speed) and times.txt; OUT/poses/XX.txt the camera's
own poses; --video OUT/videos/XX.mp4 in colour ([default: h264] via ffmpeg's libx264).

--poses FILE: the camera drives along FILE's poses from --start for --frames frames, and
OUT/poses/XX.txt holds exactly those poses, re-based so the first is the identity (as it
already is at KITTI's frame 0). Each sequence name gets its own world along the path: road
width, set-back, open stretches, clutter, vehicles and textures are drawn per sequence."""


def _option(flag: str, help: str, *, show_default: bool = True):
    return typer.Option(flag, help=help, show_default=show_default)


DEFAULT_DISTORTION = ",".join(str(k) for k in DASHCAM.distortion)

# The flags. One whose default depends on the mode says it in its help, where typer shows the others'.
Out = Annotated[Path, typer.Argument(help="Output folder (created if missing).", show_default=False)]
Sequences = Annotated[
    str | None,
    _option(
        "--sequences",
        "Comma-separated sequence names, e.g. 00,01. [default: 00; with --poses the file's name]",
        show_default=False,
    ),
]
Frames = Annotated[
    int | None,
    _option(
        "--frames",
        f"Frames per sequence (10 Hz), at least 2. [default: {DEFAULT_FRAMES}; "
        "with --poses all from --start]",
        show_default=False,
    ),
]
Poses = Annotated[
    Path | None,
    _option(
        "--poses",
        "Drive along this KITTI pose file (camera 0), in a world built around it.",
        show_default=False,
    ),
]
Start = Annotated[int, _option("--start", "With --poses: the first pose used.")]
Seed = Annotated[int, _option("--seed", "With each sequence name, fixes its world.")]
Width = Annotated[
    int | None,
    _option(
        "--width",
        f"Image width; intrinsics scale with it. [default: {KITTI_INTRINSICS.width}; "
        f"--dashcam {DASHCAM.width}]",
        show_default=False,
    ),
]
Height = Annotated[
    int | None,
    _option(
        "--height",
        f"Image height; intrinsics scale with it. [default: {KITTI_INTRINSICS.height}; "
        f"--dashcam {DASHCAM.height}]",
        show_default=False,
    ),
]
Video = Annotated[bool, _option("--video", "Also write OUT/videos/XX.mp4 (camera 2, 10 fps).")]
Flow = Annotated[bool, _option("--flow", "Also write exact camera-0 flow per frame pair.")]
Randomize = Annotated[
    bool,
    _option(
        "--randomize",
        "Give each sequence its own camera look: exposure, gamma, tint, vignetting, "
        "motion blur, noise, JPEG artefacts (always on the video, on the images for some).",
    ),
]
Quiet = Annotated[bool, _option("--quiet", "No progress on stderr.")]
Dashcam = Annotated[
    bool,
    _option(
        "--dashcam",
        "A dashcam drive instead: a curving US highway at speed through a tilted, distorting lens.",
    ),
]
Fps = Annotated[float, _option("--fps", "--dashcam: frame rate.")]
Hfov = Annotated[float, _option("--hfov", "--dashcam: horizontal field of view of the pinhole K, degrees.")]
Pitch = Annotated[float, _option("--pitch", "--dashcam: camera pitched down from the road, degrees.")]
Roll = Annotated[float, _option("--roll", "--dashcam: camera roll, degrees (+: image right side down).")]
CameraHeight = Annotated[float, _option("--camera-height", "--dashcam: camera over the road, metres.")]
Speed = Annotated[float, _option("--speed", "--dashcam: speed, m/s.")]
CurveRadius = Annotated[
    float, _option("--curve-radius", "--dashcam: tightest curve, metres (inf: straight).")
]
Distortion = Annotated[
    str, _option("--distortion", "--dashcam: OpenCV radial k1,k2,k3, or 'udacity' (-0.267,0.103,-0.196).")
]
Codec = Annotated[
    str, _option("--codec", f"--dashcam --video: {' or '.join(VIDEO_CODECS)} (h264 needs ffmpeg).")
]


def parse_distortion(text: str) -> tuple[float, float, float]:
    """'k1,k2,k3' or 'udacity' -> OpenCV's radial coefficients."""
    if text.strip().lower() == "udacity":
        return UDACITY_DISTORTION
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise InputError(
            f"bad --distortion {text!r}; expected k1,k2,k3 like -0.267,0.103,-0.196 or 'udacity'"
        )
    return values


def parse_sequences(text: str) -> list[str]:
    """'00,01' -> ['00', '01']; names are checked by the generator."""
    names = [name.strip() for name in text.split(",")]
    if not text.strip() or any(not name for name in names):
        raise InputError(f"bad --sequences {text!r}; expected comma-separated names like 00,01")
    return names


@app.command(help=COMMAND_HELP)
@reports_errors("vo-synth")
def synth(
    out: Out,
    sequences: Sequences = None,
    frames: Frames = None,
    poses: Poses = None,
    start: Start = 0,
    seed: Seed = 0,
    width: Width = None,
    height: Height = None,
    video: Video = False,
    flow: Flow = False,
    randomize: Randomize = False,
    quiet: Quiet = False,
    dashcam: Dashcam = False,
    fps: Fps = DASHCAM.fps,
    hfov: Hfov = DASHCAM.hfov_deg,
    pitch: Pitch = DASHCAM.pitch_down_deg,
    roll: Roll = DASHCAM.roll_deg,
    camera_height: CameraHeight = DASHCAM.camera_height_m,
    speed: Speed = DASHCAM.speed_mps,
    curve_radius: CurveRadius = DASHCAM.min_curve_radius_m,
    distortion: Distortion = DEFAULT_DISTORTION,
    codec: Codec = VIDEO_CODECS[0],
) -> None:
    """Render the sequences the flags ask for and print their folders."""
    if poses is None and start != 0:
        raise InputError("--start needs --poses")
    if dashcam and (poses is not None or flow or randomize):
        raise InputError("--dashcam draws its own road and look; it takes no --poses, --flow or --randomize")
    if dashcam:
        config = DashcamConfig(
            frames=DASHCAM.frames if frames is None else frames, fps=fps, seed=seed,
            width=DASHCAM.width if width is None else width,
            height=DASHCAM.height if height is None else height,
            hfov_deg=hfov, pitch_down_deg=pitch, roll_deg=roll, camera_height_m=camera_height,
            speed_mps=speed, min_curve_radius_m=curve_radius, distortion=parse_distortion(distortion),
        )  # fmt: skip
        for name in parse_sequences("00" if sequences is None else sequences):
            drive = render_dashcam(
                out, config=config, name=name, video=codec if video else None, progress=not quiet
            )
            typer.echo(str(drive.sequence_dir))
        return
    path = None if poses is None else load_path(poses, start=start, frames=frames)
    default_name = "00" if poses is None else poses.stem
    written = generate_dataset(
        out, sequences=parse_sequences(default_name if sequences is None else sequences),
        frames=DEFAULT_FRAMES if frames is None else frames, path_poses=path, randomize=randomize, seed=seed,
        width=KITTI_INTRINSICS.width if width is None else width,
        height=KITTI_INTRINSICS.height if height is None else height,
        video=video, flow=flow, progress=not quiet,
    )  # fmt: skip
    for seq_dir in written:
        typer.echo(str(seq_dir))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
