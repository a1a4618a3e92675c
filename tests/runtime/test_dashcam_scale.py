"""Where each row's scale came from (ground, carried, head, none), and the road scale on dashcam-like footage.

The provenance tests script the two-view fit and the road reading, so each pair's situation is
known; the acceptance tests run the shipped model on synthetic dashcam drives with known truth
and on the real dash video.
"""

from __future__ import annotations

import shutil
import subprocess
from collections import Counter

import numpy as np
import pytest

from deepvo.runtime.camera.intrinsics import IntrinsicsSpec
from deepvo.runtime.evaluation.metrics import evaluate
from deepvo.runtime.motion import hybrid as motion_module
from deepvo.runtime.motion.epipolar import TwoViewMotion
from deepvo.runtime.motion.head import HeadMotion
from deepvo.runtime.motion.hybrid import CARRY_FRAMES, STOP_HOLD_FRAMES, HybridMotion
from deepvo.runtime.motion.road import RoadMeasurement
from deepvo.runtime.poses.formats import read_kitti_poses
from deepvo.runtime.poses.se3 import path_length
from deepvo.runtime.stream.track import camera_height, track, track_frames
from deepvo.runtime.synth.kitti_views import derive_kitti_view

HEAD = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.6])  # the head's motion: 0.6 m, never the road's
HEIGHT_M = 1.3
TAU = 0.8  # heights per frame: 1.04 m
FORWARD = np.array([0.0, -np.sin(np.radians(5.0)), np.cos(np.radians(5.0))])  # a camera pitched 5 deg down


class Script:
    """Stands in for the two-view fit and the road: each pair's status and road reading, in order."""

    def __init__(self, steps: list[tuple[str, float | None]]) -> None:
        self.steps = list(steps)
        self.k = -1
        self.road_calls = 0

    def two_view(self, flow, camera, config, *, texture=None) -> TwoViewMotion:
        self.k += 1
        status = self.steps[self.k][0]
        empty = np.zeros((0, 2))
        return TwoViewMotion(status, np.eye(3), FORWARD.copy(), empty, empty, 100, 100, 5.0)

    def road(self, prev_gradient, curr_gradient, *, footprint, normal, R, t, prior_tau):
        self.road_calls += 1
        tau = self.steps[self.k][1]
        if tau is None:
            return None
        cells = np.zeros((8, 2))
        return RoadMeasurement(tau, cells, np.full(8, tau), np.ones(8, bool), np.zeros(2))


def run_script(monkeypatch, steps, **options) -> tuple[list[str], list[float], int]:
    """(scale labels, step lengths in metres, head calls) of the scripted pairs."""
    script = Script(steps)
    monkeypatch.setattr(motion_module, "estimate_two_view", script.two_view)
    monkeypatch.setattr(motion_module, "measure_road", script.road)
    estimator = HybridMotion(
        odometer=None,
        intrinsics=IntrinsicsSpec("test", hfov_deg=58.0),
        width=192,
        height=64,
        camera_height_m=HEIGHT_M,
        **options,
    )
    estimator.set_source_size(width=480, height=270)
    rng = np.random.default_rng(0)
    estimator.start(rng.uniform(-1, 1, (3, 64, 192)).astype(np.float32))
    calls = []

    def head():
        calls.append(1)
        return HEAD

    labels, lengths = [], []
    flow = np.zeros((1, 2, 64, 192), np.float32)
    for _ in steps:
        motion, _, label = estimator.pair_motion(
            rng.uniform(-1, 1, (3, 64, 192)).astype(np.float32), flow, head
        )
        labels.append(label)
        lengths.append(float(np.linalg.norm(motion[3:])))
    return labels, lengths, len(calls)


