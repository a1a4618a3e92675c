"""Metric scale: the temporal filter, and the road's scale on a synthetic drive."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepvo.runtime.camera.calibration import read_calibration
from deepvo.runtime.model.flow_dis import DisFlow
from deepvo.runtime.model.preprocess import preprocess_frame
from deepvo.runtime.motion.hybrid import HybridMotion
from deepvo.runtime.motion.scale import ScaleFilter
from deepvo.runtime.poses.se3 import invert
from deepvo.runtime.sources.kitti import open_sequence
from deepvo.runtime.synth import generate_dataset


def test_scale_filter_rejects_outliers_and_follows_a_real_change():
    scale = ScaleFilter()
    for value in [1.0, 1.02, 0.98, 1.01, 0.99]:
        scale.update(value)
    assert scale.update(3.0) == pytest.approx(1.0, abs=0.02)  # one wild measurement does nothing
    assert scale.update(None) == pytest.approx(1.0, abs=0.02)  # no measurement: keep the value
    for _ in range(4):
        value = scale.update(0.4)  # the car really slowed down: after a few frames, follow it
    assert value == pytest.approx(0.4)


def test_scale_filter_follows_steady_braking_without_lag():
    scale = ScaleFilter(window=9)
    speeds = np.linspace(1.4, 0.4, 30)  # metres per frame, braking steadily
    filtered = np.array([scale.update(v) for v in speeds])
    # A median of the last 9 would trail by 4 frames: 0.14 m per frame, 10-35 % here.
    np.testing.assert_allclose(filtered[10:], speeds[10:], rtol=0.02)


def test_scale_filter_is_not_thrown_by_a_noisy_start_or_a_gap():
    # Cruising at 1.2 m per frame, measured with 10 % noise, none on every 5th frame and none
    # through an 8-frame stretch (a van covering the road), over ten noise draws: a line through
    # the first few points, or one carried on through the gap, runs off with the noise (the
    # Theil-Sen filter this replaced: errors up to 75 %, no value at all at the end of the gap).
    rms = []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        scale = ScaleFilter()
        filtered = []
        for k in range(60):
            missing = k % 5 == 4 or 20 <= k < 28
            filtered.append(scale.update(None if missing else 1.2 * (1 + 0.1 * rng.standard_normal())))
        assert all(value is not None for value in filtered)
        error = np.abs(np.array(filtered) / 1.2 - 1)
        assert error.max() < 0.25
        assert error[20:28].max() < 0.2
        rms.append(np.sqrt(np.mean(error**2)))
    assert np.mean(rms) < 0.075  # below the measurements' 10 %


# Six drives that cruise and then brake (1.0 -> 0.3 m per frame), 40 frames each at KITTI's size,
# whose road the 384x128 hybrid reads on every pair, with the textured half of the flow and with the
# whole grid before it (seeds 8-19 else render a road it reads on 3-16 pairs). A drive this short is mostly the start of a run, before the road's attitude is learnt, and
# one drive is a noisy judge: the textured half of the flow reads them 1.020-1.061, the whole grid
# of the commit before it 0.998-1.037 (docs/road_scale.md).
SHORT_DRIVE_SEEDS = (8, 10, 11, 16, 18, 19)


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth-drives")
    for seed in SHORT_DRIVE_SEEDS:
        generate_dataset(out / str(seed), sequences=["14"], frames=40, seed=seed, width=1241, height=376)
    return out


def road_distances(drive_dir) -> tuple[list[float], list[float]]:
    """Per pair the distance a 384x128 hybrid's road scale gives (its head's motion is zero) and the true one."""
    sequence = open_sequence(drive_dir, "14")
    spec = read_calibration(drive_dir / "sequences" / "14" / "calib.txt", camera=0)
    estimator = HybridMotion(odometer=None, intrinsics=spec, width=384, height=128)
    dis = DisFlow(preset="medium")
    measured, true = [], []
    prev = None
    for k, path in enumerate(sequence.image_paths):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        chw = preprocess_frame(image, width=384, height=128)
        estimator.set_source_size(width=image.shape[1], height=image.shape[0])
        gray = dis.gray(chw)
        if prev is None:
            estimator.start(chw, image)
        else:
            flow = dis.flow_gray(prev, gray)[None]
            motion, label, scale = estimator.pair_motion(chw, flow, lambda: np.zeros(6), image)
            T = invert(sequence.poses_world_cam[k - 1]) @ sequence.poses_world_cam[k]
            if scale == "ground":
                measured.append(np.linalg.norm(motion[3:]))
                true.append(np.linalg.norm(T[:3, 3]))
        prev = gray
    return measured, true


def test_ground_scale_on_short_synthetic_drives_is_within_the_hybrids_targets(drives):
    # Each drive within the hybrid's 7 % (bench/geometry.py's target), all of them together within
    # the road scale's 5 %: geometry alone gives the distance.
    totals = np.zeros(2)
    for seed in SHORT_DRIVE_SEEDS:
        measured, true = road_distances(drives / str(seed))
        assert len(measured) >= 20, seed
        ratio = np.sum(measured) / np.sum(true)
        print(f"drive {seed}: road distance ratio {ratio:.4f} over {len(measured)} pairs")
        assert ratio == pytest.approx(1.0, abs=0.07), seed
        totals += [np.sum(measured), np.sum(true)]
    assert totals[0] / totals[1] == pytest.approx(1.0, abs=0.05)
