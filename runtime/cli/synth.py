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


@app.command()
@reports_errors("vo-synth")
def synth(
    out: Annotated[Path, typer.Argument(help="Output folder (created if missing).", show_default=False)],
    sequences: Annotated[
        str | None,
        typer.Option(
            "--sequences",
            help="Comma-separated sequence names, e.g. 00,01 [default: 00; with --poses the file's name].",
            show_default=False,
        ),
    ] = None,
    frames: Annotated[
        int | None,
        typer.Option(
            "--frames",
            help=f"Frames per sequence (10 Hz), at least 2 [default: {DEFAULT_FRAMES}; with --poses all from --start].",
            show_default=False,
        ),
    ] = None,
    poses: Annotated[
        Path | None,
        typer.Option(
            "--poses",
            help="Drive along this KITTI pose file (camera 0), in a world built around it.",
            show_default=False,
        ),
    ] = None,
    start: Annotated[int, typer.Option("--start", help="With --poses: the first pose used.")] = 0,
    seed: Annotated[int, typer.Option("--seed", help="With each sequence name, fixes its world.")] = 0,
    width: Annotated[
        int | None,
        typer.Option(
            "--width",
            help=f"Image width; intrinsics scale with it [default: {KITTI_INTRINSICS.width}; "
            f"--dashcam {DASHCAM.width}].",
            show_default=False,
        ),
    ] = None,
    height: Annotated[
        int | None,
        typer.Option(
            "--height",
            help=f"Image height; intrinsics scale with it [default: {KITTI_INTRINSICS.height}; "
            f"--dashcam {DASHCAM.height}].",
            show_default=False,
        ),
    ] = None,
    video: Annotated[
        bool, typer.Option("--video", help="Also write OUT/videos/XX.mp4 (camera 2, 10 fps).")
    ] = False,
    flow: Annotated[
        bool, typer.Option("--flow", help="Also write exact camera-0 flow per frame pair.")
    ] = False,
    randomize: Annotated[
        bool,
        typer.Option(
            "--randomize",
            help="Give each sequence its own camera look: exposure, gamma, tint, vignetting, "
            "motion blur, noise, JPEG artefacts (always on the video, on the images for some).",
        ),
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress on stderr.")] = False,
    dashcam: Annotated[
        bool,
        typer.Option(
            "--dashcam",
            help="A dashcam drive instead: a curving US highway at speed through a tilted, distorting lens.",
        ),
    ] = False,
    fps: Annotated[float, typer.Option("--fps", help="--dashcam: frame rate.")] = DASHCAM.fps,
    hfov: Annotated[
        float, typer.Option("--hfov", help="--dashcam: horizontal field of view of the pinhole K, degrees.")
    ] = DASHCAM.hfov_deg,
    pitch: Annotated[
        float, typer.Option("--pitch", help="--dashcam: camera pitched down from the road, degrees.")
    ] = DASHCAM.pitch_down_deg,
    roll: Annotated[
        float, typer.Option("--roll", help="--dashcam: camera roll, degrees (+: image right side down).")
    ] = DASHCAM.roll_deg,
    camera_height: Annotated[
        float, typer.Option("--camera-height", help="--dashcam: camera over the road, metres.")
    ] = DASHCAM.camera_height_m,
    speed: Annotated[float, typer.Option("--speed", help="--dashcam: speed, m/s.")] = DASHCAM.speed_mps,
    curve_radius: Annotated[
        float, typer.Option("--curve-radius", help="--dashcam: tightest curve, metres (inf: straight).")
    ] = DASHCAM.min_curve_radius_m,
    distortion: Annotated[
        str,
        typer.Option(
            "--distortion", help="--dashcam: OpenCV radial k1,k2,k3, or 'udacity' (-0.267,0.103,-0.196)."
        ),
    ] = ",".join(str(k) for k in DASHCAM.distortion),
    codec: Annotated[
        str,
        typer.Option("--codec", help=f"--dashcam --video: {' or '.join(VIDEO_CODECS)} (h264 needs ffmpeg)."),
    ] = VIDEO_CODECS[0],
) -> None:
    """Render synthetic driving sequences in the KITTI odometry layout and print their folders.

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
    width, set-back, open stretches, clutter, vehicles and textures are drawn per sequence.
    """
    if poses is None and start != 0:
        raise InputError("--start needs --poses")
    if dashcam:
        if poses is not None or flow or randomize:
            raise InputError(
                "--dashcam draws its own road and look; it takes no --poses, --flow or --randomize"
            )
        config = DashcamConfig(
            frames=DASHCAM.frames if frames is None else frames,
            fps=fps,
            width=DASHCAM.width if width is None else width,
            height=DASHCAM.height if height is None else height,
            hfov_deg=hfov,
            pitch_down_deg=pitch,
            roll_deg=roll,
            camera_height_m=camera_height,
            speed_mps=speed,
            min_curve_radius_m=curve_radius,
            distortion=parse_distortion(distortion),
            seed=seed,
        )
        for name in parse_sequences("00" if sequences is None else sequences):
            drive = render_dashcam(
                out, config=config, name=name, video=codec if video else None, progress=not quiet
            )
            typer.echo(str(drive.sequence_dir))
        return
    path = None if poses is None else load_path(poses, start=start, frames=frames)
    default_name = "00" if poses is None else poses.stem
    written = generate_dataset(
        out,
        sequences=parse_sequences(default_name if sequences is None else sequences),
        frames=DEFAULT_FRAMES if frames is None else frames,
        path_poses=path,
        randomize=randomize,
        seed=seed,
        width=KITTI_INTRINSICS.width if width is None else width,
        height=KITTI_INTRINSICS.height if height is None else height,
        video=video,
        flow=flow,
        progress=not quiet,
    )
    for seq_dir in written:
        typer.echo(str(seq_dir))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
