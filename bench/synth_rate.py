"""Rendering rate of the synthetic sequence renderer on one core.

Prints JSON ``{"fps": ..., "cpu_fps": ..., "width": ..., "height": ...}``: frames per second of one camera's
render (image and depth) over a short drive, scene setup excluded.

    python bench/synth_rate.py [--width 1241] [--height 376] [--frames 40] [--seed 0]
"""

from __future__ import annotations

import argparse
import json

from deepvo.runtime.synth.world import KITTI_INTRINSICS, measure_render_rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=KITTI_INTRINSICS.width)
    parser.add_argument("--height", type=int, default=KITTI_INTRINSICS.height)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rate = measure_render_rate(width=args.width, height=args.height, frames=args.frames, seed=args.seed)
    print(json.dumps(rate))


if __name__ == "__main__":
    main()
