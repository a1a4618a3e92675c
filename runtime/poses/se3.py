"""SE(3) pose geometry in deepvo's conventions (numpy and scipy only).

Conventions (the whole project uses these; names carry their frames):

* ``T_world_cam`` is a 4x4 camera-to-world transform. KITTI pose files store its top 3x4 rows,
  row-major. Camera axes: x right, y down, z forward.
* A model step predicts ``T_prev_curr = inv(T_world_prev) @ T_world_curr``: the current camera's
  pose expressed in the previous camera's frame.
* That motion is a 6-vector ``[yaw, pitch, roll, tx, ty, tz]``: scipy's *intrinsic* ``'YXZ'``
  Euler angles in radians (yaw about the camera's y axis, which points down, then pitch about the
  new x axis, then roll about the new z axis) and the translation in metres, in the previous
  camera's frame.
* Poses compose as ``T_world_curr = T_world_prev @ T_prev_curr``.

Why not the seed tutorial's formulation: it differenced *absolute* Euler angles and used
chunk-relative translations, which is only approximately a relative motion and cannot be
streamed. The exact relative SE(3) above composes over any length.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError

EULER_ORDER = "YXZ"
ANGLE_NAMES = ("yaw", "pitch", "roll")
TRANSLATION_NAMES = ("tx", "ty", "tz")


def to_homogeneous(poses_3x4: np.ndarray) -> np.ndarray:
    """Turn (..., 3, 4) or flat (..., 12) poses into (..., 4, 4) homogeneous matrices."""
    poses = np.asarray(poses_3x4, dtype=np.float64)
    if poses.shape[-1] == 12:
        poses = poses.reshape(*poses.shape[:-1], 3, 4)
    if poses.shape[-2:] == (4, 4):
        return poses.copy()
    if poses.shape[-2:] != (3, 4):
        raise ValueError(f"expected poses of shape (..., 3, 4), (..., 12) or (..., 4, 4), got {poses.shape}")
    out = np.zeros(poses.shape[:-2] + (4, 4))
    out[..., :3, :] = poses
    out[..., 3, 3] = 1.0
    return out


def invert(T: np.ndarray) -> np.ndarray:
    """Invert (..., 4, 4) rigid transforms exactly (transpose the rotation, no general inverse)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    R_inv = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = R_inv
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_inv, t)
    out[..., 3, 3] = 1.0
    return out


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Project (..., 3, 3) matrices onto the nearest rotation (SVD), removing accumulated drift."""
    R = np.asarray(R)
    if not np.all(np.isfinite(R)):
        # The SVD would fail with "did not converge", which says nothing about where the NaN came from.
        raise InputError(
            f"expected finite rotation matrices, got {int(np.size(R) - np.isfinite(R).sum())} non-finite "
            f"entries in an array of shape {R.shape}"
        )
    U, _, Vt = np.linalg.svd(R)
    det = np.linalg.det(U @ Vt)
    D = np.ones(R.shape[:-2] + (3,))
    D[..., 2] = np.sign(det)
    return (U * D[..., None, :]) @ Vt


def euler_to_matrix(angles_ypr: np.ndarray) -> np.ndarray:
    """(..., 3) intrinsic 'YXZ' angles [yaw, pitch, roll] in radians -> (..., 3, 3) rotations."""
    angles = np.asarray(angles_ypr, dtype=np.float64)
    flat = angles.reshape(-1, 3)
    return Rotation.from_euler(EULER_ORDER, flat).as_matrix().reshape(angles.shape[:-1] + (3, 3))


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) intrinsic 'YXZ' angles [yaw, pitch, roll] in radians."""
    # Closed form of R = Ry(yaw) Rx(pitch) Rz(roll), scipy's convention for EULER_ORDER 'YXZ': its
    # Rotation costs ~0.4 ms a call, a tenth of the geometry stage's budget for one frame pair.
    # Unlike scipy it reads R as given, without projecting it onto a rotation first.
    R = np.asarray(R, dtype=np.float64)
    cos_pitch = np.hypot(R[..., 1, 0], R[..., 1, 1])
    pitch = np.arctan2(-R[..., 1, 2], cos_pitch)
    locked = cos_pitch < 1e-9  # pitch of +-90 degrees: only yaw +- roll is defined; roll is set to 0
    yaw = np.where(locked, np.arctan2(-R[..., 2, 0], R[..., 0, 0]), np.arctan2(R[..., 0, 2], R[..., 2, 2]))
    roll = np.where(locked, 0.0, np.arctan2(R[..., 1, 0], R[..., 1, 1]))
    return np.stack([yaw, pitch, roll], axis=-1)


