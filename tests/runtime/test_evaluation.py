"""KITTI segment errors, ATE, RPE and alignment against hand-derived values, evo and real KITTI poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepvo.runtime.errors import InputError
from deepvo.runtime.evaluation.alignment import ALIGNMENTS, umeyama_alignment
from deepvo.runtime.evaluation.metrics import (
    KITTI_SEGMENT_LENGTHS_M,
    associate_timestamps,
    ate_rmse,
    evaluate,
    format_table,
    kitti_segment_errors,
    rpe,
)
from deepvo.runtime.poses.formats import read_kitti_poses
from deepvo.runtime.poses.se3 import euler_to_matrix, relative_to_absolute

EVO = "compares with evo, from the dev extra: pip install 'deepvo[dev]'"


def straight_line(n_frames: int, *, step_m: float = 1.0) -> np.ndarray:
    """(N, 4, 4) poses driving forward along z, ``step_m`` per frame, without turning."""
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, 2, 3] = step_m * np.arange(n_frames)
    return poses


def winding_drive(n_frames: int, *, seed: int = 0) -> np.ndarray:
    """(N, 4, 4) poses of a car-like drive: ~1 m per frame forward, slowly varying yaw, small pitch/roll."""
    rng = np.random.default_rng(seed)
    motions = np.zeros((n_frames - 1, 6))
    motions[:, 0] = 0.02 * np.sin(np.arange(n_frames - 1) / 40.0)  # yaw
    motions[:, 1:3] = rng.normal(scale=0.002, size=(n_frames - 1, 2))  # pitch, roll
    motions[:, 3:5] = rng.normal(scale=0.01, size=(n_frames - 1, 2))
    motions[:, 5] = 1.0 + rng.normal(scale=0.05, size=n_frames - 1)
    return relative_to_absolute(motions)


def perturbed(poses_world_cam: np.ndarray, *, seed: int, rot_sigma: float, trans_sigma: float) -> np.ndarray:
    """The same drive re-integrated from noisy relative motions, so errors accumulate like a real VO's."""
    rng = np.random.default_rng(seed)
    steps = np.linalg.inv(poses_world_cam[:-1]) @ poses_world_cam[1:]
    noise = np.tile(np.eye(4), (len(steps), 1, 1))
    noise[:, :3, :3] = euler_to_matrix(rng.normal(scale=rot_sigma, size=(len(steps), 3)))
    noise[:, :3, 3] = rng.normal(scale=trans_sigma, size=(len(steps), 3))
    out = [poses_world_cam[0]]
    for step in steps @ noise:
        out.append(out[-1] @ step)
    return np.stack(out)


