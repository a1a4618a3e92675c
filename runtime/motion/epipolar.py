"""Two-view motion from dense optical flow: the essential matrix of a sampled flow grid.

A pixel ``p1`` of the previous frame moves to ``p2 = p1 + flow(p1)`` in the current one. Given the
previous frame, only the better-textured half of a finer grid is used (:func:`textured_correspondences`):
where the image cannot pin the flow down, dense flow is smoothed in from the neighbours, and the
essential matrix of all of it was biased. With normalised coordinates ``x = K^-1 p``, undistorted
where the camera has lens distortion (so a non-square pixel, e.g. a squashed frame, costs nothing),
``cv2.findEssentialMat`` (RANSAC, five-point) finds ``E`` with ``x2^T E x1 = 0`` and
``cv2.recoverPose`` keeps the decomposition that puts the points in front of both cameras:
``X_curr = R X_prev + t`` with ``|t| = 1``. In deepvo's convention that is
``T_prev_curr = inv([R | t])``: rotation ``R^T`` and unit translation ``-R^T t``.

Two motions have no essential matrix and are detected first:

* standstill: the flow is tiny everywhere, so the motion is zero (RANSAC would fit noise);
* too little parallax: once the rotation is taken out, the points barely move, so the
  translation direction is noise (pure rotation, or a car at walking pace or standing). The
  rotation is still well defined: it is fit alone (``x2 ~ R x1`` for every point, Kabsch on the
  bearing vectors) and returned with a zero translation.

The degenerate cases and too few RANSAC inliers are reported in ``status``; the caller picks
another motion for them.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera.intrinsics import CameraIntrinsics
from ..poses.se3 import rotation_angle

STATUSES = ("essential", "static", "few_inliers", "low_parallax")


@dataclass(frozen=True)
class EpipolarConfig:
    """Sampling, RANSAC and degeneracy thresholds, in pixels of the flow's resolution."""

    # Every 10th flow vector at 384x128 (about 450 points); smaller frames sample more densely so
    # they keep about as many points (see grid_step), larger ones keep this step.
    grid_step_px: int = 10
    border_px: int = 4
    # With the previous frame's texture: a grid this fine (970 points at 384x128), of which this
    # share with the highest Shi-Tomasi score (the structure tensor's smaller eigenvalue) is kept.
    # DIS fills smooth asphalt and sky, and slides along lane lines (an edge fixes only the flow
    # across it), by smoothing from the neighbours: on the synthetic dashcam drives the essential
    # matrix of the whole grid pitched 0.036-0.041 deg a frame too much, the textured half's
    # 0.001-0.007, and on the KITTI 06 clip the whole grid turned 0.056 deg a frame, the textured
    # half 0.008 (docs/road_scale.md).
    textured_grid_step_px: int = 7
    textured_share: float = 0.5
    ransac_threshold_px: float = 0.5
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 200
    # recoverPose triangulates every point it is given four times (an SVD each) only to pick one
    # of E's four decompositions; R and t are E's either way, and a few dozen inliers settle the
    # choice: an even stride through the inliers keeps at least this many (30-59).
    cheirality_points: int = 30
    # 95th percentile of the flow magnitude below this: the camera stands still.
    static_flow_px: float = 0.25
    min_inliers: int = 40
    min_inlier_ratio: float = 0.25
    # Rotation-compensated flow of the inliers (this percentile of it) below this: translation
    # direction is noise.
    min_parallax_px: float = 0.3
    parallax_percentile: float = 80.0
    # A rotation this large between two frames is no car's: the essential matrix of an almost
    # static pair decomposes into the twisted (180 degree) solution, which cheirality cannot tell.
    max_rotation_deg: float = 20.0


@dataclass(frozen=True)
class TwoViewMotion:
    """One frame pair's geometry: R and t for ``'essential'``, R alone (a pure-rotation fit) for ``'low_parallax'``."""

    status: str
    R_prev_curr: np.ndarray  # (3, 3) rotation of the current camera in the previous camera's frame
    t_prev_curr_unit: np.ndarray  # (3,) unit direction of the current camera's centre, previous frame
    x1: np.ndarray  # (N, 2) normalised inlier coordinates in the previous frame
    x2: np.ndarray  # (N, 2) the same points in the current frame
    inliers: int
    points: int
    parallax_px: float

    @property
    def ok(self) -> bool:
        return self.status == "essential"


@functools.lru_cache(maxsize=16)
def grid_pixels(*, width: int, height: int, step_px: int, border_px: int) -> np.ndarray:
    """(N, 2) integer pixels (x, y) of a regular grid inside a ``width`` x ``height`` frame, cached."""
    v, u = np.mgrid[border_px : height - border_px : step_px, border_px : width - border_px : step_px]
    pixels = np.stack([u.ravel(), v.ravel()], axis=1)
    pixels.flags.writeable = False
    return pixels


