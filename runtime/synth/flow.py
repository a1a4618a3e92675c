"""Ground-truth optical flow of a static scene from depth, relative pose and intrinsics."""

from __future__ import annotations

import cv2
import numpy as np

from ..camera.intrinsics import CameraIntrinsics
from .render import NEAR_M


def flow_from_depth(
    depth: np.ndarray,
    T_next_cur: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    depth_next: np.ndarray | None = None,
    occlusion_tol: float = 0.03,
) -> np.ndarray:
    """Exact flow of a static scene: (2, H, W) float32 [dx, dy] from this frame to the next.

    A pixel's flow is ``project(T_next_cur @ unproject(p, depth)) - p``; it is NaN where the
    depth is infinite (sky), where the point leaves the next image, and, given ``depth_next``,
    where something nearer covers it in the next frame.
    """
    k = intrinsics
    height, width = depth.shape
    u = np.arange(width, dtype=np.float64)[None, :]
    v = np.arange(height, dtype=np.float64)[:, None]
    z = depth.astype(np.float64)
    finite = np.isfinite(z)
    z = np.where(finite, z, 1.0)
    X = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z])  # (3, H, W) in this camera
    R, t = T_next_cur[:3, :3], T_next_cur[:3, 3]
    Xn = np.einsum("ij,jhw->ihw", R, X) + t[:, None, None]
    zn = Xn[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        un = k.fx * Xn[0] / zn + k.cx
        vn = k.fy * Xn[1] / zn + k.cy
    valid = finite & (zn > NEAR_M) & (un >= 0) & (un <= width - 1) & (vn >= 0) & (vn <= height - 1)
    if depth_next is not None:
        seen = cv2.remap(
            depth_next.astype(np.float32),
            np.where(valid, un, -1).astype(np.float32),
            np.where(valid, vn, -1).astype(np.float32),
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        valid &= zn <= seen * (1.0 + occlusion_tol) + 0.05
    flow = np.stack([un - u, vn - v]).astype(np.float32)
    flow[:, ~valid] = np.nan
    return flow
