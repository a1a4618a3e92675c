"""Trajectory metrics: KITTI odometry segment errors, ATE and RPE, with optional alignment (numpy only).

The KITTI numbers follow the official odometry devkit (``evaluate_odometry.cpp``):

* segments of 100, 200, ..., 800 m of ground-truth path length start every 10 frames; a segment
  ends at the first frame whose distance exceeds the start's by more than its length;
* the segment error is ``E = (P_s^-1 P_e)^-1 (G_s^-1 G_e)``; ``t_err = |t(E)| / length`` and
  ``r_err = angle(R(E)) / length``;
* errors are pooled over all segments of all lengths (not a mean of per-length means) and
  reported as % and deg/100m.

Alignment (``none``, ``scale``, ``se3``, ``sim3``) is estimated on positions after both trajectories
are expressed relative to their first pose. The rigid part of an alignment cancels in every
relative error (``(A P_s)^-1 (A P_e) = P_s^-1 P_e``), so only its scale reaches the KITTI errors
and RPE: it multiplies the predicted translations. ATE uses the full alignment.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import InputError
from ..poses.se3 import invert, path_length, rotation_angle
from .alignment import ALIGNMENTS, align_positions, relative_to_first

KITTI_SEGMENT_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP_FRAMES = 10  # the devkit's "every second" at KITTI's 10 Hz


@dataclass(frozen=True)
class LengthErrors:
    """KITTI errors pooled over the segments of one length."""

    length_m: float
    t_rel_pct: float | None
    r_rel_deg_per_100m: float | None
    segments: int


@dataclass(frozen=True)
class EvaluationResult:
    """Every metric of one trajectory pair; a metric that cannot be computed is None, with its reason."""

    t_rel_pct: float | None
    r_rel_deg_per_100m: float | None
    segments: int
    per_length: tuple[LengthErrors, ...]
    ate_rmse_m: float | None
    rpe_trans_m: float | None
    rpe_rot_deg: float | None
    align: str
    scale: float | None
    frames: int
    gt_length_m: float
    reasons: dict[str, str] = field(default_factory=dict)

    def to_json_dict(self) -> dict:
        """The JSON report: every field, None for a metric that cannot be computed, and ``reasons`` saying why.

        A value that overflowed to infinity or NaN (a wildly wrong trajectory) is not valid JSON: it
        becomes None too, with its reason, so the report always parses.
        """
        out = asdict(self)
        reasons = dict(out.pop("reasons"))
        for key, value in out.items():
            if isinstance(value, float) and not math.isfinite(value):
                out[key] = None
                reasons.setdefault(key, f"not finite ({value})")
        per_length = []
        for entry in self.per_length:
            row = asdict(entry)
            for key, value in row.items():
                if isinstance(value, float) and not math.isfinite(value):
                    row[key] = None
                    reasons.setdefault(f"per_length.{entry.length_m:.0f}.{key}", f"not finite ({value})")
            per_length.append(row)
        out["per_length"] = per_length
        out["reasons"] = reasons
        return out


@dataclass(frozen=True)
class SegmentErrors:
    """One row per KITTI segment: where it starts, its length and its errors per metre."""

    first_frame: np.ndarray  # (K,) int
    last_frame: np.ndarray  # (K,) int
    length_m: np.ndarray  # (K,)
    t_err_per_m: np.ndarray  # (K,) metres of error per metre of segment
    r_err_rad_per_m: np.ndarray  # (K,)

    def __len__(self) -> int:
        return len(self.first_frame)


def kitti_segment_errors(
    gt_poses_world_cam: np.ndarray,
    pred_poses_world_cam: np.ndarray,
    *,
    lengths_m: tuple[float, ...] = KITTI_SEGMENT_LENGTHS_M,
    step_frames: int = KITTI_STEP_FRAMES,
) -> SegmentErrors:
    """The devkit's per-segment errors for two (N, 4, 4) trajectories of equal length."""
    gt_dist_m = path_length(gt_poses_world_cam[:, :3, 3])
    first, last, length = [], [], []
    for length_m in lengths_m:
        starts = np.arange(0, len(gt_dist_m), step_frames)
        # searchsorted 'right' on the non-decreasing distances is the devkit's lastFrameFromSegmentLength:
        # the first frame i with dist[i] > dist[first] + length.
        ends = np.searchsorted(gt_dist_m, gt_dist_m[starts] + length_m, side="right")
        fits = ends < len(gt_dist_m)
        first.append(starts[fits])
        last.append(ends[fits])
        length.append(np.full(int(fits.sum()), float(length_m)))
    first_frame = np.concatenate(first).astype(np.int64)
    last_frame = np.concatenate(last).astype(np.int64)
    length_m = np.concatenate(length)
    gt_delta = invert(gt_poses_world_cam[first_frame]) @ gt_poses_world_cam[last_frame]
    pred_delta = invert(pred_poses_world_cam[first_frame]) @ pred_poses_world_cam[last_frame]
    error = invert(pred_delta) @ gt_delta  # (K, 4, 4)
    # The devkit's arccos(clamp((trace - 1) / 2)) is the geodesic angle theta in [0, pi]: trace - 1 = 2 cos
    # theta and the skew part has norm 2 sin theta >= 0, so atan2 of the two is the same theta, without
    # arccos's loss of half the digits near theta = 0 (identical trajectories must give 0, not ~1e-4).
    return SegmentErrors(
        first_frame=first_frame,
        last_frame=last_frame,
        length_m=length_m,
        t_err_per_m=np.linalg.norm(error[:, :3, 3], axis=1) / length_m,
        r_err_rad_per_m=rotation_angle(error[:, :3, :3]) / length_m,
    )


