"""Metric scale for two-view motion: the road plane under a camera of known height, filtered in time.

Two-view geometry gives the translation's direction only. Triangulated with a unit baseline,
the road below the horizon is a plane ``n . X = d`` (``n`` the unit normal pointing down, away
from the camera, ``d`` the camera's height over the road in baselines), so the baseline is
``camera_height_m / d`` metres. The plane is found by RANSAC over triangulated inliers and refit
by least squares; it is accepted only if its normal is near the camera's down (y) axis and the
points sit below the camera, so a wall or a van is not taken for the road.

Scale changes slowly (it is the distance driven per frame), so :class:`ScaleFilter`, a small Kalman
filter on speed and its change, smooths the measurements and gates out the wild ones.
"""

from __future__ import annotations

import functools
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
    # One pyramid level doubles Lucas-Kanade's reach: DIS's short road flow leaves residuals of up
    # to ~10 tracking pixels at the bottom of a KITTI-sized frame, more than an 11-pixel window
    # converges from at full resolution.
    lk_levels: int = 1
    # Lucas-Kanade's minimum eigenvalue of the window's gradient matrix (per pixel, OpenCV's
    # normalisation): windows of flatter texture than this are not tracked.
    lk_min_eig: float = 1e-4
    # Forward-backward disagreement (tracking pixels) above which a track is dropped.
    max_fb_error_px: float = 1.0
    # Rotation-compensated flow a point needs (tracking pixels): less than this and its depth is noise.
    min_parallax_px: float = 1.0
    min_points: int = 20
    # With 150 the plane that wins depended on the draw (the real KITTI clip's ATE moved 0.42-1.08 m
    # over four seeds); 500 cost 0.15 ms more and narrowed that to 0.56-0.86 m.
    ransac_hypotheses: int = 500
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