def pose_to_vec6(T_prev_curr: np.ndarray) -> np.ndarray:
    """(..., 4, 4) relative motions -> (..., 6) vectors [yaw, pitch, roll, tx, ty, tz]."""
    return np.concatenate([matrix_to_euler(T_prev_curr[..., :3, :3]), T_prev_curr[..., :3, 3]], axis=-1)


def vec6_to_pose(motion_6: np.ndarray) -> np.ndarray:
    """(..., 6) vectors [yaw, pitch, roll, tx, ty, tz] -> (..., 4, 4) relative motions."""
    motion = np.asarray(motion_6, dtype=np.float64)
    T = np.zeros(motion.shape[:-1] + (4, 4))
    T[..., :3, :3] = euler_to_matrix(motion[..., :3])
    T[..., :3, 3] = motion[..., 3:]
    T[..., 3, 3] = 1.0
    return T


def relative_motions(poses_world_cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) absolute poses -> (N-1, 4, 4) motions ``T_prev_curr = inv(T_world_prev) @ T_world_curr``."""
    poses = to_homogeneous(poses_world_cam)
    return invert(poses[:-1]) @ poses[1:]


def absolute_to_relative(poses_world_cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) absolute poses -> (N-1, 6) motion vectors, each in the previous camera's frame."""
    return pose_to_vec6(relative_motions(poses_world_cam))


def relative_to_absolute(motions_6: np.ndarray, T_world_start: np.ndarray | None = None) -> np.ndarray:
    """(N-1, 6) motion vectors -> (N, 4, 4) absolute poses starting at ``T_world_start`` (identity)."""
    integrator = PoseIntegrator(T_world_start)
    out = [integrator.T_world_cam]
    for motion in np.asarray(motions_6, dtype=np.float64).reshape(-1, 6):
        out.append(integrator.step(motion))
    return np.stack(out)


def change_camera_frame(poses_world_cam0: np.ndarray, T_cam0_camk: np.ndarray) -> np.ndarray:
    """Express camera-0 poses as camera-k poses in camera-k's first frame: T0k^-1 @ T_w0 @ T0k."""
    poses = to_homogeneous(poses_world_cam0)
    return invert(T_cam0_camk) @ poses @ T_cam0_camk


class PoseIntegrator:
    """Streams relative motions into absolute poses, keeping rotations orthonormal."""

    def __init__(self, T_world_start: np.ndarray | None = None) -> None:
        self.T_world_cam = np.eye(4) if T_world_start is None else to_homogeneous(T_world_start)

    def step(self, motion_6: np.ndarray) -> np.ndarray:
        """Apply one motion [yaw, pitch, roll, tx, ty, tz] and return the new ``T_world_cam``."""
        T_world_curr = self.T_world_cam @ vec6_to_pose(motion_6)
        # Products of float rotations drift off SO(3) over thousands of steps; re-project each time.
        T_world_curr[:3, :3] = orthonormalize(T_world_curr[:3, :3])
        self.T_world_cam = T_world_curr
        return T_world_curr.copy()


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians of (..., 3, 3) rotations, robust near zero and pi."""
    R = np.asarray(R, dtype=np.float64)
    # arccos((trace-1)/2) loses half the digits near 0; atan2 of the skew part and trace does not.
    skew = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    sin2 = np.linalg.norm(skew, axis=-1)
    cos2 = np.trace(R, axis1=-2, axis2=-1) - 1.0
    return np.arctan2(sin2, cos2)


def matrix_to_quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions [qw, qx, qy, qz] with qw >= 0."""
    R = np.asarray(R, dtype=np.float64)
    q_xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q_wxyz = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1)
    q_wxyz *= np.where(q_wxyz[:, :1] < 0, -1.0, 1.0)
    return q_wxyz.reshape(R.shape[:-2] + (4,))


def quaternion_wxyz_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions [qw, qx, qy, qz] (normalised here) -> (..., 3, 3) rotations."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    flat = q.reshape(-1, 4)
    return Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_matrix().reshape(q.shape[:-1] + (3, 3))


def path_length(positions_xyz: np.ndarray) -> np.ndarray:
    """(N, 3) positions -> (N,) cumulative distance travelled, starting at 0."""
    steps = np.linalg.norm(np.diff(positions_xyz, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])
