"""Make docs/views.md's figures: the vo-eval map, the flow preview and a debug-video frame, from real runs.

    .venv/bin/python docs/make_view_figures.py           # the shipped model, on ../shared/data

It runs the installed vo-run and vo-eval (beside this interpreter): vo-run on the KITTI 06 clip,
scored by vo-eval --map against its ground truth (headless Chromium screenshots the page, offline:
no tiles), and vo-run --flow-preview --debug-video on the dash video, of which one frame is kept.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
from make_figures import CHROMIUM_FLAGS  # the README figures' script, beside this one

DOCS = Path(__file__).resolve().parent
REPO = DOCS.parent
DATA = REPO.parent / "shared" / "data"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", type=Path, default=DATA / "kitti_clip")
    parser.add_argument("--video", type=Path, default=DATA / "video" / "solidWhiteRight.mp4")
    parser.add_argument("--model", help="exported model folder (default: vo-run's own choice)")
    parser.add_argument(
        "--origin", default="49.049526,8.396598"
    )  # KITTI's first drive start, as the tutorial
    parser.add_argument("--heading", default="350")
    parser.add_argument("--frame", type=int, default=100, help="the debug video's frame to keep")
    parser.add_argument("--size", default="1000,700", help="map screenshot WIDTH,HEIGHT in pixels")
    args = parser.parse_args()
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit("make_view_figures: chromium is not installed (apt-get install chromium)")
    bin_dir = Path(sys.executable).parent
    model = ["--model", args.model] if args.model else []
    outputs = DOCS / "eval_map.png", DOCS / "flow_preview.png", DOCS / "debug_frame.png"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sequence = args.kitti / "sequences" / "06"
        subprocess.run([bin_dir / "vo-run", sequence, *model, "--out", tmp / "kitti"], check=True)
        page = tmp / "eval.html"
        subprocess.run(
            [bin_dir / "vo-eval", "--gt", args.kitti / "poses" / "06.txt", "--pred", tmp / "kitti.kitti.txt"]
            + ["--origin", args.origin, "--heading", args.heading, "--map", page],
            check=True,
        )
        subprocess.run(
            [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={tmp / 'profile'}", f"--window-size={args.size}"]
            + [f"--screenshot={outputs[0]}", page.as_uri()],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        video = tmp / "debug.mp4"
        subprocess.run(
            [bin_dir / "vo-run", args.video, *model, "--out", tmp / "dash"]
            + ["--flow-preview", outputs[1], "--debug-video", video],
            check=True,
        )
        capture = cv2.VideoCapture(str(video))
        capture.set(cv2.CAP_PROP_POS_FRAMES, args.frame)
        grabbed, image = capture.read()
        capture.release()
        if not grabbed:
            sys.exit(f"make_view_figures: the debug video has no frame {args.frame}")
        cv2.imwrite(str(outputs[2]), image)
    print("make_view_figures: wrote " + ", ".join(str(p) for p in outputs))


if __name__ == "__main__":
    main()