def rigid(yaw: float, pitch: float, roll: float, t_xyz: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = euler_to_matrix(np.array([yaw, pitch, roll]))
    T[:3, 3] = t_xyz
    return T


def devkit_overshoot_factor(n_frames: int) -> float:
    """Mean of (segment distance / length) on a 1 m/frame line: a segment of L m ends at L + 1 m."""
    factors = [
        (length + 1.0) / length
        for start in range(0, n_frames, 10)
        for length in KITTI_SEGMENT_LENGTHS_M
        if start + length + 1 <= n_frames - 1
    ]
    return float(np.mean(factors))


@pytest.mark.parametrize("align", ALIGNMENTS)
def test_identical_trajectories_give_zero(align):
    gt = winding_drive(600)
    result = evaluate(gt, gt.copy(), align=align)
    assert result.segments > 0
    for value in (result.t_rel_pct, result.r_rel_deg_per_100m, result.ate_rmse_m, result.rpe_trans_m):
        assert value == pytest.approx(0.0, abs=1e-9)
    # The clamped arccos would leave ~1e-6 deg/100m of round-off here; the robust angle leaves none.
    assert result.rpe_rot_deg == pytest.approx(0.0, abs=1e-9)
    assert result.scale == pytest.approx(1.0)


@pytest.mark.parametrize("s", [0.8, 1.25])
def test_pure_scale_error_on_a_line(s):
    n_frames = 401
    gt = straight_line(n_frames)
    pred = straight_line(n_frames, step_m=s)
    unaligned = evaluate(gt, pred, align="none")
    # The devkit's segment of L m ends at the first frame *beyond* L m, here L + 1 m, so the translation
    # error per metre of the nominal length is |1 - s| * (L + 1) / L, pooled over every segment.
    assert unaligned.t_rel_pct == pytest.approx(
        abs(1 - s) * 100 * devkit_overshoot_factor(n_frames), rel=1e-12
    )
    assert unaligned.r_rel_deg_per_100m == pytest.approx(0.0, abs=1e-12)
    assert unaligned.rpe_trans_m == pytest.approx(abs(1 - s))
    scaled = evaluate(gt, pred, align="scale")
    assert scaled.scale == pytest.approx(1 / s)
    assert scaled.t_rel_pct == pytest.approx(0.0, abs=1e-9)
    assert scaled.ate_rmse_m == pytest.approx(0.0, abs=1e-9)


def test_constant_yaw_rate_bias():
    n_frames, yaw_rate = 501, 1e-3
    gt = straight_line(n_frames)
    pred = relative_to_absolute(np.tile([yaw_rate, 0, 0, 0, 0, 1.0], (n_frames - 1, 1)))
    result = evaluate(gt, pred)
    # Over a segment of L m (L + 1 frames of 1 m), the prediction turns by yaw_rate * (L + 1) while the
    # ground truth does not: r_err = yaw_rate * (L + 1) / L rad/m.
    expected_deg_per_100m = np.degrees(yaw_rate) * 100 * devkit_overshoot_factor(n_frames)
    assert result.r_rel_deg_per_100m == pytest.approx(expected_deg_per_100m, rel=1e-9)
    assert result.rpe_rot_deg == pytest.approx(np.degrees(yaw_rate), rel=1e-9)
    # Each step moves 1 m forward in the previous frame in both trajectories: no per-frame translation error.
    assert result.rpe_trans_m == pytest.approx(0.0, abs=1e-12)


def test_per_length_errors_pool_into_the_total():
    gt = winding_drive(900, seed=1)
    pred = perturbed(gt, seed=2, rot_sigma=1e-3, trans_sigma=0.02)
    result = evaluate(gt, pred)
    counts = np.array([entry.segments for entry in result.per_length])
    t_rel = np.array([entry.t_rel_pct if entry.segments else 0.0 for entry in result.per_length])
    assert counts.sum() == result.segments
    # Pooled over segments, i.e. weighted by each length's count, not a plain mean of per-length means.
    assert result.t_rel_pct == pytest.approx(np.sum(t_rel * counts) / counts.sum())
    assert [entry.length_m for entry in result.per_length] == list(KITTI_SEGMENT_LENGTHS_M)


def test_segment_ends_at_the_first_frame_beyond_the_length():
    # 101 frames of 1 m cover exactly 100 m: no frame lies *beyond* 100 m, so no segment fits yet.
    assert len(kitti_segment_errors(straight_line(101), straight_line(101))) == 0
    segments = kitti_segment_errors(straight_line(102), straight_line(102))
    assert segments.first_frame.tolist() == [0]
    assert segments.last_frame.tolist() == [101]


def test_short_sequence_gives_null_with_a_reason(
    eval_json_keys,
):
    gt = straight_line(60)
    result = evaluate(gt, straight_line(60, step_m=1.1))
    assert result.segments == 0
    assert result.t_rel_pct is None and result.r_rel_deg_per_100m is None
    assert "59.0 m" in result.reasons["t_rel_pct"] and "100 m" in result.reasons["t_rel_pct"]
    assert all(entry.t_rel_pct is None and entry.segments == 0 for entry in result.per_length)
    assert result.ate_rmse_m > 0  # the other metrics still report
    report = result.to_json_dict()
    assert set(report) == eval_json_keys
    assert report["t_rel_pct"] is None
    assert json.loads(json.dumps(report))["per_length"][0] == {
        "length_m": 100.0,
        "t_rel_pct": None,
        "r_rel_deg_per_100m": None,
        "segments": 0,
    }
    assert "null t_rel_pct: the ground-truth path is 59.0 m long" in format_table(result)


def test_rigid_transform_of_the_prediction_changes_nothing():
    gt = winding_drive(700, seed=3)
    pred = perturbed(gt, seed=4, rot_sigma=2e-3, trans_sigma=0.03)
    moved = rigid(0.7, -0.2, 0.1, (5.0, -3.0, 12.0)) @ pred
    reference = evaluate(gt, pred, align="none")
    for align in ("none", "se3"):
        result = evaluate(gt, moved, align=align)
        assert result.t_rel_pct == pytest.approx(reference.t_rel_pct, rel=1e-9)
        assert result.r_rel_deg_per_100m == pytest.approx(reference.r_rel_deg_per_100m, rel=1e-9)
        assert result.scale == 1.0
    assert evaluate(gt, moved, align="se3").ate_rmse_m < reference.ate_rmse_m
    # Both trajectories start at their first pose, so even unaligned ATE ignores where each one began.
    gt_elsewhere = rigid(-2.0, 0.1, 0.0, (100.0, 0.0, -50.0)) @ gt
    assert evaluate(gt_elsewhere, moved).ate_rmse_m == pytest.approx(reference.ate_rmse_m, rel=1e-9)


def test_sim3_recovers_the_scale():
    gt = winding_drive(500, seed=5)
    k = 0.3  # a monocular prediction 0.3 times too short, in another frame
    pred = gt.copy()
    pred[:, :3, 3] *= k
    pred = rigid(-1.2, 0.05, 0.3, (1.0, 2.0, 3.0)) @ pred
    sim3 = evaluate(gt, pred, align="sim3")
    assert sim3.scale == pytest.approx(1 / k, rel=1e-9)
    assert sim3.ate_rmse_m == pytest.approx(0.0, abs=1e-8)
    assert sim3.t_rel_pct == pytest.approx(0.0, abs=1e-8)
    se3 = evaluate(gt, pred, align="se3")
    assert se3.scale == 1.0
    assert se3.t_rel_pct == pytest.approx(evaluate(gt, pred).t_rel_pct)
    assert se3.ate_rmse_m > 10.0


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(6)
    source_xyz = rng.normal(size=(50, 3))
    R_true = euler_to_matrix(np.array([2.5, -0.4, 1.1]))
    target_xyz = 2.0 * source_xyz @ R_true.T + np.array([1.0, -2.0, 0.5])
    R, t, scale = umeyama_alignment(source_xyz, target_xyz, with_scale=True)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-12)
    assert scale == pytest.approx(2.0)
    # A mirrored target is best fit by a proper rotation, never by the reflection itself.
    R_mirror, _, _ = umeyama_alignment(source_xyz, target_xyz * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(R_mirror) == pytest.approx(1.0)


def test_a_static_prediction_has_no_scale():
    gt = winding_drive(300, seed=7)
    pred = np.tile(np.eye(4), (300, 1, 1))
    with pytest.raises(InputError, match="do not move"):
        umeyama_alignment(pred[:, :3, 3], gt[:, :3, 3], with_scale=True)
    for align in ("scale", "sim3"):
        result = evaluate(gt, pred, align=align)
        assert result.scale is None and result.ate_rmse_m is None and result.t_rel_pct is None
        assert result.rpe_trans_m is None
        assert "cannot estimate a scale" in result.reasons["ate_rmse_m"]
        # A rotation error does not depend on a scale: the prediction never turns, the ground truth does.
        assert result.r_rel_deg_per_100m > 0 and result.rpe_rot_deg > 0


def test_bad_trajectories_are_input_errors():
    gt = winding_drive(50)
    with pytest.raises(InputError, match="49 predicted and 50 ground-truth"):
        evaluate(gt, gt[:-1])
    nan_pred = gt.copy()
    nan_pred[7, 0, 3] = np.nan
    with pytest.raises(InputError, match="predicted pose 7 is not finite"):
        evaluate(gt, nan_pred)
    with pytest.raises(InputError, match=r"shape \(N, 4, 4\)"):
        evaluate(gt[:, :3, :], gt[:, :3, :])
    with pytest.raises(InputError, match="at least 2 poses"):
        evaluate(gt[:1], gt[:1])
    with pytest.raises(InputError, match="unknown alignment 'umeyama'"):
        evaluate(gt, gt, align="umeyama")


def test_ate_and_rpe_on_hand_made_errors():
    gt_xyz = np.zeros((4, 3))
    pred_xyz = np.array([[0.0, 0, 0], [3.0, 4.0, 0], [0, 0, 0], [0, 0, 0]])
    assert ate_rmse(gt_xyz, pred_xyz) == pytest.approx(np.sqrt(25 / 4))
    gt = straight_line(3)
    pred = gt.copy()
    pred[2, 0, 3] = 0.5  # the last step drifts 0.5 m sideways
    trans_m, rot_deg = rpe(gt, pred)
    assert trans_m == pytest.approx(0.25)  # mean of 0 and 0.5
    assert rot_deg == 0.0


def test_associate_timestamps_nearest_within_tolerance():
    gt_t = np.arange(10) * 0.1
    pred_t = np.array([0.005, 0.21, 0.29, 0.5, 0.55, 0.9 + 0.019, 0.95])
    gt_idx, pred_idx = associate_timestamps(gt_t, pred_t, tol_s=0.02)
    # 0.5 and 0.55 both lie nearest 0.5: the exact one wins and 0.55 (0.05 off) is beyond tolerance anyway.
    assert gt_idx.tolist() == [0, 2, 3, 5, 9]
    assert pred_idx.tolist() == [0, 1, 2, 3, 5]
    gt_idx, pred_idx = associate_timestamps(gt_t, np.array([0.301, 0.299]), tol_s=0.02)
    assert gt_idx.tolist() == [3] and pred_idx.tolist() == [0]  # one to one: the closer claims it
    assert associate_timestamps(gt_t, np.array([5.0]))[0].size == 0


@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_ate_agrees_with_evo(align):
    evo_metrics = pytest.importorskip("evo.core.metrics", reason=EVO)
    evo_trajectory = pytest.importorskip("evo.core.trajectory", reason=EVO)
    gt = winding_drive(400, seed=8)
    pred = rigid(0.3, 0.0, 0.0, (2.0, 0.0, -1.0)) @ perturbed(gt, seed=9, rot_sigma=2e-3, trans_sigma=0.05)
    pred[:, :3, 3] *= 1.3
    traj_ref = evo_trajectory.PosePath3D(poses_se3=list(gt))
    traj_est = evo_trajectory.PosePath3D(poses_se3=list(pred))
    _, _, evo_scale = traj_est.align(traj_ref, correct_scale=align == "sim3")
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    result = evaluate(gt, pred, align=align)
    # evo aligns the raw trajectories; ours start at their first pose, which no rigid alignment can see.
    assert result.ate_rmse_m == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)
    assert result.scale == pytest.approx(evo_scale, rel=1e-9)