def test_a_road_scale_is_carried_for_carry_frames_pairs_then_the_head_stands_in(monkeypatch):
    road, lost = 10, CARRY_FRAMES + 5
    steps = [("essential", TAU)] * road + [("essential", None)] * lost + [("essential", TAU)] * 3
    labels, lengths, head_calls = run_script(monkeypatch, steps)
    assert labels[:road] == ["ground"] * road
    assert labels[road : road + CARRY_FRAMES] == ["carried"] * CARRY_FRAMES
    assert labels[road + CARRY_FRAMES : road + lost] == ["head"] * 5
    assert labels[road + lost :] == ["ground"] * 3  # the road back: its scale again
    # The lengths: the road's (tau x height) while measured or carried, the head's norm after.
    np.testing.assert_allclose(lengths[: road + CARRY_FRAMES], TAU * HEIGHT_M, rtol=1e-6)
    np.testing.assert_allclose(lengths[road + CARRY_FRAMES : road + lost], 0.6, rtol=1e-9)
    # The head runs only where its norm is used.
    assert head_calls == 5


def test_a_reading_the_filter_holds_back_is_not_ground(monkeypatch):
    # A wild reading (3x the steady one) is gated out by the scale filter: the row's length is the
    # carried one, and it says so.
    steps = [("essential", TAU)] * 8 + [("essential", 3 * TAU)] + [("essential", TAU)] * 2
    labels, lengths, _ = run_script(monkeypatch, steps)
    assert labels == ["ground"] * 8 + ["carried"] + ["ground"] * 2
    assert lengths[8] == pytest.approx(TAU * HEIGHT_M, rel=1e-3)


def test_static_and_rotation_rows_are_none_and_a_stop_ends_the_carry(monkeypatch):
    steps = (
        [("essential", TAU)] * 5
        + [("static", None), ("low_parallax", None)]
        # Pulling away: no road reading yet, no scale to carry (the filter restarts at a stop).
        + [("essential", None)] * (STOP_HOLD_FRAMES + 2)
        # Then the road at walking pace: a new speed, not one to gate against the speed before the stop.
        + [("essential", 0.2 * TAU)] * 2
    )
    labels, lengths, head_calls = run_script(monkeypatch, steps)
    assert labels[:5] == ["ground"] * 5
    assert labels[5:7] == ["none", "none"]
    assert lengths[5:7] == [0.0, 0.0]
    assert labels[7 : 7 + STOP_HOLD_FRAMES] == ["none"] * STOP_HOLD_FRAMES
    assert "carried" not in labels[7:]
    assert labels[7 + STOP_HOLD_FRAMES :] == ["head", "head", "ground", "ground"]
    np.testing.assert_allclose(lengths[-2:], 0.2 * TAU * HEIGHT_M, rtol=1e-6)
    assert head_calls == 2


def test_no_road_ever_is_head_from_the_first_pair(monkeypatch):
    labels, lengths, head_calls = run_script(monkeypatch, [("essential", None)] * 6)
    assert labels == ["head"] * 6 and head_calls == 6
    np.testing.assert_allclose(lengths, 0.6)


def test_scale_head_never_claims_the_road(monkeypatch):
    script_steps = [("essential", TAU)] * 6
    labels, _, head_calls = run_script(monkeypatch, script_steps, scale="head")
    assert labels == ["head"] * 6 and head_calls == 6


def test_a_failed_fit_takes_the_head_and_ages_the_carry(monkeypatch):
    # A pair with too few inliers moves by the head; it still counts towards the carry's bound.
    steps = [("essential", TAU)] * 4 + [("too_few", None)] * CARRY_FRAMES + [("essential", None)] * 2
    labels, _, _ = run_script(monkeypatch, steps)
    assert labels[:4] == ["ground"] * 4
    assert labels[4 : 4 + CARRY_FRAMES] == ["head"] * CARRY_FRAMES
    assert labels[4 + CARRY_FRAMES :] == ["head", "head"]


