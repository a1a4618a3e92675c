"""Per-pair motion for the stream: the DeepVO head's, or two-view geometry with a metric scale.

Modes (``vo-run --motion``):

* ``deepvo``: the head's motion, composed as it comes (the seed's model, exactly);
* ``hybrid``: rotation and translation direction from the essential matrix of the flow the head
  already got (:mod:`deepvo.runtime.core.epipolar`), the translation's length from the scale
  source (``--scale``): ``ground`` (camera height over the road plane, :mod:`deepvo.runtime.core.scale`)
  or ``head`` (the head's translation norm), both through the same temporal filter. Until the
  ground has given a scale the head's norm stands in (for a few frames after a stop: nothing,
  the car has barely moved). A standstill is zero motion; a pair with too little parallax (a car
  at walking pace or standing, or only turning) keeps the rotation, fit alone, and does not move;
  a pair with too few inliers takes the head's motion. On a synthetic drive along KITTI 07 with a
  60-frame stop, the head's motion in those frames (what the hybrid did before) made the 190 m
  path 11 % too long.

The road is re-tracked on the source frame, not the model's: at 384x128 the asphalt's texture is
averaged away and both DIS and Lucas-Kanade under-estimate its motion (the road then looks
farther and the scale comes out short), while the source frame, capped at ``TRACKING_MAX_WIDTH``,
still has it. The tracking runs on the current frame warped back by the dense flow
(:func:`~deepvo.runtime.core.scale.track_road`), so the road's stretch between frames does not
shorten it. The essential matrix itself needs no more than the model-resolution flow.

Each motion comes with its label, the CSV's ``motion`` column: ``essential``, ``rotation``, ``static``
or ``head``.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..core.camera import CameraIntrinsics, IntrinsicsSpec
from ..core.epipolar import EpipolarConfig, estimate_two_view, grid_pixels, grid_step, normalise
from ..core.errors import InputError
from ..core.geometry import matrix_to_euler
from ..core.scale import (
    KITTI_CAMERA_HEIGHT_M,
    GroundConfig,
    ScaleFilter,
    fit_ground_plane,
    ground_candidates,
    track_road,
)
from .flow_dis import gray_u8

MOTION_MODES = ("deepvo", "hybrid")
# Wider source frames are shrunk to this width for tracking the road: more costs time, not accuracy.
TRACKING_MAX_WIDTH = 1280
SCALE_SOURCES = ("ground", "head")
# After a standstill, at most this many frames move by nothing while the ground has no scale yet.
STOP_HOLD_FRAMES = 9


class MotionEstimator:
    """Flow, head motion and frames of one pair -> ``(motion [yaw, pitch, roll, tx, ty, tz], label)``."""

    def __init__(
        self,
        *,
        mode: str = "hybrid",
        intrinsics: IntrinsicsSpec,
        intrinsics_defaulted: bool = False,
        width: int,
        height: int,
        scale: str = "ground",
        camera_height_m: float = KITTI_CAMERA_HEIGHT_M,
        epipolar: EpipolarConfig | None = None,
        ground: GroundConfig | None = None,
    ) -> None:
        if mode not in MOTION_MODES:
            raise InputError(f"unknown motion mode {mode!r}; expected one of {', '.join(MOTION_MODES)}")
        if scale not in SCALE_SOURCES:
            raise InputError(f"unknown scale source {scale!r}; expected one of {', '.join(SCALE_SOURCES)}")
        if not (np.isfinite(camera_height_m) and camera_height_m > 0):
            raise InputError(f"camera height must be a positive number of metres, got {camera_height_m}")
        self.mode, self.intrinsics, self.scale_source = mode, intrinsics, scale
        # True when nobody said what the camera is: vo-run warns that a default K is in use.
        self.intrinsics_defaulted = intrinsics_defaulted
        self.width, self.height = width, height
        self.camera_height_m = camera_height_m
        self.epipolar, self.ground = epipolar or EpipolarConfig(), ground or GroundConfig()
        self.filter = ScaleFilter()
        self.source_camera: CameraIntrinsics | None = None
        self.camera: CameraIntrinsics | None = None  # K at the model's resolution
        self.tracking_camera: CameraIntrinsics | None = None  # K of the image the road is tracked on
        self._prev_gray: np.ndarray | None = None
        # Frames since a standstill without a measured scale (None: a scale was measured since).
        self._since_stop: int | None = None
        self._road_grid = np.zeros((0, 2), np.intp)  # model pixels that may be road (set_source_size)
        self._warp_buffer: np.ndarray | None = None  # the road tracking's warp map, reused
        self._model_pixels = np.indices((height, width), dtype=np.float32)  # (2, H, W): row, column

    def set_source_size(self, *, width: int, height: int) -> None:
        """Resolve K for source frames of this size (a bad K is an :class:`InputError`) and follow the resize."""
        if self.mode == "deepvo":
            return
        if self.source_camera is not None and (self.source_camera.width, self.source_camera.height) == (
            width,
            height,
        ):
            return
        self.source_camera = self.intrinsics.resolve(width=width, height=height)
        # preprocess_frame resizes the whole frame (no crop), so K scales per axis.
        self.camera = self.source_camera.scaled(width=self.width, height=self.height)
        shrink = min(1.0, TRACKING_MAX_WIDTH / width)
        self.tracking_camera = self.source_camera.scaled(
            width=max(1, round(width * shrink)), height=max(1, round(height * shrink))
        )
        # The model pixels that may be road (low in the image): the same grid for every pair.
        step = grid_step(self.ground.step_px, width=self.width, height=self.height)
        grid = grid_pixels(
            width=self.width, height=self.height, step_px=step, border_px=self.ground.border_px
        )
        self._road_grid = grid[normalise(grid.astype(np.float64), self.camera)[:, 1] > self.ground.min_y_norm]

    def _tracking_gray(self, frame_chw: np.ndarray, source_image: np.ndarray | None) -> np.ndarray:
        """The uint8 gray image the road is tracked on: the source frame (capped), else the model's."""
        if source_image is None:
            return gray_u8(frame_chw)
        image = source_image
        if image.ndim == 3:
            code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            image = image[:, :, 0] if image.shape[2] == 1 else cv2.cvtColor(image, code)
        if image.dtype == np.uint16:
            image = (image >> 8).astype(np.uint8)
        elif image.dtype != np.uint8:
            image = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
        size = (self.tracking_camera.width, self.tracking_camera.height)
        if image.shape[::-1] != size:
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        return image

    def reset(self) -> None:
        """A new stream: forget the previous frame and the scale history."""
        self.filter.reset()
        self._prev_gray = None
        self._since_stop = None

    def prime(self, frame_chw: np.ndarray, source_image: np.ndarray | None = None) -> None:
        """Take the first (or, after a gap, the new previous) preprocessed frame and its source image."""
        if self.mode == "hybrid":
            if self.camera is None:
                raise InputError("MotionEstimator needs the source frame size: call set_source_size() first")
            self._prev_gray = self._tracking_gray(frame_chw, source_image)

    def estimate(
        self,
        frame_chw: np.ndarray,
        flow: np.ndarray,
        head_motion: np.ndarray,
        source_image: np.ndarray | None = None,
    ) -> tuple[np.ndarray, str]:
        """Motion from the previous frame to ``frame_chw`` given their (1, 2, H, W) flow and the head's motion.

        ``source_image`` is the decoded frame that ``frame_chw`` was made from (None: track the road
        on the model-resolution frame); pass the same kind to :meth:`prime`.
        """
        if self.mode == "deepvo":
            return head_motion, "head"
        if self.camera is None:
            raise InputError("MotionEstimator needs the source frame size: call set_source_size() first")
        gray = self._tracking_gray(frame_chw, source_image)
        prev_gray, self._prev_gray = self._prev_gray, gray
        flow_2hw = flow[0]
        pair = estimate_two_view(flow_2hw, self.camera, self.epipolar)
        head_norm = float(np.linalg.norm(head_motion[3:]))
        if pair.status in ("static", "low_parallax"):
            # The car stands (or crawls): the speeds before the stop say nothing about those after it.
            # Only where the road has given a scale before is "no scale yet" the car pulling away.
            if self.filter.value is not None or self._since_stop is not None:
                self._since_stop = 0
            self.filter.reset()
        if pair.status == "static":
            return np.zeros(6), "static"
        if pair.status == "low_parallax":
            return np.concatenate([matrix_to_euler(pair.R_prev_curr), np.zeros(3)]), "rotation"
        if not pair.ok:
            self.filter.update(head_norm if self.scale_source == "head" else None)
            return head_motion, "head"
        if self.scale_source == "ground" and prev_gray is not None and prev_gray.shape == gray.shape:
            scale = self.filter.update(self._ground_scale(prev_gray, gray, flow_2hw, pair))
        else:
            scale = self.filter.update(head_norm)
        if scale is None:
            # No measurement yet. Pulling away from a stop, where the road has too little parallax
            # to measure, the car has barely moved: for a few frames that is zero. Otherwise (the
            # start, or a road the ground plane cannot be fit on, such as smooth highway asphalt),
            # the head's norm is the only metric scale there is.
            if self._since_stop is not None and self._since_stop < STOP_HOLD_FRAMES:
                scale, self._since_stop = 0.0, self._since_stop + 1
            else:
                scale = head_norm
        else:
            self._since_stop = None
        motion = np.concatenate([matrix_to_euler(pair.R_prev_curr), pair.t_prev_curr_unit * scale])
        return motion, "essential"

    def _track_road(
        self, gray1: np.ndarray, gray2: np.ndarray, flow_2hw: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics] | None:
        """Road pixels of the previous frame and where they went, (N, 2) each in tracking pixels, and K for them."""
        config = self.ground
        grid = self._road_grid
        p1 = grid[np.all(np.isfinite(flow_2hw[:, grid[:, 1], grid[:, 0]]), axis=0)].astype(np.float64)
        tracking = (
            self.tracking_camera
            if gray1.shape == (self.tracking_camera.height, self.tracking_camera.width)
            else self.camera
        )
        # Model pixel centres -> tracking pixel centres (the resize maps pixel areas, not corners).
        sx, sy = tracking.width / self.width, tracking.height / self.height
        to_tracking = np.array([sx, sy])
        offset = 0.5 * (to_tracking - 1.0)
        p1 = p1 * to_tracking + offset
        if len(p1) == 0:
            return None
        # Where the dense flow sends each tracking pixel of the rows the road candidates' windows
        # can reach. It is only the warp's prior (the points' motion is read off the warp where
        # Lucas-Kanade lands, see track_road), so it is built at the model's resolution and
        # resized once; the band's rows need not line up with the frame's to a fraction of a pixel.
        top_model = max(0, int(np.floor((p1[:, 1].min() - config.lk_window_px) / sy)))
        top = min(int(round(top_model * sy)), tracking.height - 1)
        v, u = self._model_pixels[:, top_model:]  # (H - top_model, W) each
        warp_model = np.empty(u.shape + (2,), np.float32)
        warp_model[..., 0] = (u + flow_2hw[0, top_model:] + 0.5) * sx - 0.5
        warp_model[..., 1] = (v + flow_2hw[1, top_model:] + 0.5) * sy - (0.5 + top)
        size = (tracking.width, tracking.height - top)
        # A buffer kept from frame to frame: a fresh megabyte each frame costs more in page faults
        # (about 1 ms here) than the resize itself.
        if self._warp_buffer is None or self._warp_buffer.shape != (size[1], size[0], 2):
            self._warp_buffer = np.empty((size[1], size[0], 2), np.float32)
        warp_xy = cv2.resize(warp_model, size, dst=self._warp_buffer)
        p1, p2 = track_road(gray1, gray2, p1, warp_xy, top=top, config=config)
        return p1, p2, tracking

    def _ground_scale(self, gray1: np.ndarray, gray2: np.ndarray, flow_2hw: np.ndarray, pair) -> float | None:
        """Metres per unit baseline from the road plane of this pair, or None if no credible plane."""
        tracks = self._track_road(gray1, gray2, flow_2hw)
        if tracks is None:
            return None
        p1, p2, tracking = tracks
        config = self.ground
        R = pair.R_prev_curr.T  # X_curr = R X_prev + t
        t = -R @ pair.t_prev_curr_unit
        X = ground_candidates(
            normalise(p1, tracking),
            normalise(p2, tracking),
            R,
            t,
            focal_px=float(np.sqrt(tracking.fx * tracking.fy)),
            config=config,
        )
        plane = fit_ground_plane(X, config)
        return None if plane is None else self.camera_height_m / plane.distance
