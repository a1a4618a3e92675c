"""Metric scale from the road: align the road of two frames through the plane-induced homography.

Two-view geometry gives a pair's rotation ``R`` and the direction ``t`` of its translation. The
road is a plane ``n . X = h`` under the camera (``n`` the unit normal pointing down, ``h`` the
camera height); a road pixel ``x`` of the previous frame lands at ``x' ~ (R + tau t n^T) x`` in the
current one, ``tau = |t| / h`` the distance driven in camera heights. So the scale is a 1-D search:
:func:`measure_road` warps the current frame back through the homography of each candidate ``tau``
and scores it against the previous one by normalised cross-correlation, cell by cell over the road.

What is scored is the image gradient along the lines through the focus of expansion. A forward
move slides the road along those lines, so a lane line, the road's edge or a crash barrier,
all parallel to the direction of travel, look the same at every ``tau`` (they are most of a
highway's contrast, and scored as plain intensity they made "no motion" the best fit on real
dashcam video); the dash ends, cracks and asphalt grain across them are what moves. Each cell of
the footprint votes with its own best ``tau`` (refined by a parabola), weighted by its texture;
the cells that agree with the weighted consensus are the inliers, and a car or a wall, whose
pixels are not on the plane, votes elsewhere and drops out.

The same cells measure the road's attitude: with a normal off by ``dn`` (a small vector across
``n``), a cell at footprint point ``P`` (camera heights, ``n . P = 1``) reads ``tau (1 + dn . P)``,
from which :class:`RoadAttitude` learns how a dashcam is pitched and rolled on its mount.
"""

from __future__ import annotations

import functools
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera.intrinsics import CameraIntrinsics


@dataclass(frozen=True)
class RoadConfig:
    """The road's footprint, its cells and the scale search; lengths in camera heights, pixels of the tracking image."""

    # The road is scored on the source frame shrunk to this width: enough for the asphalt's grain
    # (320 read KITTI's road 4 % long, 480 2 %), and the search costs in proportion to its area.
    tracking_width_px: int = 480
    cell_w_px: int = 24
    cell_h_px: int = 12
    # The footprint: a lane and a half each side, from the bottom of the frame to 20 heights ahead
    # (33 m under KITTI's camera); farther road moves too little per frame to weigh in.
    max_lateral_h: float = 2.5
    max_ahead_h: float = 20.0
    # A cell votes only with a correlation peak this high, inside the searched range.
    min_peak_ncc: float = 0.3
    min_cells: int = 4
    # Cells whose reading is within this fraction of the consensus are its inliers, and they must
    # be this share of the voting cells: fewer is noise agreeing by chance.
    inlier_fraction: float = 0.12
    min_inlier_share: float = 0.3
    # The voting cells' texture-weighted correlation at the consensus: real road readings gave
    # 0.68 or more (5th percentile on a dash video), cells of noise agreeing on a wrong tau 0.2-0.3.
    min_consensus_ncc: float = 0.5
    # The search without a prior: tau from 0 to this (3 heights a frame: 50 m/s at 10 Hz under a 1.65 m camera).
    max_tau: float = 3.0
    coarse_steps: int = 31
    # With a prior (the scale filter's prediction) the search spans this factor either side of it.
    prior_span: float = 1.3
    fine_steps: int = 11
    # Below this much motion of the footprint's nearest row (tracking pixels) the road has not moved
    # enough to tell from a still one (H.264's block grid and dirt on the windscreen do not move).
    min_motion_px: float = 1.5
    # The road must fill this many rows of cells: a frame that shows only a sliver of far road (a
    # camera aimed at the horizon, a crop of the sky) has no scale in it, only noise.
    min_cell_rows: int = 3


@dataclass(frozen=True)
class RoadMeasurement:
    """One pair's road reading: ``tau`` (camera heights travelled) and the cells behind it."""

    tau: float
    cell_centres_px: np.ndarray  # (C, 2) tracking pixels of the voting cells, previous frame
    cell_taus: np.ndarray  # (C,) each cell's own reading
    inlier: np.ndarray  # (C,) bool: agrees with the consensus
    # (2,) radians the road normal leans beyond the assumed one: across (roll), ahead (pitch)
    lean: np.ndarray
    at_edge: bool = False  # the consensus lies on the searched range's first or last value


