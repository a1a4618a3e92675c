"""Synthetic KITTI-format drives: route, textures, city, ray-cast renderer, exact flow, dataset writer.

The names below are the package's public API; other packages import them from here, so the
modules behind them may be rearranged freely.
"""

from .world import (
    CAMERA_HEIGHT_M,
    FRAME_RATE_HZ,
    camera_offset_cam0,
    flow_from_depth,
    format_calib,
    generate_dataset,
    make_sequence,
    make_trajectory,
)

__all__ = [
    "CAMERA_HEIGHT_M",
    "FRAME_RATE_HZ",
    "camera_offset_cam0",
    "flow_from_depth",
    "format_calib",
    "generate_dataset",
    "make_sequence",
    "make_trajectory",
]