def test_scale_warning_under_half_only():
    estimator = HybridMotion(
        odometer=None, intrinsics=IntrinsicsSpec("test", hfov_deg=58.0), width=192, height=64
    )
    for share in (0.0, 0.2, 0.499):
        note = estimator.scale_warning(share)
        assert note is not None and f"{100 * share:.0f} %" in note
        assert "--calib" in note and "--camera-height" in note
    for share in (0.5, 0.51, 1.0, None):
        assert estimator.scale_warning(share) is None, share
    head_scaled = HybridMotion(
        odometer=None, intrinsics=IntrinsicsSpec("test", hfov_deg=58.0), width=192, height=64, scale="head"
    )
    assert head_scaled.scale_warning(0.0) is None  # asked for the head's scale: nothing to warn of
    deepvo = HeadMotion(odometer=None)
    assert deepvo.scale_warning(0.0) is None


def test_camera_height_defaults():
    assert camera_height(1.2, None) == (1.2, "--camera-height")
    assert camera_height(None, None) == (pytest.approx(1.35), "assumed")


def test_assumptions_name_the_defaulted_camera_and_height(tiny_model, make_frames):
    warnings: list[str] = []
    with track_frames(make_frames(3), model=tiny_model, on_warning=warnings.append) as poses:
        list(poses)
        assert poses.estimator.intrinsics_defaulted
        assert (poses.estimator.camera_height_m, poses.estimator.camera_height_origin) == (1.35, "assumed")
    assumed = [w for w in warnings if "no camera intrinsics" in w or "no --camera-height" in w]
    assert len(assumed) == 2, warnings
    assert any("58 deg" in w for w in assumed) and any("1.35 m" in w for w in assumed)
    warnings.clear()
    with track_frames(
        make_frames(3), model=tiny_model, hfov_deg=55.0, camera_height_m=1.4, on_warning=warnings.append
    ) as poses:
        list(poses)
    assert not [w for w in warnings if "no camera intrinsics" in w or "no --camera-height" in w], warnings


def test_a_kitti_folder_reads_its_own_height(tmp_path, tiny_model, make_frames, write_frames):
    sequence = tmp_path / "sequences" / "00"
    write_frames(sequence / "image_0", make_frames(3))
    (sequence / "calib.txt").write_text("P0: 700 0 80 0 0 700 48 0 0 0 1 0\n")
    (sequence / "times.txt").write_text("0.0\n0.1\n0.2\n")
    warnings: list[str] = []
    with track(sequence, model=tiny_model, on_warning=warnings.append) as poses:
        list(poses)
        assert (poses.estimator.camera_height_m, poses.estimator.camera_height_origin) == (
            1.65,
            "KITTI's camera",
        )
        assert not poses.estimator.intrinsics_defaulted
    assert not [w for w in warnings if "no camera intrinsics" in w or "no --camera-height" in w], warnings


# ------------------------------------------------------------------- synthetic dashcam drives, shipped model


def scales_of(records) -> Counter:
    return Counter(r.scale for r in records)


def road_share(counts: Counter) -> float:
    moving = sum(n for scale, n in counts.items() if scale != "none")
    return (counts["ground"] + counts["carried"]) / moving