def test_rpe_agrees_with_evo():
    evo_metrics = pytest.importorskip("evo.core.metrics", reason=EVO)
    evo_trajectory = pytest.importorskip("evo.core.trajectory", reason=EVO)
    gt = winding_drive(300, seed=10)
    pred = perturbed(gt, seed=11, rot_sigma=3e-3, trans_sigma=0.05)
    pair = (evo_trajectory.PosePath3D(poses_se3=list(gt)), evo_trajectory.PosePath3D(poses_se3=list(pred)))
    result = evaluate(gt, pred)
    for relation, ours in (
        (evo_metrics.PoseRelation.translation_part, result.rpe_trans_m),
        (evo_metrics.PoseRelation.rotation_angle_deg, result.rpe_rot_deg),
    ):
        metric = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames)
        metric.process_data(pair)
        assert ours == pytest.approx(metric.get_statistic(evo_metrics.StatisticsType.mean), rel=1e-6)


def devkit_segment_counts(poses: np.ndarray) -> dict[float, int]:
    """Segments per length as evaluate_odometry.cpp finds them, transcribed loop for loop.

    trajectoryDistances: dist[i] = dist[i-1] + |t_i - t_(i-1)|; lastFrameFromSegmentLength: the first
    i >= first with dist[i] > dist[first] + len; first frames every step_size = 10; lengths 100..800.
    """
    dist = [0.0]
    for i in range(1, len(poses)):
        dist.append(dist[-1] + float(np.sqrt(((poses[i, :3, 3] - poses[i - 1, :3, 3]) ** 2).sum())))
    counts = {}
    for length in (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0):
        counts[length] = 0
        for first in range(0, len(poses), 10):
            if any(dist[i] > dist[first] + length for i in range(first, len(poses))):
                counts[length] += 1
    return counts


