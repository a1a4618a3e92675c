"""``vo-synth``: write synthetic driving sequences in the KITTI odometry layout."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..core.camera import KITTI_INTRINSICS
from ..core.errors import InputError
from ..synth import generate_dataset, load_path
from .common import make_app, reports_errors

app = make_app("Render synthetic KITTI-format driving sequences.")
DEFAULT_FRAMES = 300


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
        int, typer.Option("--width", help="Image width; intrinsics scale with it.")
    ] = KITTI_INTRINSICS.width,
    height: Annotated[
        int, typer.Option("--height", help="Image height; intrinsics scale with it.")
    ] = KITTI_INTRINSICS.height,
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
) -> None:
    """Render synthetic driving sequences in the KITTI odometry layout and print their folders.

    OUT/sequences/XX/: image_0/NNNNNN.png (camera 0, gray), image_2/NNNNNN.png (camera 2, colour),
    calib.txt (P0..P3), times.txt (10 Hz). OUT/poses/XX.txt: camera-0 poses.

    --video: OUT/videos/XX.mp4, camera 2 at 10 fps ('mp4v', size rounded down to even).

    --flow: OUT/sequences/XX/flow_0/NNNNNN.npy, camera-0 flow from frame N to N+1 as (2, H, W)
    float32 (dx, dy), NaN where there is none (sky, leaving the image, occluded).

    --poses FILE: the camera drives along FILE's poses from --start for --frames frames, and
    OUT/poses/XX.txt holds exactly those poses, re-based so the first is the identity (as it
    already is at KITTI's frame 0). Each sequence name gets its own world along the path: road
    width, set-back, open stretches, clutter, vehicles and textures are drawn per sequence.
    """
    if poses is None and start != 0:
        raise InputError("--start needs --poses")
    path = None if poses is None else load_path(poses, start=start, frames=frames)
    default_name = "00" if poses is None else poses.stem
    written = generate_dataset(
        out,
        sequences=parse_sequences(default_name if sequences is None else sequences),
        frames=DEFAULT_FRAMES if frames is None else frames,
        path_poses=path,
        randomize=randomize,
        seed=seed,
        width=width,
        height=height,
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
