"""``vo-run --motion``: the motion modes by name, and the strategy of each for one model."""

from __future__ import annotations

from ..camera.intrinsics import IntrinsicsSpec
from ..errors import InputError
from ..model.session import VisualOdometer
from .head import HeadMotion
from .hybrid import HybridMotion, check_scale_options
from .scale import KITTI_CAMERA_HEIGHT_M
from .strategy import MotionStrategy

MOTION_MODES = ("deepvo", "hybrid")


def motion_strategy(
    mode: str,
    *,
    odometer: VisualOdometer,
    intrinsics: IntrinsicsSpec,
    intrinsics_defaulted: bool = False,
    scale: str = "ground",
    camera_height_m: float = KITTI_CAMERA_HEIGHT_M,
    camera_height_origin: str = "--camera-height",
) -> MotionStrategy:
    """The strategy of ``mode`` over ``odometer``'s model; the scale options are checked whatever the mode."""
    if mode not in MOTION_MODES:
        raise InputError(f"unknown motion mode {mode!r}; expected one of {', '.join(MOTION_MODES)}")
    check_scale_options(scale=scale, camera_height_m=camera_height_m)
    if mode == "deepvo":
        return HeadMotion(odometer=odometer)
    return HybridMotion(
        odometer=odometer,
        intrinsics=intrinsics,
        intrinsics_defaulted=intrinsics_defaulted,
        width=odometer.width,
        height=odometer.height,
        scale=scale,
        camera_height_m=camera_height_m,
        camera_height_origin=camera_height_origin,
    )
