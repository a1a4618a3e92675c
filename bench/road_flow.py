"""Road-flow bench: how much of the road's true motion DIS reads, on the real KITTI 06 clip and on synthetic asphalt.

The shipped model's head sees only DIS flow, so a road that DIS reads shorter on real frames than
on the synthetic ones it trained on reads as a slower car. This measures that gap where it is
plain: the road just ahead (rows 104-127, columns 100-283 of 384x128, below the kerbs on the
clip), on moving pairs, as the median of DIS's flow length over the median of the true one.

* Real: the KITTI 06 clip through vo-run's preprocessing (squashed to 384x128, its own calib
  scaled with it); the true flow is that of a flat road 1.65 m below the camera (KITTI's mounting)
  moved by the ground-truth poses.
* Synthetic: four of the shipped model's own training drives, rendered again exactly as
  ``models/recipes/pretrained.sh`` renders them (``vo-synth --poses --randomize --seed 15`` at
  384x128, same names and stretches of KITTI 00, 02, 05 and 08: same world, same camera look), now
  with the renderer's exact flow as the truth.

The clip is a test: nothing is fitted to it::

    python bench/road_flow.py --out bench/results/road_flow.json
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import typer
from common import KITTI_CLIP, SHARED_DATA, command_line, machine, machine_load, write_report

from deepvo.runtime.camera.calibration import read_calibration
from deepvo.runtime.camera.intrinsics import CameraIntrinsics
from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.model.flow_dis import DisFlow
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.motion.scale import KITTI_CAMERA_HEIGHT_M
from deepvo.runtime.poses.formats import read_kitti_poses
from deepvo.runtime.poses.se3 import invert
from deepvo.runtime.sources.kitti import list_images
from deepvo.runtime.synth import generate_dataset, load_path

app = make_app(__doc__)
WIDTH, HEIGHT = 384, 128  # the shipped model's
ROWS, COLS = slice(104, 128), slice(100, 284)  # the road just ahead of the car
MOVING_M = 0.3  # pairs that move less are left out: their road flow is a few tenths of a pixel
# The recipe's first stretch of four training trajectories: name -> (trajectory, first pose).
TRAINING_DRIVES = {
    "t00_0365": ("00", 365),
    "t02_0375": ("02", 375),
    "t05_0326": ("05", 326),
    "t08_0392": ("08", 392),
}
FRAMES = 150  # the recipe's
SYNTH_SEED = 15  # the recipe's


def dis_over_true(dis_flow: np.ndarray, true_flow: np.ndarray) -> float:
    """Median DIS flow length over median true flow length in the road window; (2, H, W) each."""
    dis_len = np.hypot(*dis_flow[:, ROWS, COLS])
    true_len = np.hypot(*true_flow[:, ROWS, COLS])
    valid = np.isfinite(true_len)
    return float(np.median(dis_len[valid]) / np.median(true_len[valid]))


def plane_flow(T_curr_prev: np.ndarray, camera: CameraIntrinsics, height_m: float) -> np.ndarray:
    """(2, H, W) flow of a flat road ``height_m`` below the previous camera, NaN above the horizon."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    y = (v - camera.cy) / camera.fy  # the ray's downward slope; the road is where it is positive
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(y > 1e-3, height_m / y, np.nan)
    X_prev = np.stack([(u - camera.cx) / camera.fx * z, np.full_like(z, height_m), z], axis=-1)  # (H, W, 3)
    X_curr = X_prev @ T_curr_prev[:3, :3].T + T_curr_prev[:3, 3]
    u2 = camera.fx * X_curr[..., 0] / X_curr[..., 2] + camera.cx
    v2 = camera.fy * X_curr[..., 1] / X_curr[..., 2] + camera.cy
    return np.stack([u2 - u, v2 - v])


def summarise(ratios: list[float], speeds_m: list[float]) -> dict[str, Any]:
    return {
        "pairs": len(ratios),
        "step_m_median": float(np.median(speeds_m)),
        "dis_over_true_median": float(np.median(ratios)),
        "dis_over_true_p25_p75": [float(np.percentile(ratios, 25)), float(np.percentile(ratios, 75))],
    }