def track_road(
    gray1: np.ndarray,
    gray2: np.ndarray,
    p1: np.ndarray,
    warp_xy: np.ndarray,
    *,
    top: int,
    config: GroundConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Track (N, 2) pixels of ``gray1`` into ``gray2`` by Lucas-Kanade on ``gray2`` warped back by a dense flow.

    ``warp_xy`` (H - top, W, 2) float32 says where each pixel of ``gray1[top:]`` lies in
    ``gray2[top:]`` by the dense flow (``x + flow``, ``y + flow`` in the band's pixels). A road
    patch does not just shift between frames, it stretches (the nearer rows move more), and
    Lucas-Kanade's shift-only window then reads the road's motion short: on synthetic drives with
    exact flow the plane came out 5 % far with an 11-pixel window (3 % with 7). Warping ``gray2``
    by the dense flow first takes the stretch out, so the window only measures what the dense flow
    got wrong, a small and nearly uniform shift. Dense DIS flow is smoothed over weakly textured
    road and comes out short there; the window follows the road's own texture. Tracking back from
    the result and requiring it to land on the start (forward-backward check) drops the pixels
    whose texture cannot say. The result is read off ``warp_xy`` itself, so a warp that is off by a
    smooth shift (a coarse prior) costs nothing but Lucas-Kanade's reach.
    """
    if len(p1) == 0:
        return p1, p1.copy()
    band1 = gray1[top:]
    warped = cv2.remap(gray2[top:], warp_xy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    start = (p1 - np.array([0.0, top])).astype(np.float32)
    lk = {
        "winSize": (config.lk_window_px, config.lk_window_px),
        "maxLevel": config.lk_levels,
        "criteria": (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.01),
        "flags": cv2.OPTFLOW_USE_INITIAL_FLOW,
        "minEigThreshold": config.lk_min_eig,
    }
    forward, ok_f, _ = cv2.calcOpticalFlowPyrLK(band1, warped, start, start.copy(), **lk)
    # Back from the result, starting at the start: a consistent track needs no pyramid to get there.
    back, ok_b, _ = cv2.calcOpticalFlowPyrLK(warped, band1, forward, start.copy(), **{**lk, "maxLevel": 0})
    keep = (ok_f.ravel() > 0) & (ok_b.ravel() > 0)
    keep &= np.linalg.norm(back - start, axis=1) < config.max_fb_error_px
    forward = forward[keep]
    # warped(q) = gray2(warp(q)): the point's position in gray2 is where the warp sends q.
    p2 = cv2.remap(warp_xy, forward[:, None, 0], forward[:, None, 1], cv2.INTER_LINEAR)[:, 0]
    return p1[keep], p2.astype(np.float64) + np.array([0.0, top])


def triangulate_depths(x1: np.ndarray, x2: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Depth ``z1`` of each normalised pair with ``X2 = R X1 + t``, least squares in frame 2's rays."""
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    a = _cross(h2, h1 @ R.T)  # z1 * a + b = 0 where b = x2 x t
    b = _cross(h2, np.broadcast_to(t, h2.shape))
    return -np.einsum("ij,ij->i", a, b) / np.maximum(np.einsum("ij,ij->i", a, a), 1e-18)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays; np.cross's generality costs more than the product here."""
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    return np.column_stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def _plane_through(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, 3, 3) point triples -> (k, 3) unit normals oriented down (+y) and (k,) distances."""
    normal = _cross(points[:, 1] - points[:, 0], points[:, 2] - points[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = normal / np.maximum(length, 1e-12)
    normal *= np.where(normal[:, 1:2] < 0, -1.0, 1.0)
    return normal, np.einsum("ij,ij->i", normal, points[:, 0])


@functools.lru_cache(maxsize=8)
def _hypothesis_draws(seed: int, hypotheses: int) -> np.ndarray:
    """(hypotheses, 3) uniform draws in [0, 1), the same every frame: a fresh generator costs 0.2 ms."""
    draws = np.random.default_rng(seed).random((hypotheses, 3))
    draws.flags.writeable = False
    return draws


def fit_ground_plane(X: np.ndarray, config: GroundConfig = GroundConfig()) -> GroundPlane | None:
    """Robust road plane through (N, 3) points in the camera frame, or None if none is credible."""
    n = len(X)
    if n < config.min_points:
        return None
    picks = (_hypothesis_draws(config.seed, config.ransac_hypotheses) * n).astype(np.intp)  # in [0, n)
    triples = X[picks]  # (k, 3, 3)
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
        spread = X[inlier] - centre
        normal = np.linalg.eigh(spread.T @ spread)[1][:, 0]  # the direction of least spread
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
    """Causal robust filter of metres per frame: a Kalman filter on speed and its change, with gating.

    The state is the speed (metres per frame) and its change per frame, so a steady braking or
    pulling away is followed without the half-window lag of a running median, and through a gap
    (a van covering the road) the estimate carries on with the last change and a growing
    uncertainty. Measurements have a relative error (``noise``: the plane's distance is relative
    to the scene); one further than ``gate`` standard deviations from the prediction is held back,
    and held-back values that keep coming and agree with each other (``window // 2`` of them within
    ``window`` frames, within ``agree`` of their median) are a real change rather than outliers and
    restart the filter there. The process noise (``q_speed``, ``q_accel``, per frame) allows what
    cars do at 10 Hz: a braking of 3 m/s^2 that sets in within half a second changes the change of
    speed by 0.006 m/frame^2 per frame (on a synthetic drive, half that made the filter trail a
    braking car by 8 %). A stop is not a gap: the caller resets the filter when the car stands.
    """

    def __init__(
        self,
        *,
        noise: float = 0.08,
        q_speed: float = 0.005,
        q_accel: float = 0.006,
        gate: float = 3.0,
        window: int = 9,
        agree: float = 0.2,
    ) -> None:
        self.noise, self.q_speed, self.q_accel, self.gate = noise, q_speed, q_accel, gate
        self.window, self.agree = window, agree
        self.reset()

    @property
    def value(self) -> float | None:
        """The current estimate of metres per frame (0 once braking has ended), or None before the first measurement."""
        return None if self._x is None else float(self._x[0])

    def _start(self, measurement: float) -> None:
        self._x = np.array([measurement, 0.0])  # (speed, change of speed per frame)
        self._P = np.diag([(self.noise * measurement) ** 2, (0.02 * measurement) ** 2])

    def update(self, measurement: float | None) -> float | None:
        """Take this frame's measurement (None: none) and return the filtered scale for this frame."""
        self._frame += 1
        if self._x is not None:
            F = np.array([[1.0, 1.0], [0.0, 1.0]])
            self._x = F @ self._x
            self._P = F @ self._P @ F.T + np.diag([self.q_speed**2, self.q_accel**2])
            if self._x[0] < 0:  # braking ends at a standstill, not in reverse
                self._x = np.zeros(2)
        self._held = [(f, v) for f, v in self._held if f > self._frame - self.window]
        if measurement is None or not np.isfinite(measurement) or measurement <= 0:
            return self.value
        if self._x is None:
            self._start(float(measurement))
            return self.value
        measurement = float(measurement)
        innovation = measurement - self._x[0]
        variance = self._variance(measurement)
        if innovation**2 <= self.gate**2 * variance:
            gain = self._P[:, 0] / variance
            self._x = self._x + gain * innovation
            self._P = self._P - np.outer(gain, self._P[0, :])
            self._held.clear()
            return self.value
        self._held.append((self._frame, measurement))
        needed = max(1, self.window // 2)
        if len(self._held) >= needed:
            # The new level is what most held-back values agree on; a stray among them stays out.
            level = float(np.median([v for _, v in self._held]))
            agree = [v for _, v in self._held if abs(v - level) <= self.agree * level]
            if len(agree) >= needed:
                self._start(float(np.median(agree)))
                self._held.clear()
        return self.value

    def _variance(self, measurement: float) -> float:
        """Variance of a measurement's innovation; its error is relative to the true value, between the two."""
        return float(self._P[0, 0] + (self.noise * max(float(self._x[0]), measurement)) ** 2)

    def reset(self) -> None:
        self._frame = 0
        self._x: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._held: list[tuple[int, float]] = []