def grid_correspondences(
    flow_2hw: np.ndarray, *, step_px: int, border_px: int
) -> tuple[np.ndarray, np.ndarray]:
    """(2, H, W) flow -> pixel pairs (N, 2) ``p1``, ``p2 = p1 + flow`` on a regular grid (finite flow only)."""
    _, height, width = flow_2hw.shape
    grid = grid_pixels(width=width, height=height, step_px=step_px, border_px=border_px)
    d = flow_2hw[:, grid[:, 1], grid[:, 0]].T  # (N, 2) [dx, dy]
    keep = np.all(np.isfinite(d), axis=1)
    p1 = grid[keep].astype(np.float64)
    return p1, p1 + d[keep]


def texture_score(gray: np.ndarray) -> np.ndarray:
    """(H, W) float32 Shi-Tomasi score of a gray frame: how well each neighbourhood fixes the flow."""
    return cv2.cornerMinEigenVal(np.asarray(gray, np.float32), 5)


def textured_correspondences(
    flow_2hw: np.ndarray, texture: np.ndarray, *, step_px: int, border_px: int, share: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`grid_correspondences` less all but the ``share`` of them whose ``texture`` (H, W) is highest."""
    p1, p2 = grid_correspondences(flow_2hw, step_px=step_px, border_px=border_px)
    if len(p1) == 0:
        return p1, p2
    score = texture[p1[:, 1].astype(int), p1[:, 0].astype(int)]
    # Exactly the best ``share``, ties or not: a flat frame (sky, a dark night, black borders) scores
    # zero over much of the grid, and a threshold on the score would keep all of it.
    count = min(len(p1), max(1, math.ceil(share * len(p1))))
    keep = np.sort(np.argpartition(-score, count - 1)[:count])
    return p1[keep], p2[keep]


REFERENCE_PIXELS = 384 * 128  # the frame size the grid steps are given for


def grid_step(step_px: int, *, width: int, height: int) -> int:
    """``step_px`` (meant for 384x128) for a ``width`` x ``height`` flow: finer below that size, never coarser."""
    shrink = min(1.0, float(np.sqrt(width * height / REFERENCE_PIXELS)))
    return max(2, round(step_px * shrink))


def percentile(values: np.ndarray, q: float) -> float:
    """``np.percentile(values, q)`` (linear interpolation) by partial sorting: a tenth of its cost on a few hundred values."""
    n = len(values)
    position = q / 100.0 * (n - 1)
    low = int(np.floor(position))
    high = min(low + 1, n - 1)
    part = np.partition(values, (low, high))
    return float(part[low] + (position - low) * (part[high] - part[low]))


def _small_rotation_pose(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E's decomposition with the smaller rotation, ``t`` signed to put more of the (N, 2) points in front."""
    R1, R2, t = cv2.decomposeEssentialMat(E)
    R = R1 if rotation_angle(R1) <= rotation_angle(R2) else R2
    h1, h2 = np.column_stack([x1, np.ones(len(x1))]), np.column_stack([x2, np.ones(len(x2))])
    a = np.cross(h2, h1 @ R.T)  # depth z1 of each point solves z1 a = -(x2 x t)
    b = np.cross(h2, np.broadcast_to(t.ravel(), h2.shape))
    in_front = int((-np.einsum("ij,ij->i", a, b) > 0).sum())
    return R, (t if 2 * in_front >= len(x1) else -t)


def _rotated(x: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Normalised points ``x`` rotated by ``R`` and projected back to z = 1."""
    h = np.column_stack([x, np.ones(len(x))]) @ R.T
    return h[:, :2] / h[:, 2:3]


def _degenerate(
    status: str,
    points: int,
    inliers: int = 0,
    parallax_px: float = 0.0,
    R_prev_curr: np.ndarray | None = None,
) -> TwoViewMotion:
    empty = np.zeros((0, 2))
    R = np.eye(3) if R_prev_curr is None else R_prev_curr
    return TwoViewMotion(status, R, np.zeros(3), empty, empty, inliers, points, parallax_px)


def _bearings(x: np.ndarray) -> np.ndarray:
    h = np.column_stack([x, np.ones(len(x))])
    return h / np.linalg.norm(h, axis=1, keepdims=True)


def rotation_only(x1: np.ndarray, x2: np.ndarray, *, outlier_factor: float = 3.0) -> np.ndarray:
    """``R_prev_curr`` of a camera that only turned: Kabsch on the (N, 2) normalised pairs' bearings.

    Points that moved more than ``outlier_factor`` times the median residual (a passing car, a
    bad flow vector) are dropped and the fit repeated once.
    """
    b1, b2 = _bearings(x1), _bearings(x2)
    keep = np.ones(len(b1), dtype=bool)
    for _ in range(2):
        u, _, vt = np.linalg.svd(b1[keep].T @ b2[keep])  # H = sum b1 b2^T
        d = np.sign(np.linalg.det(vt.T @ u.T))
        R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T  # b2 ~ R b1, i.e. X_curr = R X_prev
        residual = np.linalg.norm(b2 - b1 @ R.T, axis=1)
        keep = residual <= outlier_factor * max(float(np.median(residual)), 1e-9)
    return R.T


def estimate_two_view(
    flow_2hw: np.ndarray,
    camera: CameraIntrinsics,
    config: EpipolarConfig = EpipolarConfig(),
    *,
    texture: np.ndarray | None = None,
) -> TwoViewMotion:
    """Relative motion of the frame pair whose (2, H, W) flow at ``camera``'s resolution is given.

    ``texture`` is :func:`texture_score` of the previous frame at the flow's resolution; without
    it every point of the grid is used.
    """
    if flow_2hw.shape[1:] != (camera.height, camera.width):
        raise ValueError(
            f"flow of shape {flow_2hw.shape} does not match the camera's {camera.width}x{camera.height}"
        )
    if texture is None:
        step = grid_step(config.grid_step_px, width=camera.width, height=camera.height)
        p1, p2 = grid_correspondences(flow_2hw, step_px=step, border_px=config.border_px)
    else:
        if texture.shape != flow_2hw.shape[1:]:
            raise ValueError(
                f"texture of shape {texture.shape} does not match the flow's {flow_2hw.shape[1:]}"
            )
        step = grid_step(config.textured_grid_step_px, width=camera.width, height=camera.height)
        p1, p2 = textured_correspondences(
            flow_2hw, texture, step_px=step, border_px=config.border_px, share=config.textured_share
        )
    n = len(p1)
    if n < config.min_inliers:
        return _degenerate("few_inliers", n)
    magnitude = np.linalg.norm(p2 - p1, axis=1)
    if percentile(magnitude, 95) < config.static_flow_px:
        return _degenerate("static", n)
    # Normalised and undistorted: a dashcam lens bends the lines the epipolar geometry needs straight.
    x1, x2 = camera.undistort_points(p1), camera.undistort_points(p2)
    # RANSAC measures in normalised units; one pixel is 1/f of them (geometric mean for non-square pixels).
    focal = float(np.sqrt(camera.fx * camera.fy))
    E, mask = cv2.findEssentialMat(
        x1,
        x2,
        np.eye(3),
        # OpenCV's USAC RANSAC (PROSAC sampling, local optimisation): as accurate as cv2.RANSAC's
        # plain loop on flow grids and several times faster, which the 5 ms budget needs.
        method=cv2.USAC_DEFAULT,
        prob=config.ransac_confidence,
        threshold=config.ransac_threshold_px / focal,
        maxIters=config.ransac_max_iters,
    )
    if E is None or mask is None:
        return _degenerate("few_inliers", n)
    keep = mask.ravel() > 0
    inliers = int(keep.sum())
    if inliers < max(config.min_inliers, config.min_inlier_ratio * n):
        return _degenerate("few_inliers", n, inliers)
    # Several solutions come stacked (3k, 3) when the five-point problem is ambiguous; USAC returns one.
    subset = np.flatnonzero(keep)[:: max(1, inliers // config.cheirality_points)]
    _, R, t, _ = cv2.recoverPose(E[:3], x1[subset], x2[subset], np.eye(3))
    if math.degrees(rotation_angle(R)) > config.max_rotation_deg:
        # The twisted pair: far points barely move, so cheirality can prefer E's 180-degree
        # decomposition. A car turns little between frames: take E's smaller rotation, and the
        # sign of t that puts more inliers in front.
        R, t = _small_rotation_pose(E[:3], x1[keep], x2[keep])
    if math.degrees(rotation_angle(R)) > config.max_rotation_deg:
        return _degenerate("low_parallax", n, inliers, R_prev_curr=rotation_only(x1, x2))
    x1_in, x2_in = x1[keep], x2[keep]
    # Parallax: what is left of the flow once the rotation is removed (x1 rotated into frame 2).
    # Of the nearer part of the scene: a sky or far hills filling half the frame move by nothing
    # once the rotation is out, however fast the car goes.
    parallax_px = percentile(
        np.linalg.norm((x2_in - _rotated(x1_in, R)) * focal, axis=1), config.parallax_percentile
    )
    if parallax_px < config.min_parallax_px:
        return _degenerate("low_parallax", n, inliers, parallax_px, R_prev_curr=rotation_only(x1, x2))
    t = t.ravel()
    R_prev_curr = R.T
    t_prev_curr = -R.T @ (t / np.linalg.norm(t))
    return TwoViewMotion("essential", R_prev_curr, t_prev_curr, x1_in, x2_in, inliers, n, parallax_px)
