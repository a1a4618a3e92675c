"""Metric scale for two-view motion: the road plane under a camera of known height, filtered in time.

Two-view geometry gives the translation's direction only. Triangulated with a unit baseline,
the road below the horizon is a plane ``n . X = d`` (``n`` the unit normal pointing down, away
from the camera, ``d`` the camera's height over the road in baselines), so the baseline is
``camera_height_m / d`` metres. The plane is found by RANSAC over triangulated inliers and refit
by least squares; it is accepted only if its normal is near the camera's down (y) axis and the
points sit below the camera, so a wall or a van is not taken for the road.

Scale changes slowly (it is the distance driven per frame), so :class:`ScaleFilter` gives the
median of the last accepted measurements and rejects a new one far from it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

KITTI_CAMERA_HEIGHT_M = 1.65


@dataclass(frozen=True)
class GroundConfig:
    """Which triangulated points may be road, and how the plane is fit."""

    # Normalised image y (tan of the angle below the optical axis) a road point must exceed.
    min_y_norm: float = 0.12
    # Road pixels are sampled on this grid of the flow (model pixels at 384x128, finer for smaller
    # models: epipolar.grid_step) and re-tracked by
    # Lucas-Kanade from the dense flow, on the tracking image (the source frame, see MotionEstimator).
    step_px: int = 8
    border_px: int = 6
    lk_window_px: int = 11
    lk_levels: int = 0
    # Lucas-Kanade's minimum eigenvalue of the window's gradient matrix (per pixel, OpenCV's
    # normalisation): windows of flatter texture than this are not tracked.
    lk_min_eig: float = 1e-4
    # Forward-backward disagreement (tracking pixels) above which a track is dropped.
    max_fb_error_px: float = 1.0
    # Rotation-compensated flow a point needs (tracking pixels): less than this and its depth is noise.
    min_parallax_px: float = 1.0
    min_points: int = 20
    ransac_hypotheses: int = 150
    # Inlier band around a plane, as a fraction of the plane's distance (0.05 of 1.65 m: 8 cm).
    inlier_band: float = 0.05
    max_normal_angle_deg: float = 10.0
    min_inlier_ratio: float = 0.3
    seed: int = 0


@dataclass(frozen=True)
class GroundPlane:
    """A fitted road plane ``normal . X = distance`` in the previous camera's frame (unit baseline)."""

    normal: np.ndarray  # (3,) unit, pointing from the camera towards the road (+y: down)
    distance: float  # camera height over the road, in baselines
    inliers: int
    candidates: int