@functools.lru_cache(maxsize=4)
def _pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 row and column of every pixel, made once per frame size (read-only)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    v.flags.writeable = u.flags.writeable = False
    return v, u


def radial_gradient(gray: np.ndarray, foe_px: np.ndarray) -> np.ndarray:
    """(H, W) float32 gradient of ``gray`` along the lines through ``foe_px`` (tracking pixels)."""
    v, u = _pixel_grid(*gray.shape)
    ru, rv = u - np.float32(foe_px[0]), v - np.float32(foe_px[1])
    norm = np.sqrt(ru * ru + rv * rv) + np.float32(1e-3)
    blurred = cv2.GaussianBlur(gray.astype(np.float32, copy=False), (3, 3), 0)
    gu = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3)
    gv = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3)
    return (gu * ru + gv * rv) / norm


class RoadFootprint:
    """The tracking pixels that may be road under a normal ``n``, grouped into cells, for one camera."""

    def __init__(self, *, camera: CameraIntrinsics, normal: np.ndarray, config: RoadConfig) -> None:
        self.camera, self.normal, self.config = camera, np.asarray(normal, float), config
        h, w = camera.height, camera.width
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
        down = rays @ self.normal  # (H, W): > 0 below the horizon
        lateral_axis, ahead_axis = road_axes(self.normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            P = rays / down[..., None]  # footprint points, camera heights (n . P = 1)
        lateral, ahead = P @ lateral_axis, P @ ahead_axis
        self.mask = (down > 1e-6) & (np.abs(lateral) < config.max_lateral_h) & (ahead < config.max_ahead_h)
        self.rows, self.cols = h // config.cell_h_px, w // config.cell_w_px
        cells = self.mask[: self.rows * config.cell_h_px, : self.cols * config.cell_w_px]
        cells = cells.reshape(self.rows, config.cell_h_px, self.cols, config.cell_w_px)
        self.cell_fill = cells.mean(axis=(1, 3))  # (rows, cols) share of each cell on the footprint
        cr = (np.arange(self.rows) + 0.5) * config.cell_h_px
        cc = (np.arange(self.cols) + 0.5) * config.cell_w_px
        self.cell_centres_px = np.stack(np.meshgrid(cc, cr), -1)  # (rows, cols, 2)
        centre_xy = (self.cell_centres_px - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
        centre_rays = np.concatenate([centre_xy, np.ones((self.rows, self.cols, 1))], axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            centre_points = centre_rays / (centre_rays @ self.normal)[..., None]
        self.cell_points = np.stack([centre_points @ lateral_axis, centre_points @ ahead_axis], -1)
        rows_on = np.flatnonzero(self.mask.any(axis=1))
        self.bottom_row = int(rows_on[-1]) if len(rows_on) else h - 1
        # The rows of whole cells that hold any footprint: all the search needs to warp.
        cell_rows = np.flatnonzero((self.cell_fill > 0.5).any(axis=1))
        self.band = (
            (int(cell_rows[0]) * config.cell_h_px, self.rows * config.cell_h_px)
            if len(cell_rows) >= config.min_cell_rows
            else None
        )


def road_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit lateral (camera +x side) and ahead (+z side) axes of the road plane under ``normal``."""
    ahead = np.array([0.0, 0.0, 1.0]) - normal[2] * normal
    ahead /= np.linalg.norm(ahead)
    return np.cross(normal, ahead), ahead


def _plane_homographies(camera: CameraIntrinsics, R: np.ndarray, t: np.ndarray, normal: np.ndarray):
    """The road plane's pixel homographies previous -> current as ``base + tau * rank_one``.

    ``K (R + tau t n^T) K^-1``, split once per search so that each ``tau`` costs one addition.
    """
    K = camera.K
    K_inv = np.linalg.inv(K)
    return K @ R @ K_inv, np.outer(K @ t, normal @ K_inv)


def measure_road(
    prev_gradient: np.ndarray,
    curr_gradient: np.ndarray,
    *,
    footprint: RoadFootprint,
    normal: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    prior_tau: float | None,
) -> RoadMeasurement | None:
    """The pair's ``tau`` from the road, or None when too few cells agree.

    ``R`` and unit ``t`` map the previous camera to the current one (``X_curr = R X_prev + t``);
    ``normal`` is the road's (the footprint may be laid out for a slightly older one); the gradients
    are :func:`radial_gradient` of the two tracking images. The current one is warped as a
    gradient: the homography slides the road along the lines through the focus of expansion, which
    keeps a radial gradient radial, so within a cell it differs from the warped image's own only by
    a factor, which the correlation does not see.

    With a prior the search spans ``prior_span`` either side of it. No reading there, or a
    consensus at the edge of that span, is a prior that may exclude the truth, so the search
    starts afresh: over the whole range at coarse steps, then refined around what that found.
    The refinement is needed: the coarse steps are too wide for the near road, whose cells
    (they leave the frame at the range's far end) only vote in a narrower search.
    """
    if footprint.band is None:
        return None
    config = footprint.config
    search = functools.partial(
        _search, _Band(prev_gradient, footprint), curr_gradient, footprint=footprint, normal=normal, R=R, t=t
    )
    span = np.geomspace(1.0 / config.prior_span, config.prior_span, config.fine_steps)
    if prior_tau is not None and prior_tau > 0:
        reading = search(prior_tau * span)
        if reading is None or not reading.at_edge:
            return reading
    coarse = search(np.linspace(0.0, config.max_tau, config.coarse_steps))
    if coarse is None or coarse.at_edge:
        return None
    fine = search(coarse.tau * span)
    return None if fine is None or fine.at_edge else fine


class _Band:
    """The previous frame's side of a pair's searches: its gradient on the band of cells, their energy."""

    def __init__(self, prev_gradient: np.ndarray, footprint: RoadFootprint) -> None:
        config = footprint.config
        self.y0, self.y1 = footprint.band
        self.rows, self.cols = (self.y1 - self.y0) // config.cell_h_px, footprint.cols
        self.ch, self.cw = config.cell_h_px, config.cell_w_px
        band = np.s_[self.y0 : self.y1, : self.cols * self.cw]
        self.a = np.where(footprint.mask[band], prev_gradient[band], 0.0).astype(np.float32)
        self.saa = self.cell_sum(self.a * self.a)

    def cell_sum(self, x: np.ndarray) -> np.ndarray:
        """(rows*ch, cols*cw) -> (rows, cols) sums over each cell."""
        return x.reshape(self.rows, self.ch, self.cols, self.cw).sum(axis=(1, 3))


def _search(
    prev: _Band,
    curr_gradient: np.ndarray,
    taus: np.ndarray,
    *,
    footprint: RoadFootprint,
    normal: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
) -> RoadMeasurement | None:
    """The road's reading over the candidate ``taus`` (increasing), or None when too few cells agree."""
    config, camera = footprint.config, footprint.camera
    plane = _plane_homographies(camera, R, t, normal)
    taus = taus[_moves_enough(taus, footprint, plane)]
    if len(taus) < 3:
        return None
    y0, y1, rows, cols, ch, cw = prev.y0, prev.y1, prev.rows, prev.cols, prev.ch, prev.cw
    fill = footprint.cell_fill[y0 // ch : y0 // ch + rows]
    # A cell votes only if all of it stays in the current frame over the whole search (the frame
    # is convex, so its corners at the two ends of the search say): a cell that loses pixels at
    # larger tau would lean to the smaller ones.
    inside = _cell_inside(footprint, plane, (float(taus[0]), float(taus[-1])), rows=rows, y0=y0)
    a, saa, cell_sum = prev.a, prev.saa, prev.cell_sum
    shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, float(y0)], [0.0, 0.0, 1.0]])  # band pixels -> frame pixels
    base, rank_one = plane[0] @ shift, plane[1] @ shift
    scores = np.empty((len(taus), rows, cols), np.float32)
    for k, tau in enumerate(taus):
        b = cv2.warpPerspective(
            curr_gradient,
            base + tau * rank_one,
            (cols * cw, y1 - y0),
            flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR,
        )
        scores[k] = cell_sum(a * b) / np.sqrt(saa * cell_sum(b * b) + 1e-6)
    energy = np.sqrt(saa)
    best = scores.argmax(axis=0)  # (rows, cols)
    peak = scores.max(axis=0)
    voting = (peak > config.min_peak_ncc) & (best > 0) & (best < len(taus) - 1) & (fill > 0.5) & inside
    if voting.sum() < config.min_cells:
        return None
    r, c = np.nonzero(voting)
    k = best[r, c]
    s0, s1, s2 = scores[k - 1, r, c], scores[k, r, c], scores[k + 1, r, c]
    curvature = s0 - 2.0 * s1 + s2
    offset = np.where(curvature < -1e-9, 0.5 * (s0 - s2) / np.where(curvature < -1e-9, curvature, -1.0), 0.0)
    # Between two grid values, linearly in the index: the grid is even without a prior, geometric with one.
    position = k + np.clip(offset, -0.5, 0.5)
    cell_taus = np.interp(position, np.arange(len(taus)), taus)
    weights = energy[r, c]
    consensus = scores[:, r, c] @ weights  # (taus,) the texture-weighted score of the voting cells
    best_k = int(np.argmax(consensus))
    tau0 = float(taus[best_k])
    if consensus[best_k] < config.min_consensus_ncc * weights.sum():
        return None
    inlier = np.abs(cell_taus - tau0) <= config.inlier_fraction * tau0
    if inlier.sum() < max(config.min_cells, config.min_inlier_share * len(inlier)) or tau0 <= 0:
        return None
    tau = _weighted_median(cell_taus[inlier], weights[inlier])
    r = r + y0 // ch
    # cell tau / tau - 1 = dn . P: a least-squares plane through the inliers' readings over their footprint.
    P = footprint.cell_points[r, c][inlier]  # (I, 2) lateral, ahead in camera heights
    design = np.column_stack([np.ones(len(P)), P])
    lean = np.zeros(2)
    if len(P) >= 6 and np.linalg.matrix_rank(design) == 3:
        coef = np.linalg.lstsq(design, cell_taus[inlier] / tau, rcond=None)[0]
        lean = coef[1:] / coef[0]
    at_edge = best_k in (0, len(taus) - 1)
    return RoadMeasurement(tau, footprint.cell_centres_px[r, c], cell_taus, inlier, lean, at_edge)


def _moves_enough(taus: np.ndarray, footprint: RoadFootprint, plane) -> np.ndarray:
    """Which ``taus`` move the footprint's nearest row by at least ``min_motion_px`` (beyond the rotation)."""
    base, rank_one = plane
    x = np.array([footprint.camera.cx, footprint.bottom_row, 1.0])
    still = base @ x
    moved = still[None] + np.asarray(taus, float)[:, None] * (rank_one @ x)[None]  # (taus, 3)
    shift = moved[:, :2] / moved[:, 2:3] - still[:2] / still[2]
    return np.linalg.norm(shift, axis=1) >= footprint.config.min_motion_px


def _cell_inside(footprint: RoadFootprint, plane, tau_range, *, rows: int, y0: int) -> np.ndarray:
    """(rows, cols) bool: every corner of the cell lands inside the current frame at both ends of ``tau_range``."""
    config, camera = footprint.config, footprint.camera
    base, rank_one = plane
    u = np.arange(footprint.cols + 1) * config.cell_w_px
    v = y0 + np.arange(rows + 1) * config.cell_h_px
    corners = np.stack(np.meshgrid(u, v), -1).reshape(-1, 2).astype(float)  # (rows+1)*(cols+1) grid
    corners = np.column_stack([corners, np.ones(len(corners))])
    ok = np.ones(len(corners), bool)
    for tau in tau_range:
        p = corners @ (base + tau * rank_one).T
        p = p[:, :2] / p[:, 2:3]
        ok &= (p[:, 0] >= 0) & (p[:, 0] <= camera.width - 1) & (p[:, 1] >= 0) & (p[:, 1] <= camera.height - 1)
    ok = ok.reshape(rows + 1, footprint.cols + 1)
    return ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


class RoadAttitude:
    """The road's normal in the camera frame, learnt from the run.

    The normal starts square to the median travel direction (a car drives along its road, so
    that is the camera's pitch) with no roll; each road reading then says how far the plane of its
    cells leans from that normal, across (roll) and ahead (pitch, where the road ahead is not the
    road under the car), and the normal takes the running median of those absolute leans.
    """

    def __init__(
        self,
        *,
        window: int = 51,
        max_lean_deg: float = 4.0,
        forward_deg: float = 30.0,
        agree_deg: float = 10.0,
    ) -> None:
        # A camera that looks ahead sees the car move within this of its optical axis; a pair that
        # says otherwise (a sky of noise, a passing truck filling the frame) says nothing of the road.
        self.min_forward_cos, self.agree_cos = np.cos(np.radians(forward_deg)), np.cos(np.radians(agree_deg))
        # A mount turned further than this from the road (beyond the pitch the travel direction
        # gives) is no car's: a reading that asks for more is noise, held to the bound.
        self.max_lean_rad = np.radians(max_lean_deg)
        self._directions: deque[np.ndarray] = deque(maxlen=window)
        self._leans: deque[np.ndarray] = deque(maxlen=window)
        self._lean = np.zeros(2)  # radians about the travel axis (roll) and the lateral axis (pitch)

    def add_direction(self, t_unit: np.ndarray) -> bool:
        """Take a pair's unit travel direction if it is a forward camera's; say whether it was taken."""
        t_unit = np.asarray(t_unit, float)
        if t_unit[2] < self.min_forward_cos:
            return False
        self._directions.append(t_unit)
        return True

    def agrees(self, t_unit: np.ndarray) -> bool:
        """Whether a pair's travel direction is the run's: a car drives along its road, a pair that does not is no reading of it."""
        return bool(self._directions) and float(np.asarray(t_unit) @ self.travel_direction) >= self.agree_cos

    def add_lean(self, lean: np.ndarray) -> None:
        """Take a road reading's residual lean (radians across, ahead) measured against the current normal."""
        lean = np.clip(self._lean + np.asarray(lean, float), -self.max_lean_rad, self.max_lean_rad)
        self._leans.append(lean)
        if len(self._leans) >= 5:  # a few readings before one can move the normal
            self._lean = np.median(np.asarray(self._leans), axis=0)

    @property
    def readings(self) -> int:
        return len(self._leans)

    @property
    def travel_direction(self) -> np.ndarray:
        """Unit median travel direction (straight ahead before any pair)."""
        if not self._directions:
            return np.array([0.0, 0.0, 1.0])
        d = np.median(np.asarray(self._directions), axis=0)
        return d / np.linalg.norm(d)

    @property
    def normal(self) -> np.ndarray:
        """Unit road normal (pointing down to the road) in the camera frame."""
        d = self.travel_direction
        level = np.array([0.0, 1.0, 0.0]) - d[1] * d  # the camera's down, square to the travel
        level /= np.linalg.norm(level)
        across = np.cross(level, d)
        normal = level + self._lean[0] * across + self._lean[1] * d
        return normal / np.linalg.norm(normal)

    @property
    def pitch_deg(self) -> float:
        """Camera pitch relative to the road, degrees, positive looking down."""
        return float(np.degrees(np.arcsin(np.clip(self.normal[2], -1.0, 1.0))))

    @property
    def roll_deg(self) -> float:
        """Camera roll relative to the road, degrees, positive when the road normal leans to the camera's +x."""
        return float(np.degrees(np.arctan2(*self.normal[:2])))