def real_clip() -> dict[str, Any]:
    seq = KITTI_CLIP / "sequences" / "06"
    images = list_images(seq / "image_0")
    poses = read_kitti_poses(KITTI_CLIP / "poses" / "06.txt")
    first = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
    camera = (
        read_calibration(seq / "calib.txt", camera=0)
        .resolve(width=first.shape[1], height=first.shape[0])
        .scaled(width=WIDTH, height=HEIGHT)
    )
    dis = DisFlow(preset="medium")
    grays = [
        dis.gray(preprocess_frame(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), width=WIDTH, height=HEIGHT))
        for p in images
    ]
    ratios, speeds = [], []
    for k in range(len(images) - 1):
        T_curr_prev = invert(poses[k + 1]) @ poses[k]
        step = float(np.linalg.norm(T_curr_prev[:3, 3]))
        if step < MOVING_M:
            continue
        flow = dis.flow_gray(grays[k], grays[k + 1])
        ratios.append(dis_over_true(flow, plane_flow(T_curr_prev, camera, KITTI_CAMERA_HEIGHT_M)))
        speeds.append(step)
    return {"source": "KITTI 06 clip, camera 0, frames 0-50", **summarise(ratios, speeds)}


def training_drive(name: str, workdir: Path) -> dict[str, Any]:
    trajectory, start = TRAINING_DRIVES[name]
    poses = load_path(SHARED_DATA / "kitti_gt_poses" / f"{trajectory}.txt", start=start, frames=FRAMES)
    (seq,) = generate_dataset(
        workdir,
        sequences=[name],
        frames=FRAMES,
        seed=SYNTH_SEED,
        width=WIDTH,
        height=HEIGHT,
        flow=True,
        randomize=True,
        path_poses=poses,
    )
    dis = DisFlow(preset="medium")
    grays = [
        dis.gray(preprocess_frame(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), width=WIDTH, height=HEIGHT))
        for p in list_images(seq / "image_0")
    ]
    ratios, speeds = [], []
    for k in range(FRAMES - 1):
        step = float(np.linalg.norm((invert(poses[k + 1]) @ poses[k])[:3, 3]))
        if step < MOVING_M:
            continue
        true = np.load(seq / "flow_0" / f"{k:06d}.npy")
        ratios.append(dis_over_true(dis.flow_gray(grays[k], grays[k + 1]), true))
        speeds.append(step)
    return {
        "source": f"synthetic training drive {name}: KITTI {trajectory} poses {start}-{start + FRAMES - 1}",
        **summarise(ratios, speeds),
    }


@app.command()
@reports_errors("road_flow.py")
def main(
    out: Annotated[Path, typer.Option("--out", help="Write the JSON report here.")] = Path(
        "build/bench/road_flow.json"
    ),
) -> None:
    """Measure DIS's share of the road's true flow, real against synthetic asphalt."""
    t0 = time.perf_counter()
    load_before = machine_load()
    real = real_clip()
    with tempfile.TemporaryDirectory() as workdir:
        rows = [training_drive(name, Path(workdir)) for name in TRAINING_DRIVES]
    lines = [
        "| road | pairs | step m (median) | DIS ÷ true road flow (median) | p25-p75 |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, r in [("real KITTI 06 clip", real)] + [
        (f"synthetic {name}", r) for name, r in zip(TRAINING_DRIVES, rows)
    ]:
        p25, p75 = r["dis_over_true_p25_p75"]
        lines.append(
            f"| {name} | {r['pairs']} | {r['step_m_median']:.2f} | {r['dis_over_true_median']:.3f} | "
            f"{p25:.3f}-{p75:.3f} |"
        )
    report = {
        "bench": "road_flow",
        "command": command_line(),
        "setup": {
            "size": [WIDTH, HEIGHT],
            "window_rows_cols": [[ROWS.start, ROWS.stop], [COLS.start, COLS.stop]],
            "dis_preset": "medium",
            "moving_m": MOVING_M,
            "synthetic_seed": SYNTH_SEED,
            "synthetic_frames": FRAMES,
        },
        "results": {"real": real, "synthetic": rows},
        "seconds": time.perf_counter() - t0,
        "machine": machine(),
        "load": {"before": load_before, "after": machine_load()},
        "tables_markdown": "\n".join(lines),
    }
    write_report(out, report)
    print(report["tables_markdown"])


if __name__ == "__main__":
    app()