def refine_tracks(
    gray1: np.ndarray, gray2: np.ndarray, p1: np.ndarray, p2: np.ndarray, *, config: GroundConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Re-track (N, 2) pixel pairs with pyramidal Lucas-Kanade started from ``p2``; keep the consistent ones.

    Dense DIS flow is smoothed over weakly textured road and comes out short there, which makes
    the road look farther and the scale small. Lucas-Kanade on a small window, started from the
    dense flow, follows the road's own texture; tracking back from the result and requiring it to
    land on the start (forward-backward check) drops the pixels whose texture cannot say.
    """
    if len(p1) == 0:
        return p1, p2
    start = p1.astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.01)
    lk = {
        "winSize": (config.lk_window_px, config.lk_window_px),
        "maxLevel": config.lk_levels,
        "criteria": criteria,
        "flags": cv2.OPTFLOW_USE_INITIAL_FLOW,
        "minEigThreshold": config.lk_min_eig,
    }
    forward, ok_f, _ = cv2.calcOpticalFlowPyrLK(gray1, gray2, start, p2.astype(np.float32), **lk)
    back, ok_b, _ = cv2.calcOpticalFlowPyrLK(gray2, gray1, forward, start.copy(), **lk)
    keep = (ok_f.ravel() > 0) & (ok_b.ravel() > 0)
    keep &= np.linalg.norm(back - start, axis=1) < config.max_fb_error_px
    return p1[keep], forward[keep].astype(np.float64)


def triangulate_depths(x1: np.ndarray, x2: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Depth ``z1`` of each normalised pair with ``X2 = R X1 + t``, least squares in frame 2's rays."""
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    a = np.cross(h2, h1 @ R.T)  # z1 * a + b = 0 where b = x2 x t
    b = np.cross(h2, t)
    return -np.einsum("ij,ij->i", a, b) / np.maximum(np.einsum("ij,ij->i", a, a), 1e-18)


def _plane_through(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, 3, 3) point triples -> (k, 3) unit normals oriented down (+y) and (k,) distances."""
    normal = np.cross(points[:, 1] - points[:, 0], points[:, 2] - points[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = normal / np.maximum(length, 1e-12)
    normal *= np.where(normal[:, 1:2] < 0, -1.0, 1.0)
    return normal, np.einsum("ij,ij->i", normal, points[:, 0])


def fit_ground_plane(
    X: np.ndarray, config: GroundConfig = GroundConfig(), rng: np.random.Generator | None = None
) -> GroundPlane | None:
    """Robust road plane through (N, 3) points in the camera frame, or None if none is credible."""
    n = len(X)
    if n < config.min_points:
        return None
    rng = rng if rng is not None else np.random.default_rng(config.seed)
    triples = X[rng.integers(0, n, (config.ransac_hypotheses, 3))]  # (k, 3, 3)
    normals, distances = _plane_through(triples)
    cos_max = np.cos(np.radians(config.max_normal_angle_deg))
    credible = (normals[:, 1] > cos_max) & (distances > 0)
    if not credible.any():
        return None
    normals, distances = normals[credible], distances[credible]
    residual = np.abs(X @ normals.T - distances)  # (N, k)
    votes = (residual < config.inlier_band * distances).sum(axis=0)
    best = int(np.argmax(votes))
    normal, distance = normals[best], distances[best]
    for _ in range(2):  # least-squares refit on the inliers of the current plane
        inlier = np.abs(X @ normal - distance) < config.inlier_band * distance
        if inlier.sum() < 3:
            return None
        centre = X[inlier].mean(axis=0)
        normal = np.linalg.svd(X[inlier] - centre, full_matrices=False)[2][2]
        normal = normal if normal[1] > 0 else -normal
        distance = float(normal @ centre)
    inliers = int((np.abs(X @ normal - distance) < config.inlier_band * distance).sum())
    if normal[1] < cos_max or distance <= 0 or inliers < max(config.min_points, config.min_inlier_ratio * n):
        return None
    return GroundPlane(normal, distance, inliers, n)


def ground_candidates(
    x1: np.ndarray,
    x2: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    *,
    focal_px: float,
    config: GroundConfig = GroundConfig(),
) -> np.ndarray:
    """(M, 3) triangulated points of frame 1 (unit baseline) that may be road: low in the image, with parallax."""
    below = x1[:, 1] > config.min_y_norm
    x1, x2 = x1[below], x2[below]
    h1 = np.column_stack([x1, np.ones(len(x1))]) @ R.T
    parallax_px = np.linalg.norm(x2 - h1[:, :2] / h1[:, 2:3], axis=1) * focal_px
    keep = parallax_px > config.min_parallax_px
    x1, x2 = x1[keep], x2[keep]
    z = triangulate_depths(x1, x2, R, t)
    front = z > 0
    return np.column_stack([x1[front], np.ones(front.sum())]) * z[front, None]


class ScaleFilter:
    """Causal robust filter of metres per frame: a Theil-Sen line through the last ``window`` frames.

    Speed changes slowly but steadily (braking, pulling away), so a plain median of recent values
    lags a whole half window behind it. The Theil-Sen line (median of the pairwise slopes, then the
    median intercept) follows a steady change without lag and still ignores almost a third of its
    points being wild. A measurement more than ``max_jump`` (a fraction) away from the line's
    value is held back; held-back values that keep coming and agree with each other,
    ``window // 2`` of them within the window, are a real change rather than outliers and
    replace the window.
    Frames without a measurement advance time but add nothing.
    """

    def __init__(self, *, window: int = 9, max_jump: float = 0.5) -> None:
        self.window, self.max_jump = window, max_jump
        self._frame = 0
        self._points: deque[tuple[int, float]] = deque()  # (frame, value), frames within the window
        self._held: list[tuple[int, float]] = []

    def _predict(self) -> float | None:
        if not self._points:
            return None
        frames = np.array([f for f, _ in self._points], dtype=np.float64)
        values = np.array([v for _, v in self._points])
        if len(values) < 3:
            return float(np.median(values))
        i, j = np.triu_indices(len(values), k=1)
        slope = float(np.median((values[j] - values[i]) / (frames[j] - frames[i])))
        value = float(np.median(values + slope * (self._frame - frames)))
        # Never extrapolate below a fraction of what was measured (a line may run through zero).
        return max(value, 0.5 * float(np.min(values)))

    @property
    def value(self) -> float | None:
        return self._predict()

    def update(self, measurement: float | None) -> float | None:
        """Take this frame's measurement (None: none) and return the filtered scale for this frame."""
        self._frame += 1
        oldest = self._frame - self.window
        while self._points and self._points[0][0] <= oldest:
            self._points.popleft()
        self._held = [(f, v) for f, v in self._held if f > oldest]
        if measurement is not None and np.isfinite(measurement) and measurement > 0:
            current = self._predict()
            if current is None or abs(measurement - current) <= self.max_jump * current:
                self._points.append((self._frame, float(measurement)))
                self._held.clear()
            else:
                self._held.append((self._frame, float(measurement)))
        needed = max(1, self.window // 2)
        if len(self._held) >= needed:
            # The new level is what most held-back values agree on; a stray among them stays out.
            level = float(np.median([v for _, v in self._held]))
            agree = [(f, v) for f, v in self._held if abs(v - level) <= self.max_jump * level]
            if len(agree) >= needed:
                self._points = deque(agree)
                self._held = []
        return self._predict()

    def reset(self) -> None:
        self._frame = 0
        self._points.clear()
        self._held.clear()
