"""Make docs/road_scale.md's figures from a dash video: why plain correlation reads "no motion", and the run's scale.

    .venv/bin/python docs/make_road_figures.py                       # ../shared/data/video/solidWhiteRight.mp4
    .venv/bin/python docs/make_road_figures.py --video drive.mp4 --pair 40

It needs matplotlib (``pip install 'deepvo[plot]'``). Figure 1 scores one pair of the video over
the distance driven, tau (camera heights), through the road-plane homography the run uses, once
on plain intensity and once on the gradient along the lines through the focus of expansion;
figure 2 is vo-run's per-frame step length with its scale provenance (the CSV's scale column).
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from deepvo import track
from deepvo.runtime.model.flow_dis import gray_u8
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.motion.epipolar import estimate_two_view, texture_score
from deepvo.runtime.motion.road import RoadFootprint, radial_gradient

DOCS = Path(__file__).resolve().parent
REPO = DOCS.parent
DASH = REPO.parent / "shared" / "data" / "video" / "solidWhiteRight.mp4"
COLOURS = {"ground": "tab:green", "carried": "tab:olive", "head": "tab:red", "none": "tab:grey"}


def pair_scores(video: Path, pair: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tau grid and the footprint's correlation at each tau, on intensity and on the radial gradient."""
    captured = {}

    def keep(frame, record, flow):
        if frame.index in (pair - 1, pair):
            captured[frame.index] = (frame.image, flow)

    poses = track(str(video), max_frames=pair + 1, on_warning=lambda message: None, observer=keep)
    for _ in poses:
        pass
    # The run's own camera, learnt road normal and this pair's rotation and direction.
    estimator = poses.estimator
    camera, attitude = estimator.tracking_camera, estimator.attitude
    images = [estimator.tracking.image(None, captured[k][0]) for k in (pair - 1, pair)]
    footprint = RoadFootprint(camera=camera, normal=attitude.normal, config=estimator.road)
    previous = preprocess_frame(captured[pair - 1][0], width=estimator.width, height=estimator.height)
    two_view = estimate_two_view(
        captured[pair][1][0], estimator.camera, texture=texture_score(gray_u8(previous))
    )
    R = two_view.R_prev_curr.T  # X_curr = R X_prev + t
    t = -R @ two_view.t_prev_curr_unit
    foe = camera.K @ attitude.travel_direction
    gradients = [radial_gradient(image, foe[:2] / foe[2]) for image in images]
    taus = np.linspace(0.0, 1.5, 61)
    K = camera.K
    mask = footprint.mask
    out = []
    for prev, curr in ((images[0], images[1]), (gradients[0], gradients[1])):
        scores = []
        for tau in taus:
            H = K @ (R + tau * np.outer(t, attitude.normal)) @ np.linalg.inv(K)
            warped = cv2.warpPerspective(
                curr,
                H,
                (camera.width, camera.height),
                flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR,
                borderValue=np.nan,
            )
            valid = mask & np.isfinite(warped)
            a, b = prev[valid] - prev[valid].mean(), warped[valid] - warped[valid].mean()
            scores.append(float(a @ b / np.sqrt((a @ a) * (b @ b))))
        out.append(np.array(scores))
    return taus, out[0], out[1]


def run_steps(video: Path, work: Path) -> list[dict]:
    """vo-run's rows for the video (default options), through the installed command."""
    vo_run = Path(sys.executable).with_name("vo-run")
    subprocess.run([str(vo_run), str(video), "--out", str(work / "run")], check=True, capture_output=True)
    return list(csv.DictReader((work / "run.csv").open()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--video", type=Path, default=DASH)
    parser.add_argument(
        "--pair", type=int, default=40, help="the frame whose pair with the one before is scored"
    )
    parser.add_argument("--out", type=Path, default=DOCS)
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus, plain, radial = pair_scores(args.video, args.pair)
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.plot(taus, plain, label="intensity")
    ax.plot(taus, radial, label="gradient along the lines through the focus of expansion")
    ax.set_xlabel("distance driven in the pair, camera heights (tau)")
    ax.set_ylabel("correlation over the road")
    ax.set_title(f"{args.video.name}, frames {args.pair - 1}-{args.pair}")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "road_pair_scores.png", dpi=110)

    with tempfile.TemporaryDirectory() as tmp:
        rows = run_steps(args.video, Path(tmp))
    xyz = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows])
    steps = np.r_[0.0, np.linalg.norm(np.diff(xyz, axis=0), axis=1)]
    frames = np.array([int(r["frame"]) for r in rows])
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for name, colour in COLOURS.items():
        pick = np.array([r["scale"] == name for r in rows])
        if pick.any():
            ax.scatter(frames[pick], steps[pick], s=8, color=colour, label=f"{name} ({pick.sum()})")
    ax.axhspan(
        12.2 / 12, 14.6 / 12, color="tab:blue", alpha=0.12, label="lane dashes: 12.2-14.6 m per 12 frames"
    )
    ax.set_xlabel("frame")
    ax.set_ylabel("step length, m")
    ax.set_title(f"vo-run {args.video.name}: {steps.sum():.0f} m")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "road_steps.png", dpi=110)
    print(f"wrote {args.out / 'road_pair_scores.png'}, {args.out / 'road_steps.png'}")


if __name__ == "__main__":
    main()