def test_real_kitti_ground_truth_against_a_perturbed_copy(shared_data):
    gt = read_kitti_poses(shared_data / "kitti_gt_poses" / "04.txt")
    exact = evaluate(gt, gt)
    devkit = devkit_segment_counts(gt)
    assert exact.frames == 271 and exact.segments == sum(devkit.values())
    assert 380.0 < exact.gt_length_m < 400.0  # sequence 04 is a ~394 m straight road
    assert exact.t_rel_pct == pytest.approx(0.0, abs=1e-9)
    pred = perturbed(gt, seed=12, rot_sigma=5e-4, trans_sigma=0.02)
    pred[:, :3, 3] *= 1.05
    result = evaluate(gt, pred)
    # A 5% scale error plus noise: t_rel near 5% (the devkit's overshoot adds ~1%), sane rotation drift.
    assert 4.5 < result.t_rel_pct < 8.0
    assert 0.0 < result.r_rel_deg_per_100m < 10.0
    assert {entry.length_m: entry.segments for entry in result.per_length} == devkit
    assert "400" in result.reasons["per_length"]
    sim3 = evaluate(gt, pred, align="sim3")
    assert sim3.scale == pytest.approx(1 / 1.05, rel=0.02)
    assert sim3.t_rel_pct < result.t_rel_pct and sim3.ate_rmse_m < result.ate_rmse_m
