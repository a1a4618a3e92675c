"""Make the README's "Look at it" figures: a vo-run map screenshot and the run plot, from a real run.

    .venv/bin/python docs/make_figures.py            # the demo's held-out video (after `make demo`)
    .venv/bin/python docs/make_figures.py --source ../shared/data/kitti_clip/sequences/06

It runs the installed vo-run (beside this interpreter) with --map and --plot, then has headless
Chromium screenshot the map. This machine has no network, so the screenshot shows what the map
looks like offline: the track, markers and scale bar on a plain background, without tiles.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

DOCS = Path(__file__).resolve().parent
REPO = DOCS.parent
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", default=str(REPO / "build" / "demo" / "data" / "videos" / "04.mp4"))
    parser.add_argument("--model", default=str(REPO / "build" / "demo" / "model"))  # make demo's model
    # The Makefile's demo origin and heading (KITTI 05's start, as in the seed tutorial).
    parser.add_argument("--origin", default="49.049526,8.396598")
    parser.add_argument("--heading", default="350")
    parser.add_argument("--map-png", type=Path, default=DOCS / "run_map.png")
    parser.add_argument("--plot-png", type=Path, default=DOCS / "run_plot.png")
    parser.add_argument("--size", default="1000,700", help="screenshot WIDTH,HEIGHT in pixels")
    args = parser.parse_args()
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit("make_figures: chromium is not installed (apt-get install chromium)")
    vo_run = Path(sys.executable).with_name("vo-run")
    with tempfile.TemporaryDirectory() as tmp:
        page = Path(tmp) / "run.html"
        subprocess.run(
            [vo_run, args.source, "--model", args.model, "--out", Path(tmp) / "run", "--origin", args.origin]
            + ["--heading", args.heading, "--map", page, "--plot", args.plot_png, "--motion", "deepvo"],
            check=True,
        )
        subprocess.run(
            [
                chromium,
                *CHROMIUM_FLAGS,
                f"--user-data-dir={Path(tmp) / 'profile'}",
                f"--window-size={args.size}",
            ]
            + [f"--screenshot={args.map_png.resolve()}", page.as_uri()],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    print(f"make_figures: wrote {args.map_png} and {args.plot_png}")


if __name__ == "__main__":
    main()
