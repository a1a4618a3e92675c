"""Read and write KITTI and TUM trajectory files.

* KITTI: one pose per line, the top 3x4 rows of ``T_world_cam`` as 12 row-major floats.
* TUM: one pose per line, ``t tx ty tz qx qy qz qw`` (timestamp in seconds, Hamilton quaternion).

Readers reject malformed rows with an :class:`InputError` naming the file, line and problem.
Rotations are checked against a tolerance, then projected onto SO(3): pose files carry 6-7
significant digits, and composing thousands of slightly non-orthonormal matrices would drift.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .se3 import matrix_to_quaternion_wxyz, orthonormalize, quaternion_wxyz_to_matrix

# KITTI's files round entries to ~7 significant digits, so R^T R deviates from I by ~1e-6.
ORTHONORMAL_TOL = 1e-4
QUATERNION_NORM_TOL = 1e-3


def _parse_rows(path: Path, n_cols: int, fmt: str) -> np.ndarray:
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: no such pose file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read pose file ({exc})") from None
    rows = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.split()
        if len(fields) != n_cols:
            raise InputError(f"{path}:{line_no}: expected {n_cols} numbers per {fmt} row, got {len(fields)}")
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise InputError(f"{path}:{line_no}: non-numeric value in {fmt} row: {stripped[:80]!r}") from None
        if not np.all(np.isfinite(values)):
            raise InputError(f"{path}:{line_no}: non-finite value in {fmt} row")
        rows.append(values)
    if not rows:
        raise InputError(f"{path}: empty pose file, expected at least one {fmt} row")
    return np.asarray(rows, dtype=np.float64)


def _check_rotations(path: Path, R: np.ndarray, line_numbers: np.ndarray) -> None:
    err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > ORTHONORMAL_TOL) | (det <= 0))
    if bad.size:
        i = bad[0]
        raise InputError(
            f"{path}:{line_numbers[i]}: rotation is not orthonormal "
            f"(max |R^T R - I| = {err[i]:.2e}, det = {det[i]:.4f}; expected within {ORTHONORMAL_TOL:g}, det 1)"
        )


def _data_line_numbers(path: Path) -> np.ndarray:
    lines = Path(path).read_text().splitlines()
    return np.array(
        [i for i, line in enumerate(lines, 1) if line.strip() and not line.strip().startswith("#")]
    )


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file into (N, 4, 4) ``T_world_cam`` matrices with exact rotations."""
    path = Path(path)
    rows = _parse_rows(path, 12, "KITTI")
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    _check_rotations(path, poses[:, :3, :3], _data_line_numbers(path))
    poses[:, :3, :3] = orthonormalize(poses[:, :3, :3])
    return poses


def format_kitti_row(T_world_cam: np.ndarray, *, digits: int = 10) -> str:
    """One KITTI line (no newline) for a 4x4 or 3x4 pose, ``digits`` significant digits per entry."""
    return " ".join(f"{v:.{digits - 1}e}" for v in np.asarray(T_world_cam)[:3, :4].reshape(-1))


def write_kitti_poses(path: str | Path, poses_world_cam: np.ndarray, *, digits: int = 10) -> None:
    """Write (N, 4, 4) or (N, 3, 4) poses as a KITTI pose file (17 digits: float64 round-trips exactly)."""
    Path(path).write_text("".join(format_kitti_row(T, digits=digits) + "\n" for T in poses_world_cam))


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file into ``(timestamps_s (N,), poses_world_cam (N, 4, 4))``."""
    path = Path(path)
    rows = _parse_rows(path, 8, "TUM")
    q_wxyz = rows[:, [7, 4, 5, 6]]
    norms = np.linalg.norm(q_wxyz, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > QUATERNION_NORM_TOL)
    if bad.size:
        line = _data_line_numbers(path)[bad[0]]
        raise InputError(
            f"{path}:{line}: quaternion is not unit length (norm {norms[bad[0]]:.6f}, "
            f"expected 1 within {QUATERNION_NORM_TOL:g})"
        )
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :3] = quaternion_wxyz_to_matrix(q_wxyz)
    poses[:, :3, 3] = rows[:, 1:4]
    poses[:, 3, 3] = 1.0
    return rows[:, 0].copy(), poses


def format_tum_row(timestamp_s: float, T_world_cam: np.ndarray) -> str:
    """One TUM line (no newline): ``t tx ty tz qx qy qz qw``."""
    T = np.asarray(T_world_cam)
    qw, qx, qy, qz = matrix_to_quaternion_wxyz(T[:3, :3])
    tx, ty, tz = T[:3, 3]
    return " ".join(f"{v:.9f}" for v in (timestamp_s, tx, ty, tz, qx, qy, qz, qw))


def write_tum_trajectory(path: str | Path, timestamps_s: np.ndarray, poses_world_cam: np.ndarray) -> None:
    """Write N timestamps and poses as a TUM file."""
    if len(timestamps_s) != len(poses_world_cam):
        raise ValueError(
            f"expected one timestamp per pose, got {len(timestamps_s)} and {len(poses_world_cam)}"
        )
    Path(path).write_text("".join(format_tum_row(t, T) + "\n" for t, T in zip(timestamps_s, poses_world_cam)))
