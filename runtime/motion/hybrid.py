"""``--motion hybrid``: two-view geometry of the flow with a metric scale, the head where geometry cannot say.

Rotation and translation direction come from the essential matrix of the flow
(:mod:`deepvo.runtime.motion.epipolar`), the translation's length from the scale source
(``--scale``): ``ground``, the road under a camera of known height
(:mod:`deepvo.runtime.motion.road`), or ``head``, the head's translation norm, both through the
same temporal filter (:class:`~deepvo.runtime.motion.scale.ScaleFilter`). A standstill is zero
motion; a pair with too little parallax (a car at walking pace or standing, or only turning)
keeps the rotation, fit alone, and does not move; a pair with too few inliers takes the head's
motion.

Each row says where its translation's length came from (the CSV's ``scale`` column,
:data:`~deepvo.runtime.poses.records.SCALES`): ``ground`` where the road measured it, ``carried``
where the filter carried a road scale over at most ``CARRY_FRAMES`` pairs without one, ``head``
where the head's norm stood in, ``none`` where the row does not move. The head runs only when its
output is used.

The road is scored on the source frame, undistorted and shrunk to ``RoadConfig.tracking_width_px``
(:class:`~deepvo.runtime.motion.tracking.TrackingView`).
"""

from __future__ import annotations

import numpy as np

from ..camera.intrinsics import CameraIntrinsics, IntrinsicsSpec
from ..errors import InputError
from ..model.flow_dis import gray_u8
from ..model.session import VisualOdometer
from ..poses.records import PairDiagnostics
from ..poses.se3 import matrix_to_euler
from .epipolar import EpipolarConfig, estimate_two_view, texture_score
from .road import RoadAttitude, RoadConfig, RoadFootprint, measure_road, radial_gradient
from .scale import KITTI_CAMERA_HEIGHT_M, ScaleFilter
from .strategy import HeadCall, MotionStep, MotionStrategy, PairMotion
from .tracking import TrackingView

SCALE_SOURCES = ("ground", "head")
# After a standstill, at most this many frames move by nothing while the road has no scale yet.
STOP_HOLD_FRAMES = 9
# A road scale is carried over at most this many pairs without a road reading (1 s at 25 fps,
# 2.5 s at 10 Hz); after that the head's norm stands in and the road search starts afresh.
CARRY_FRAMES = 25
# The footprint is rebuilt when the learnt road normal has moved this far (degrees) since it was built.
FOOTPRINT_REBUILD_DEG = 0.25


def check_scale_options(*, scale: str, camera_height_m: float) -> None:
    """An :class:`InputError` for a scale source or camera height the hybrid cannot use."""
    if scale not in SCALE_SOURCES:
        raise InputError(f"unknown scale source {scale!r}; expected one of {', '.join(SCALE_SOURCES)}")
    if not (np.isfinite(camera_height_m) and camera_height_m > 0):
        raise InputError(f"camera height must be a positive number of metres, got {camera_height_m}")


