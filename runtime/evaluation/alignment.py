"""Trajectory alignment: the scale, rigid motion or similarity taking predicted positions onto the ground truth.

Every alignment is estimated on positions after both trajectories are expressed relative to their
first pose (:func:`relative_to_first`); ``none`` is the identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..poses.se3 import invert

ALIGNMENTS = ("none", "scale", "se3", "sim3")
# Below this mean squared spread (m^2) a predicted trajectory has no extent to estimate a scale from.
DEGENERATE_SPREAD_M2 = 1e-12


@dataclass(frozen=True)
class Alignment:
    """A similarity ``x -> scale * R @ x + t`` taking predicted positions onto the ground truth."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    scale: float

    def apply(self, positions_xyz: np.ndarray) -> np.ndarray:
        """(N, 3) positions -> (N, 3) aligned positions."""
        return self.scale * positions_xyz @ self.R.T + self.t


IDENTITY_ALIGNMENT = Alignment(R=np.eye(3), t=np.zeros(3), scale=1.0)


def umeyama_alignment(
    source_xyz: np.ndarray, target_xyz: np.ndarray, *, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R (3, 3), t (3,), scale)`` with ``target ~ scale * R @ source + t`` (Umeyama 1991).

    ``source_xyz`` and ``target_xyz`` are (N, 3) corresponding positions. A collinear trajectory leaves
    the rotation about its line free; any minimiser is returned, so the residual is still the least one.
    """
    source_xyz = np.asarray(source_xyz, dtype=np.float64)
    target_xyz = np.asarray(target_xyz, dtype=np.float64)
    if source_xyz.shape != target_xyz.shape or source_xyz.ndim != 2 or source_xyz.shape[1] != 3:
        raise InputError(
            f"expected two (N, 3) position arrays of equal shape, got {source_xyz.shape} and {target_xyz.shape}"
        )
    mean_source = source_xyz.mean(axis=0)
    mean_target = target_xyz.mean(axis=0)
    centred_source = source_xyz - mean_source
    centred_target = target_xyz - mean_target
    spread_source = np.mean(np.sum(centred_source**2, axis=1))
    covariance = centred_target.T @ centred_source / len(source_xyz)  # (3, 3)
    U, singular_values, Vt = np.linalg.svd(covariance)
    signs = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        signs[2] = -1.0  # a reflection would fit better; the best proper rotation flips the weakest axis
    R = (U * signs) @ Vt
    scale = 1.0
    if with_scale:
        if spread_source <= DEGENERATE_SPREAD_M2:
            raise InputError(
                f"cannot estimate a scale: the {len(source_xyz)} predicted positions do not move "
                f"(mean squared spread {spread_source:.3g} m^2)"
            )
        scale = float(np.dot(singular_values, signs) / spread_source)
    t = mean_target - scale * R @ mean_source
    return R, t, scale


def align_positions(gt_positions_xyz: np.ndarray, pred_positions_xyz: np.ndarray, *, align: str) -> Alignment:
    """The alignment ``align`` (one of ALIGNMENTS) of (N, 3) predicted onto ground-truth positions.

    A scale cannot be estimated against a ground truth that does not move (every scale fits it, and
    least squares would pick 0, scoring any prediction as perfect): that is an InputError, which
    metrics.evaluate reports as a degenerate alignment.
    """
    if align == "none":
        return IDENTITY_ALIGNMENT
    if align in ("scale", "sim3"):
        gt_spread = float(np.mean(np.sum((gt_positions_xyz - gt_positions_xyz.mean(axis=0)) ** 2, axis=1)))
        if gt_spread <= DEGENERATE_SPREAD_M2:
            raise InputError(
                f"degenerate: the ground truth does not move (mean squared spread {gt_spread:.3g} m^2), so no "
                "scale can be estimated; use --align none or se3"
            )
    if align == "scale":
        # Least squares about the origin, which is the shared first pose: min_s sum |g - s p|^2.
        pred_energy = float(np.sum(pred_positions_xyz**2))
        if pred_energy <= DEGENERATE_SPREAD_M2 * len(pred_positions_xyz):
            raise InputError(
                f"cannot estimate a scale: the {len(pred_positions_xyz)} predicted positions stay at the start"
            )
        scale = float(np.sum(gt_positions_xyz * pred_positions_xyz)) / pred_energy
        return Alignment(R=np.eye(3), t=np.zeros(3), scale=scale)
    if align in ("se3", "sim3"):
        R, t, scale = umeyama_alignment(pred_positions_xyz, gt_positions_xyz, with_scale=align == "sim3")
        return Alignment(R=R, t=t, scale=scale)
    raise InputError(f"unknown alignment {align!r}; expected one of {', '.join(ALIGNMENTS)}")


def relative_to_first(poses_world_cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses re-expressed in the first pose's frame, so the trajectory starts at identity."""
    return invert(poses_world_cam[0]) @ poses_world_cam


def aligned_positions(
    gt_poses_world_cam: np.ndarray, pred_poses_world_cam: np.ndarray, *, align: str = "none"
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) ground-truth and aligned predicted positions, both relative to their first pose (for plots)."""
    gt_positions_xyz = relative_to_first(gt_poses_world_cam)[:, :3, 3]
    pred_positions_xyz = relative_to_first(pred_poses_world_cam)[:, :3, 3]
    alignment = align_positions(gt_positions_xyz, pred_positions_xyz, align=align)
    return gt_positions_xyz, alignment.apply(pred_positions_xyz)
