"""Rendering rate of the synthetic sequence renderer on one core.

Prints JSON ``{"fps": ..., "cpu_fps": ..., "width": ..., "height": ...}``: frames per second of one camera's
render (image and depth) over a short drive, scene setup excluded.

    python bench/synth_rate.py [--width 1241] [--height 376] [--frames 40] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import time

import cv2

from deepvo.runtime.camera.intrinsics import KITTI_INTRINSICS
from deepvo.runtime.synth.city import make_sequence
from deepvo.runtime.synth.render import Renderer


def measure_render_rate(*, width: int = 1241, height: int = 376, frames: int = 40, seed: int = 0) -> dict:
    """Frames per second of :meth:`Renderer.render` on one core over a short drive, setup excluded.

    ``fps`` is by the wall clock; ``cpu_fps`` by this process's CPU time, which a machine busy
    with other work inflates less (the renderer is single-threaded once OpenCV is held to one).
    """
    seq = make_sequence(seed=seed, sequence="bench", frames=frames)
    renderer = Renderer(scene=seq.scene, intrinsics=KITTI_INTRINSICS.scaled(width=width, height=height))
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        renderer.render(seq.poses_world_cam[0])
        wall, cpu = time.perf_counter(), time.process_time()
        for T_world_cam in seq.poses_world_cam:
            renderer.render(T_world_cam)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        cv2.setNumThreads(threads)
    return {"fps": frames / wall, "cpu_fps": frames / cpu, "width": width, "height": height}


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