def ate_rmse(gt_positions_xyz: np.ndarray, pred_positions_xyz: np.ndarray) -> float:
    """Root mean square of the (N,) position errors in metres, on already aligned (N, 3) positions."""
    return float(np.sqrt(np.mean(np.sum((gt_positions_xyz - pred_positions_xyz) ** 2, axis=1))))


def rpe(gt_poses_world_cam: np.ndarray, pred_poses_world_cam: np.ndarray) -> tuple[float, float]:
    """Frame-to-frame relative pose error: (mean translation error in m, mean rotation error in deg)."""
    gt_step = invert(gt_poses_world_cam[:-1]) @ gt_poses_world_cam[1:]
    pred_step = invert(pred_poses_world_cam[:-1]) @ pred_poses_world_cam[1:]
    error = invert(gt_step) @ pred_step  # (N-1, 4, 4)
    trans_m = np.linalg.norm(error[:, :3, 3], axis=1)
    rot_deg = np.degrees(rotation_angle(error[:, :3, :3]))
    return float(trans_m.mean()), float(rot_deg.mean())


def associate_timestamps(
    gt_timestamps_s: np.ndarray, pred_timestamps_s: np.ndarray, *, tol_s: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """Match each predicted stamp to the nearest ground-truth stamp within ``tol_s``, one to one.

    Returns ``(gt_indices, pred_indices)``, both (M,), in increasing ground-truth time.
    """
    gt_t = np.asarray(gt_timestamps_s, dtype=np.float64)
    pred_t = np.asarray(pred_timestamps_s, dtype=np.float64)
    if len(gt_t) == 0 or len(pred_t) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    gt_order = np.argsort(gt_t, kind="stable")
    gt_sorted = gt_t[gt_order]
    right = np.clip(np.searchsorted(gt_sorted, pred_t), 0, len(gt_sorted) - 1)
    left = np.clip(right - 1, 0, None)
    nearest = np.where(np.abs(gt_sorted[left] - pred_t) <= np.abs(gt_sorted[right] - pred_t), left, right)
    diff = np.abs(gt_sorted[nearest] - pred_t)
    # Closest pairs claim their ground-truth stamp first, so a coarse prediction cannot steal it.
    gt_used = np.zeros(len(gt_sorted), dtype=bool)
    pairs = []
    for pred_i in np.argsort(diff, kind="stable"):
        if diff[pred_i] > tol_s:
            break
        if not gt_used[nearest[pred_i]]:
            gt_used[nearest[pred_i]] = True
            pairs.append((gt_order[nearest[pred_i]], pred_i))
    pairs.sort(key=lambda pair: gt_t[pair[0]])
    gt_indices = np.array([p[0] for p in pairs], dtype=np.int64)
    pred_indices = np.array([p[1] for p in pairs], dtype=np.int64)
    return gt_indices, pred_indices


def _check_trajectories(gt_poses_world_cam: np.ndarray, pred_poses_world_cam: np.ndarray) -> None:
    for name, poses in (("ground-truth", gt_poses_world_cam), ("predicted", pred_poses_world_cam)):
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise InputError(f"expected {name} poses of shape (N, 4, 4), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            bad = int(np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))[0])
            raise InputError(f"{name} pose {bad} is not finite (NaN or inf)")
    if len(gt_poses_world_cam) != len(pred_poses_world_cam):
        raise InputError(
            f"expected as many predicted as ground-truth poses, got {len(pred_poses_world_cam)} "
            f"predicted and {len(gt_poses_world_cam)} ground-truth"
        )
    if len(gt_poses_world_cam) < 2:
        raise InputError(f"expected at least 2 poses to evaluate, got {len(gt_poses_world_cam)}")


def _pooled(segments: SegmentErrors, select: np.ndarray) -> tuple[float, float]:
    return (
        float(segments.t_err_per_m[select].mean() * 100.0),
        float(np.degrees(segments.r_err_rad_per_m[select].mean()) * 100.0),
    )


def evaluate(
    gt_poses_world_cam: np.ndarray, pred_poses_world_cam: np.ndarray, *, align: str = "none"
) -> EvaluationResult:
    """All metrics of a predicted against a ground-truth trajectory, both (N, 4, 4) ``T_world_cam``.

    A wildly wrong prediction may overflow a metric to infinity: that is a result (reported as
    null with its reason in the JSON), not a warning to print.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return _evaluate(gt_poses_world_cam, pred_poses_world_cam, align=align)


def _evaluate(
    gt_poses_world_cam: np.ndarray, pred_poses_world_cam: np.ndarray, *, align: str
) -> EvaluationResult:
    gt_poses = np.asarray(gt_poses_world_cam, dtype=np.float64)
    pred_poses = np.asarray(pred_poses_world_cam, dtype=np.float64)
    if align not in ALIGNMENTS:
        raise InputError(f"unknown alignment {align!r}; expected one of {', '.join(ALIGNMENTS)}")
    _check_trajectories(gt_poses, pred_poses)
    gt_poses = relative_to_first(gt_poses)
    pred_poses = relative_to_first(pred_poses)
    gt_positions_xyz = gt_poses[:, :3, 3]
    pred_positions_xyz = pred_poses[:, :3, 3]
    gt_length_m = float(path_length(gt_positions_xyz)[-1])
    reasons: dict[str, str] = {}

    try:
        alignment = align_positions(gt_positions_xyz, pred_positions_xyz, align=align)
    except InputError as exc:
        alignment = None
        for key in ("scale", "ate_rmse_m", "t_rel_pct", "rpe_trans_m"):
            reasons[key] = f"alignment {align!r} failed: {exc}"
    # Rotation errors do not depend on the scale, so they survive a failed scale estimate.
    scale = alignment.scale if alignment is not None else 1.0
    pred_scaled = pred_poses.copy()
    pred_scaled[:, :3, 3] *= scale

    segments = kitti_segment_errors(gt_poses, pred_scaled)
    t_rel_pct = r_rel = None
    if len(segments):
        t_rel_pct, r_rel = _pooled(segments, np.ones(len(segments), dtype=bool))
    else:
        reasons["t_rel_pct"] = reasons["r_rel_deg_per_100m"] = (
            f"the ground-truth path is {gt_length_m:.1f} m long; the shortest KITTI segment needs more than "
            f"{KITTI_SEGMENT_LENGTHS_M[0]:.0f} m"
        )
    per_length = []
    missing = []
    for length_m in KITTI_SEGMENT_LENGTHS_M:
        select = segments.length_m == length_m
        count = int(select.sum())
        if count:
            t_len, r_len = _pooled(segments, select)
            if alignment is None:
                t_len = None
            per_length.append(LengthErrors(length_m, t_len, r_len, count))
        else:
            missing.append(f"{length_m:.0f}")
            per_length.append(LengthErrors(length_m, None, None, 0))
    if missing:
        reasons["per_length"] = (
            f"no segment of {', '.join(missing)} m fits in the {gt_length_m:.1f} m ground-truth path"
        )

    rpe_trans_m, rpe_rot_deg = rpe(gt_poses, pred_scaled)
    return EvaluationResult(
        t_rel_pct=t_rel_pct if alignment is not None else None,
        r_rel_deg_per_100m=r_rel,
        segments=len(segments),
        per_length=tuple(per_length),
        ate_rmse_m=ate_rmse(gt_positions_xyz, alignment.apply(pred_positions_xyz))
        if alignment is not None
        else None,
        rpe_trans_m=rpe_trans_m if alignment is not None else None,
        rpe_rot_deg=rpe_rot_deg,
        align=align,
        scale=alignment.scale if alignment is not None else None,
        frames=len(gt_poses),
        gt_length_m=gt_length_m,
        reasons=reasons,
    )


def format_metric(value: float | None, spec: str, *, null: str = "null") -> str:
    """A metric as text with ``spec``; ``null`` for one that could not be computed (None)."""
    return null if value is None else format(value, spec)


def format_table(result: EvaluationResult) -> str:
    """A compact text table of ``result``, ending with the reason for each null metric."""
    lines = [
        f"frames {result.frames}, ground-truth path {result.gt_length_m:.1f} m, "
        f"align {result.align}, scale {format_metric(result.scale, '.4f')}",
        f"  t_rel  {format_metric(result.t_rel_pct, '9.3f')} %          over {result.segments} segments",
        f"  r_rel  {format_metric(result.r_rel_deg_per_100m, '9.3f')} deg/100m",
        f"  ATE    {format_metric(result.ate_rmse_m, '9.3f')} m (RMSE)",
        f"  RPE    {format_metric(result.rpe_trans_m, '9.4f')} m/frame, {format_metric(result.rpe_rot_deg, '.4f')} deg/frame",
        "  length_m   t_rel_%   r_rel_deg/100m   segments",
    ]
    for entry in result.per_length:
        lines.append(
            f"  {entry.length_m:8.0f}  {format_metric(entry.t_rel_pct, '8.3f'):>8}  "
            f"{format_metric(entry.r_rel_deg_per_100m, '15.3f'):>15}   {entry.segments:8d}"
        )
    for key, reason in result.reasons.items():
        lines.append(f"null {key}: {reason}")
    return "\n".join(lines)
