"""Focal length self-calibration: the focal that makes many frame pairs' epipolar geometry most consistent.

A pair's fundamental matrix fixes the camera only up to what the motion reveals. With the principal
point at the centre and square pixels, one unknown is left, the focal ``f``: for each candidate
``f`` the pixels are normalised, an essential matrix is fit (five-point RANSAC on the pair's
fundamental-matrix inliers) and its robust Sampson error, in pixels, is that pair's cost at ``f``.
The estimate minimises the cost summed over the pairs (each pair's rise over its own minimum
capped, so that no one pair outvotes the rest), on a log-spaced grid of ``f`` refined by a parabola.

What makes ``f`` observable is rotation, and enough of it. Straight forward motion leaves the
pair's geometry the same for any ``f`` (the cost curve is flat up to noise); a few degrees of turn
per pair pin it down (docs/self_calibration.md has the measurements). A flat or noisy curve must
not give a number: the confidence is a bootstrap over the pairs (the share of resampled sets of
pairs whose minimum lies within ``confident_tolerance`` of the estimate), and the estimate is used
only when it is high, the minimum is inside the searched range, the cost, in units of each pair's
noise, rises on both sides of it by ``min_rise``, and the estimate holds with the principal point's
column ``principal_point_tolerance`` to either side (a car's yaw trades the focal against it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..poses.se3 import rotation_angle


@dataclass(frozen=True)
class SelfCalConfig:
    """Search range, pair selection, robust cost and the bar for a confident answer."""

    hfov_range_deg: tuple[float, float] = (30.0, 120.0)
    # 32 focals over the range, 6.2 % apart: on 16 (13 % apart) a pair sharper than the grid had its
    # capped curve flat at both neighbours, and clean tracks gave confident answers 4-6 % off.
    grid_points: int = 32
    min_points: int = 40  # fundamental-matrix inliers a pair needs
    threshold_px: float = 1.0  # RANSAC threshold; the cost truncates at 3x this
    # Pairs turning less than this (at the search range's middle focal) say little about f and are
    # left out: their cost curves are flat, and any bias in them (a rolling shutter) would steer it.
    min_rotation_deg: float = 0.5
    # More than this between two close frames (the pre-pass's are 0.1 s apart) is no car's turn.
    max_rotation_deg: float = 20.0
    min_pairs: int = 8
    bootstrap: int = 200
    confident_tolerance: float = 0.05  # relative focal error the bootstrap is asked about
    min_confidence: float = 0.9
    # The summed cost, in units of each pair's noise variance (a chi-square), must rise by this much
    # at f*1.25 and f/1.25: less, and the focal is not observed, whatever the pairs agree on.
    min_rise: float = 25.0
    # No pair adds more than this to the summed cost (chi-square over its own minimum): one pair
    # whose noise is not what its residuals say (a moving object, a track slipping along an edge)
    # would otherwise outvote all the others.
    pair_cap: float = 25.0
    # How far a lens' principal point may sit from the centre column, as a share of the width
    # (KITTI's is 0.9 % off): an answer that moves by more than confident_tolerance when the column
    # is read this far to either side is not confident.
    principal_point_tolerance: float = 0.01
    max_points: int = 300  # per pair: an even subsample beyond this
    seed: int = 0


@dataclass(frozen=True)
class FocalEstimate:
    """The estimated focal in pixels of the given frame size, how sure it is, and why."""

    fx_px: float | None  # None: no estimate at all (too few usable pairs)
    hfov_deg: float | None
    confidence: float  # share of bootstrap resamples within the tolerance of the estimate, 0..1
    confident: bool
    pairs_used: int
    reason: str
    width: int
    height: int
    # The searched focals (pixels) and the summed cost at each, for plots; empty without an estimate.
    focals_px: tuple[float, ...] = ()
    cost: tuple[float, ...] = ()


def focal_from_hfov(hfov_deg: float, width: int) -> float:
    """Focal length in pixels of a ``width``-pixel image with this horizontal field of view."""
    return width / (2.0 * math.tan(math.radians(hfov_deg) / 2.0))


def hfov_from_focal(fx_px: float, width: int) -> float:
    """Horizontal field of view in degrees of a ``width``-pixel image with this focal length."""
    return math.degrees(2.0 * math.atan(width / (2.0 * fx_px)))


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) vectors -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors -> (..., 3, 3) rotation matrices (Rodrigues)."""
    angle = np.linalg.norm(w, axis=-1, keepdims=True)
    axis = w / np.maximum(angle, 1e-12)
    K = _skew(axis)
    a = angle[..., None]
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)