DRIVES = {
    # The issue's dashcam: 58 deg with the Udacity lens' barrel distortion, pitched 5 deg down, rolled.
    "distorted-58": dict(pitch_down_deg=5.0, roll_deg=1.5, camera_height_m=1.3),
    # A narrower lens, no distortion.
    "pinhole-50": dict(
        pitch_down_deg=5.0, roll_deg=1.5, camera_height_m=1.3, hfov_deg=50.0, distortion=(0.0, 0.0, 0.0)
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(DRIVES))
def test_dashcam_drive_scaled_by_the_road(dashcam, name):
    drive = dashcam(**DRIVES[name])
    truth = drive.truth
    warnings: list[str] = []
    with track(
        drive.video_path,
        calib=drive.calib_yaml,
        camera_height_m=truth["camera_height_m"],
        motion="hybrid",
        on_warning=warnings.append,
    ) as poses:
        records = list(poses)
        attitude = poses.estimator.attitude
    assert len(records) == truth["frames"]
    assert records[-1].distance_m == pytest.approx(truth["distance_m"], rel=0.05)
    counts = scales_of(records)
    assert road_share(counts) >= 0.9, counts
    assert counts["ground"] >= 0.5 * len(records), counts
    assert attitude.pitch_deg == pytest.approx(truth["pitch_down_deg"], abs=1.0)
    assert attitude.roll_deg == pytest.approx(truth["roll_deg"], abs=1.0)
    assert not [w for w in warnings if "scale from the road" in w], warnings


@pytest.mark.slow
def test_dashcam_distance_scales_with_the_camera_height(dashcam):
    # The road measures distance in camera heights: the same drive with twice the height is twice as long.
    drive = dashcam(**DRIVES["distorted-58"])
    distances = {}
    for height in (1.3, 2.6):
        with track(drive.video_path, calib=drive.calib_yaml, camera_height_m=height) as poses:
            distances[height] = list(poses)[-1].distance_m
    assert distances[2.6] / distances[1.3] == pytest.approx(2.0, rel=0.02)


# ------------------------------------------------------------- real KITTI frames through a turned camera


@pytest.mark.slow
def test_pitched_and_rolled_kitti_view_is_scaled_by_the_road(shared_data, tmp_path):
    # The acceptance kind from real frames: the camera turned 8 deg down and rolled 3 deg,
    # given its intrinsics. Bar: >= 80 % of moving rows road-scaled, distance within 5 %, ATE <= 3 %.
    view = derive_kitti_view(
        shared_data / "kitti_clip", tmp_path, width=700, height=120, pitch_down_deg=8.0, roll_deg=3.0
    )
    seq_dir = view.root / "sequences" / "06"
    gt = read_kitti_poses(view.root / "poses" / "06.txt")
    with track(seq_dir / "image_0", calib=seq_dir / "calib.txt", camera_height_m=1.65) as poses:
        records = list(poses)
    counts = scales_of(records)
    assert road_share(counts) >= 0.8, counts
    length_m = float(path_length(gt[:, :3, 3])[-1])
    assert records[-1].distance_m == pytest.approx(length_m, rel=0.05)
    predicted = np.stack([r.T_world_cam for r in records])
    assert evaluate(gt, predicted, align="none").ate_rmse_m <= 0.03 * length_m


# ------------------------------------------------------------------------------------ the real dash video


DASH_VIDEO = "video/solidWhiteRight.mp4"


@pytest.mark.slow
def test_dash_video_default_run(shared_file):
    # The done-when bar: no option but the video. The truth is 220-270 m (lane dashes, 25-30 m/s).
    warnings: list[str] = []
    with track(shared_file(DASH_VIDEO), on_warning=warnings.append) as poses:
        records = list(poses)
    counts = scales_of(records)
    assert 190.0 <= records[-1].distance_m <= 300.0, (records[-1].distance_m, counts)
    assert road_share(counts) >= 0.8, counts
    moving = sum(n for scale, n in counts.items() if scale != "none")
    assert counts["ground"] >= 0.3 * moving, counts
    assert not [w for w in warnings if "scale from the road" in w], warnings


@pytest.mark.slow
def test_dash_video_top_crop_has_no_road_and_says_so(shared_file, tmp_path):
    # The upper 58 % of the frame: the horizon is at 54 %, so hardly any road is left.
    if shutil.which("ffmpeg") is None:
        pytest.skip("cropping the dash video needs the ffmpeg binary (apt install ffmpeg)")
    cropped = tmp_path / "top.mp4"
    subprocess.run(
        [
            "ffmpeg",
            "-v",
            "error",
            "-y",
            "-i",
            str(shared_file(DASH_VIDEO)),
            "-vf",
            "crop=960:314:0:0",
            "-an",
            str(cropped),
        ],
        check=True,
        timeout=120,
    )
    warnings: list[str] = []
    with track(cropped, on_warning=warnings.append) as poses:
        records = list(poses)
    counts = scales_of(records)
    assert counts["ground"] == 0 and counts["carried"] == 0, counts
    assert set(counts) <= {"head", "none"}, counts
    assert counts["head"] > 0, counts
    assert [w for w in warnings if "scale from the road" in w and "--calib" in w], warnings