class HybridMotion(MotionStrategy):
    """Each pair's rotation and direction from the essential matrix, its length from the road or the head.

    Besides the previous frame and the head's state it keeps the previous model frame's texture
    (the essential matrix's) and tracking image and its gradient (the road's), the scale filter,
    the learnt road attitude and the stop and carry counters.
    ``width`` and ``height`` are the model's input size (the flow's); source frames' K comes from
    ``intrinsics`` at their own size (:meth:`set_source_size`).
    """

    def __init__(
        self,
        *,
        odometer: VisualOdometer | None,
        intrinsics: IntrinsicsSpec,
        intrinsics_defaulted: bool = False,
        width: int,
        height: int,
        scale: str = "ground",
        camera_height_m: float = KITTI_CAMERA_HEIGHT_M,
        camera_height_origin: str = "--camera-height",
        epipolar: EpipolarConfig | None = None,
        road: RoadConfig | None = None,
    ) -> None:
        check_scale_options(scale=scale, camera_height_m=camera_height_m)
        self.intrinsics, self.scale_source = intrinsics, scale
        # True when nobody said what the camera is: vo-run warns that a default K is in use.
        self.intrinsics_defaulted = intrinsics_defaulted
        self.width, self.height = width, height
        self.camera_height_m, self.camera_height_origin = camera_height_m, camera_height_origin
        self.epipolar, self.road = epipolar or EpipolarConfig(), road or RoadConfig()
        self.filter = ScaleFilter()
        self.camera: CameraIntrinsics | None = None  # K (and distortion) at the model's resolution
        self.tracking: TrackingView | None = None  # the source frames' size: the road's image and K
        super().__init__(odometer=odometer)

    def reset(self) -> None:
        """A new stream: forget the previous frame, the head's state, the scale history and the learnt attitude."""
        super().reset()
        self.filter.reset()
        self.attitude = RoadAttitude()
        self._footprint: RoadFootprint | None = None  # laid out for the attitude's normal
        # What _keep keeps of the previous frame: tracking image, gradient (None for head scale), texture.
        self._prev: tuple[np.ndarray | None, np.ndarray | None, np.ndarray] | None = None
        self._since_stop: int | None = None  # frames since a standstill without a road scale
        self._since_ground: int | None = None  # pairs since the last road reading the filter took

    @property
    def source_camera(self) -> CameraIntrinsics | None:
        """K (and distortion) of the source frames, once their size is known."""
        return self.tracking.source if self.tracking is not None else None

    @property
    def tracking_camera(self) -> CameraIntrinsics | None:
        """The pinhole K of the undistorted tracking image."""
        return self.tracking.camera if self.tracking is not None else None

    def set_source_size(self, *, width: int, height: int) -> None:
        """Resolve K for source frames of this size (a bad K is an :class:`InputError`) and follow the resize."""
        source = self.source_camera
        if source is not None and (source.width, source.height) == (width, height):
            return
        source = self.intrinsics.resolve(width=width, height=height)
        # preprocess_frame resizes the whole frame (no crop), so K scales per axis.
        self.camera = source.scaled(width=self.width, height=self.height)
        self.tracking = TrackingView(source=source, width_px=self.road.tracking_width_px)
        self._footprint = None
        # The model frame's texture does not depend on the source's size; the road's images do.
        self._prev = None if self._prev is None else (None, None, self._prev[2])

    def _gradient(self, image: np.ndarray) -> np.ndarray:
        foe = self.tracking_camera.K @ self.attitude.travel_direction
        return radial_gradient(image, foe[:2] / foe[2])

    def step(self, frame_chw: np.ndarray, source_image: np.ndarray | None = None) -> MotionStep | None:
        """:meth:`MotionStrategy.step`, with K resolved for the source frame's size first."""
        if source_image is not None:
            self.set_source_size(width=source_image.shape[1], height=source_image.shape[0])
        return super().step(frame_chw, source_image)

    def start(self, frame_chw: np.ndarray, source_image: np.ndarray | None = None) -> None:
        """Take this frame and its source image (None: the road on the model's frame) as the previous one."""
        self._prev = self._keep(frame_chw, source_image)

    def _keep(
        self, frame_chw: np.ndarray, source_image: np.ndarray | None
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
        """This frame as the next pair needs it: road image and gradient (None for head scale), texture."""
        if self.camera is None:
            raise InputError("HybridMotion needs the source frame size: call set_source_size() first")
        texture = texture_score(gray_u8(frame_chw))
        if self.scale_source != "ground":
            return None, None, texture
        image = self.tracking.image(frame_chw, source_image)
        return image, self._gradient(image), texture

    def pair_motion(
        self, frame_chw: np.ndarray, flow: np.ndarray, head: HeadCall, source_image: np.ndarray | None = None
    ) -> PairMotion:
        """Motion from the previous frame to ``frame_chw`` given their (1, 2, H, W) flow.

        ``head()`` returns the DeepVO head's motion for the pair; it is called only when that motion
        or its norm is used. ``source_image`` is the decoded frame that ``frame_chw`` was made from
        (None: score the road on the model-resolution frame); pass the same kind to :meth:`start`.
        """
        prev, self._prev = self._prev, self._keep(frame_chw, source_image)
        self.last_pair = None
        pair = estimate_two_view(
            flow[0], self.camera, self.epipolar, texture=prev[2] if prev is not None else None
        )
        if pair.status in ("static", "low_parallax"):
            # The car stands (or crawls): the speeds before the stop say nothing about those after it.
            # Only where the road has given a scale before is "no scale yet" the car pulling away.
            if self.filter.value is not None or self._since_stop is not None:
                self._since_stop = 0
            self.filter.reset()
            self._since_ground = None
        if pair.status == "static":
            return np.zeros(6), "static", "none"
        if pair.status == "low_parallax":
            return np.concatenate([matrix_to_euler(pair.R_prev_curr), np.zeros(3)]), "rotation", "none"
        if not pair.ok:
            if self.scale_source == "head":
                motion = head()
                self.filter.update(float(np.linalg.norm(motion[3:])))
                return motion, "head", "head"
            self.filter.update(None)
            self._age_ground()
            return head(), "head", "head"
        forward = self.attitude.add_direction(pair.t_prev_curr_unit) and self.attitude.agrees(
            pair.t_prev_curr_unit
        )
        if self.scale_source == "head":
            scale, label = self.filter.update(float(np.linalg.norm(head()[3:]))), "head"
        else:
            scale, label = self._road_scale(prev if forward else None, pair)
        if scale is None:
            # No scale yet. Pulling away from a stop, where the road moves too little to measure,
            # the car has barely moved: for a few frames that is zero. Otherwise the head's norm is
            # the only metric scale there is.
            if self._since_stop is not None and self._since_stop < STOP_HOLD_FRAMES:
                scale, label, self._since_stop = 0.0, "none", self._since_stop + 1
            else:
                scale, label = float(np.linalg.norm(head()[3:])), "head"
        elif label == "ground":
            self._since_stop = None
        motion = np.concatenate([matrix_to_euler(pair.R_prev_curr), pair.t_prev_curr_unit * scale])
        return motion, "essential", label

    def assumptions(self) -> list[str]:
        """Warnings, before the run, about what the metric scale rests on that nobody said."""
        notes = []
        if self.intrinsics_defaulted:
            notes.append(
                f"no camera intrinsics given (--calib, --intrinsics or --hfov): using the {self.intrinsics.origin}; "
                "distances scale with the focal length"
            )
        if self.scale_source == "ground" and self.camera_height_origin == "assumed":
            notes.append(
                f"no --camera-height given: assuming {self.camera_height_m:g} m, a car dashcam's (1.2-1.5 m); "
                "distances scale with it"
            )
        return notes

    def scale_warning(self, road_share: float | None) -> str | None:
        """The end-of-run warning when fewer than half of the moving rows have a road scale, else None."""
        if self.scale_source != "ground" or road_share is None or road_share >= 0.5:
            return None
        return (
            f"only {100 * road_share:.0f} % of the moving rows have a scale from the road: the other distances are "
            "the DeepVO head's, not measured; a calibrated camera (--calib) and its height (--camera-height) help "
            "the road to measure, and --debug-video shows what it saw"
        )

    def report(self) -> list[str]:
        """The camera and road summary of a hybrid run, one line each."""
        if self.source_camera is None:
            return []
        camera = self.source_camera
        lines = [
            f"camera: {camera.hfov_deg:.1f} deg horizontal field of view, fx {camera.fx:.1f} px at "
            f"{camera.width}x{camera.height} ({self.intrinsics.origin})"
            + (", lens distortion undistorted" if camera.distortion else "")
        ]
        if self.scale_source == "ground":
            attitude = self.attitude
            lines.append(
                f"road: camera height {self.camera_height_m:g} m ({self.camera_height_origin}); "
                f"camera pitch {attitude.pitch_deg:+.1f} deg (down +), roll {attitude.roll_deg:+.1f} deg, "
                f"learnt from {attitude.readings} road readings"
            )
        return lines

    def _age_ground(self) -> None:
        if self._since_ground is not None:
            self._since_ground += 1

    def _road_scale(self, prev, pair) -> tuple[float | None, str]:
        """This pair's filtered metres per frame and its provenance, from the road if it can say."""
        fresh = self._since_ground is not None and self._since_ground < CARRY_FRAMES
        measurement = None
        if prev is not None and prev[0] is not None and prev[0].shape == self._prev[0].shape:
            footprint = self._current_footprint()
            R = pair.R_prev_curr.T  # X_curr = R X_prev + t
            t = -R @ pair.t_prev_curr_unit
            prior = self.filter.value / self.camera_height_m if fresh and self.filter.value else None
            measurement = measure_road(
                prev[1],
                self._prev[1],
                footprint=footprint,
                normal=self.attitude.normal,
                R=R,
                t=t,
                prior_tau=prior,
            )
            if measurement is not None:
                self.attitude.add_lean(measurement.lean)
                self.last_pair = PairDiagnostics(
                    road_prev_px=self.tracking.to_source(measurement.cell_centres_px),
                    road_curr_px=self.tracking.to_source(
                        self._moved(measurement, R, t, self.attitude.normal)
                    ),
                    road_inlier=measurement.inlier,
                    horizon_px=self.tracking.horizon_px(self.attitude.normal),
                )
        if measurement is not None:
            scale = self.filter.update(measurement.tau * self.camera_height_m)
            if self.filter.last_accepted:
                self._since_ground = 0
                return scale, "ground"
        else:
            scale = self.filter.update(None)
        self._age_ground()
        if scale is not None and self._since_ground is not None and self._since_ground <= CARRY_FRAMES:
            return scale, "carried"
        return None, "head"

    def _current_footprint(self) -> RoadFootprint:
        normal = self.attitude.normal
        built = self._footprint
        if (
            built is None
            or np.degrees(np.arccos(np.clip(built.normal @ normal, -1, 1))) > FOOTPRINT_REBUILD_DEG
        ):
            self._footprint = RoadFootprint(camera=self.tracking_camera, normal=normal, config=self.road)
        return self._footprint

    def _moved(self, measurement, R: np.ndarray, t: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Where each voting cell's centre went under its own reading: (C, 2) tracking pixels."""
        K = self.tracking_camera.K
        x = (
            np.column_stack([measurement.cell_centres_px, np.ones(len(measurement.cell_taus))])
            @ np.linalg.inv(K).T
        )
        moved = x @ R.T + np.outer((x @ normal) * measurement.cell_taus, t)  # (R + tau t n^T) x per cell
        moved = moved @ K.T
        return moved[:, :2] / moved[:, 2:3]