def _sampson(R, t, x1, x2, focals) -> np.ndarray:
    """Signed Sampson distances (F, N) in pixels of each focal's camera, for F motions and normalised points (F, N, 3)."""
    E = _skew(t) @ R
    Ex1 = np.einsum("fij,fnj->fni", E, x1)
    Etx2 = np.einsum("fji,fnj->fni", E, x2)
    num = np.einsum("fni,fni->fn", x2, Ex1)
    den = Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2
    return focals[:, None] * num / np.sqrt(np.maximum(den, 1e-300))


def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(F, 3) unit vectors -> (F, 3, 2) orthonormal bases of the planes square to them."""
    helper = np.where(np.abs(t[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    a = np.cross(t, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    return np.stack([a, np.cross(t, a)], axis=2)


def _robust(r: np.ndarray, scale: float) -> np.ndarray:
    """Cauchy loss of residuals ``r`` at ``scale``: quadratic near zero, logarithmic for outliers."""
    return scale**2 * np.log1p((r / scale) ** 2)


def pair_cost_curve(
    p1: np.ndarray,
    p2: np.ndarray,
    focals: np.ndarray,
    *,
    centre: np.ndarray,
    R0: np.ndarray,
    t0: np.ndarray,
    nominal: float,
    config: SelfCalConfig,
    iterations: int = 12,
) -> np.ndarray:
    """One pair's robust Sampson cost (pixels squared) at each candidate focal, minimised over its motion.

    The motion for every focal is refined at once (batched Levenberg-Marquardt on the rotation and
    the translation's direction) from ``R0, t0`` (``X2 = R0 X1 + t0``) fit at ``nominal``, carried to
    each focal: a pixel's rotational flow is about ``f`` times the pitch and yaw rates and the focus
    of expansion stays put, so those components scale by ``nominal / f`` while the roll stays.
    """
    n_f = len(focals)
    ratio = nominal / focals
    w0 = cv2.Rodrigues(R0)[0].ravel()
    w = np.column_stack([w0[0] * ratio, w0[1] * ratio, np.full(n_f, w0[2])])
    t0 = t0.ravel() / np.linalg.norm(t0)
    t = np.column_stack([t0[0] * ratio, t0[1] * ratio, np.full(n_f, t0[2])])
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    R = _exp_so3(w)

    def points(p):
        x = (p[None] - centre) / focals[:, None, None]
        return np.concatenate([x, np.ones((n_f, len(p), 1))], axis=2)

    x1, x2 = points(p1), points(p2)
    scale = config.threshold_px
    r = _sampson(R, t, x1, x2, focals)
    cost = _robust(r, scale).sum(axis=1)
    damping = np.full(n_f, 1e-3)
    eps = 1e-6
    for _ in range(iterations):
        B = _tangent_basis(t)
        J = np.empty((n_f, len(p1), 5))
        for k in range(3):
            d = np.zeros(3)
            d[k] = eps
            J[..., k] = (_sampson(R @ _exp_so3(np.broadcast_to(d, (n_f, 3))), t, x1, x2, focals) - r) / eps
        for k in range(2):
            tk = t + eps * B[:, :, k]
            tk /= np.linalg.norm(tk, axis=1, keepdims=True)
            J[..., 3 + k] = (_sampson(R, tk, x1, x2, focals) - r) / eps
        weight = 1.0 / (1.0 + (r / scale) ** 2)  # the Cauchy loss's IRLS weights
        Jw = J * weight[..., None]
        H = Jw.transpose(0, 2, 1) @ J
        g = (Jw * r[..., None]).sum(axis=1)
        H = H + damping[:, None, None] * (np.eye(5) * np.einsum("fii->fi", H)[:, :, None] + 1e-12 * np.eye(5))
        step = -np.linalg.solve(H, g[..., None])[..., 0]
        R_new = R @ _exp_so3(step[:, :3])
        t_new = t + np.einsum("fij,fj->fi", B, step[:, 3:])
        t_new /= np.linalg.norm(t_new, axis=1, keepdims=True)
        r_new = _sampson(R_new, t_new, x1, x2, focals)
        cost_new = _robust(r_new, scale).sum(axis=1)
        better = cost_new < cost
        R = np.where(better[:, None, None], R_new, R)
        t = np.where(better[:, None], t_new, t)
        r = np.where(better[:, None], r_new, r)
        cost = np.where(better, cost_new, cost)
        damping = np.where(better, damping * 0.3, damping * 10.0)
    return cost


def _pair_motion(
    p1: np.ndarray, p2: np.ndarray, *, centre: np.ndarray, nominal: float, config: SelfCalConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The F inliers (p1, p2), the turn ``R0, t0`` at ``nominal`` and the E inliers; None if unusable or not turning."""
    F, mask = cv2.findFundamentalMat(p1, p2, cv2.USAC_MAGSAC, config.threshold_px, 0.999, 1000)
    if F is None or mask is None or int(mask.sum()) < config.min_points:
        return None
    keep = mask.ravel() > 0
    p1, p2 = p1[keep], p2[keep]
    x1, x2 = (p1 - centre) / nominal, (p2 - centre) / nominal
    E, inliers = cv2.findEssentialMat(
        x1, x2, np.eye(3), method=cv2.USAC_ACCURATE, threshold=config.threshold_px / nominal
    )
    if E is None:
        return None
    R_a, R_b, t0 = cv2.decomposeEssentialMat(E[:3])
    # An essential matrix allows two rotations, the motion and the motion turned half round the
    # baseline; on far points the cheirality test cannot tell them apart, and a car never turns
    # anywhere near 180 deg between two close frames, so the one nearer the identity is the motion.
    R0 = min((R_a, R_b), key=rotation_angle)
    if not config.min_rotation_deg <= math.degrees(rotation_angle(R0)) <= config.max_rotation_deg:
        return None
    return p1, p2, R0, t0.ravel(), np.flatnonzero(inliers.ravel() > 0)


def _refined_argmin(log_f: np.ndarray, cost: np.ndarray) -> float:
    """The grid minimum of ``cost``, refined by the parabola through it and its neighbours (log focal)."""
    k = int(np.argmin(cost))
    if 0 < k < len(cost) - 1:
        a, b, c = cost[k - 1], cost[k], cost[k + 1]
        denom = a - 2.0 * b + c
        if denom > 0:
            step = log_f[1] - log_f[0]
            return float(log_f[k] + 0.5 * step * (a - c) / denom)
    return float(log_f[k])


def estimate_focal(
    pairs: list[tuple[np.ndarray, np.ndarray]],
    *,
    width: int,
    height: int,
    config: SelfCalConfig = SelfCalConfig(),
) -> FocalEstimate:
    """The focal (pixels of a ``width`` x ``height`` frame) from pixel correspondences ``(p1, p2)`` of many pairs.

    Each pair holds (N, 2) pixels of the same points in two frames of one camera, principal point
    at the frame's centre, square pixels, no lens distortion.
    """
    centre = np.array([width / 2.0, height / 2.0])
    lo, hi = (focal_from_hfov(h, width) for h in sorted(config.hfov_range_deg, reverse=True))
    log_f = np.linspace(math.log(lo), math.log(hi), config.grid_points)
    focals = np.exp(log_f)
    nominal = math.sqrt(lo * hi)

    def result(fx, confidence, confident, used, reason, cost=()):
        if 0 < unfit < considered:
            reason = f"{reason}; OpenCV could not fit {unfit} of the {considered} pairs with tracks"
        hfov = hfov_from_focal(fx, width) if fx is not None else None
        searched = tuple(float(f) for f in focals) if len(cost) else ()
        return FocalEstimate(
            fx, hfov, confidence, confident, used, reason, width, height, searched, tuple(map(float, cost))
        )

    kept, considered, unfit = [], 0, 0
    for p1, p2 in pairs:
        p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 2)
        p2 = np.asarray(p2, dtype=np.float64).reshape(-1, 2)
        finite = np.all(np.isfinite(p1), axis=1) & np.all(np.isfinite(p2), axis=1)
        p1, p2 = p1[finite], p2[finite]
        if len(p1) < config.min_points:
            continue
        considered += 1
        try:
            motion = _pair_motion(p1, p2, centre=centre, nominal=nominal, config=config)
        except cv2.error:
            # OpenCV's USAC asserts on some degenerate point sets instead of returning no model:
            # such a pair says nothing about the focal. Counted, so that the reason can say so.
            unfit += 1
            continue
        if motion is None:
            continue
        p1, p2, R0, t0, inliers = motion
        sub = inliers[:: max(1, len(inliers) // config.max_points)]
        if len(sub) < config.min_points:
            continue
        kept.append((p1[sub], p2[sub], R0, t0))

    def cost_curves(principal_point: np.ndarray) -> np.ndarray:
        """(pairs, focals): each pair's cost in units of its own noise (its best focal's residual variance), capped."""
        curves = []
        for q1, q2, R0, t0 in kept:
            curve = pair_cost_curve(
                q1, q2, focals, centre=principal_point, R0=R0, t0=t0, nominal=nominal, config=config
            )
            curve = curve / max(curve.min() / (len(q1) - 5), 1e-12)
            curves.append(np.minimum(curve - curve.min(), config.pair_cap))
        return np.array(curves)

    used = len(kept)
    if len(pairs) == 0:
        return result(None, 0.0, False, 0, "no frame pairs")
    if considered == 0:
        return result(
            None,
            0.0,
            False,
            0,
            f"no pair of {len(pairs)} has {config.min_points} tracks (frames too small, flat or dark)",
        )
    if unfit == considered:
        return result(None, 0.0, False, 0, f"OpenCV could not fit any of the {considered} pairs with tracks")
    if used < config.min_pairs:
        return result(
            None,
            0.0,
            False,
            used,
            f"{used} of {considered} pairs turn by {config.min_rotation_deg:g}-{config.max_rotation_deg:g} deg; "
            f"{config.min_pairs} are needed (the focal is not observable from straight driving)",
        )
    curves = cost_curves(centre)
    total = curves.sum(axis=0)
    best = _refined_argmin(log_f, total)
    fx = math.exp(best)
    rng = np.random.default_rng(config.seed)
    draws = rng.integers(0, used, size=(config.bootstrap, used))
    boot = np.array([_refined_argmin(log_f, curves[d].sum(axis=0)) for d in draws])
    confidence = float(np.mean(np.abs(np.exp(boot - best) - 1.0) <= config.confident_tolerance))
    edge = best <= log_f[1] or best >= log_f[-2]
    minimum = float(total.min())
    rise = min(np.interp(best + s * math.log(1.25), log_f, total) for s in (-1.0, 1.0)) - minimum
    if edge:
        reason = f"the cost is lowest at the edge of the searched {config.hfov_range_deg[0]:g}-{config.hfov_range_deg[1]:g} deg"
    elif rise < config.min_rise:
        reason = f"the cost is flat in the focal (chi-square rise {rise:.1f} over a 25 % change, {config.min_rise:g} needed)"
    elif confidence < config.min_confidence:
        reason = f"the pairs disagree (only {100 * confidence:.0f} % of resamples within {100 * config.confident_tolerance:g} %)"
    else:
        reason = f"chi-square rise {rise:.0f} over a 25 % change"
    confident = not edge and rise >= config.min_rise and confidence >= config.min_confidence
    if confident:
        # Under a car's turns the focal trades against the principal point's column: the same
        # tracks, read with it a little to either side, must give the same focal, or the answer
        # rests on the assumption that it is at the centre. Each pair's motion is refitted there,
        # from the one found at the centre.
        shift = np.array([config.principal_point_tolerance * width, 0.0])
        band = [
            math.exp(_refined_argmin(log_f, cost_curves(centre + s * shift).sum(axis=0))) for s in (-1, 1)
        ]
        if max(abs(f / fx - 1.0) for f in band) > config.confident_tolerance:
            confident = False
            lo_deg, hi_deg = sorted(hfov_from_focal(f, width) for f in band)
            reason = (
                f"the focal trades against the principal point: {lo_deg:.1f}-{hi_deg:.1f} deg with it "
                f"{100 * config.principal_point_tolerance:g} % of the width either side of the centre"
            )
    return result(fx, confidence, bool(confident), used, reason, total)


def track_corners(
    gray1: np.ndarray, gray2: np.ndarray, *, max_corners: int = 500, fb_max_px: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Shi-Tomasi corners of ``gray1`` tracked into ``gray2`` by pyramidal Lucas-Kanade, kept where the way back agrees."""
    corners = cv2.goodFeaturesToTrack(gray1, max_corners, 0.01, 8, blockSize=7)
    if corners is None:
        empty = np.zeros((0, 2))
        return empty, empty
    params = dict(
        winSize=(21, 21), maxLevel=4, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    )
    ahead, ok1, _ = cv2.calcOpticalFlowPyrLK(gray1, gray2, corners, None, **params)
    back, ok2, _ = cv2.calcOpticalFlowPyrLK(gray2, gray1, ahead, None, **params)
    good = (ok1.ravel() > 0) & (ok2.ravel() > 0)
    good &= np.linalg.norm((back - corners).reshape(-1, 2), axis=1) < fb_max_px
    return corners.reshape(-1, 2)[good].astype(np.float64), ahead.reshape(-1, 2)[good].astype(np.float64)
