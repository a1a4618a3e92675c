"""Synthetic KITTI-format driving sequences: a procedural city, a driven path, exact depth and flow.

The world is a Manhattan street grid on a gently sloping ground plane: roads with lane markings,
sidewalks, building boxes set back along every block, street lights, hedges and parked vans. A
sequence's route is planned on that grid first (straights, smooth 90-degree turns, stops at
intersections) and the city is then built around it, dropping anything within reach of the path,
so the camera never passes through geometry.

Rendering is vectorised ray casting against analytic surfaces. Every object is a vertical quad
(a face of an axis-aligned box) and the ground is one plane, so the horizontal direction of a ray
alone decides which faces it can meet and in which order. Each frame the faces are binned into
thin slices of horizontal direction (a quarter pixel wide), each slice keeps the faces a ray can
see over the nearer ones, and each pixel then takes its face from its slice and intersects that
plane exactly. Depth is therefore exact per pixel, and ground-truth flow follows from depth, the
relative pose and the intrinsics. Textures live in one mip-mapped atlas sampled by one
``cv2.remap``. Only numpy, scipy and OpenCV are used.

Modules: ``route`` (grid, route, drive, terrain), ``textures`` (atlas), ``city`` (walls around the
drive), ``corridor`` (a world around a given path, e.g. a real KITTI trajectory), ``look``
(per-sequence camera randomisation), ``road`` and ``dashcam`` (a highway seen by a tilted,
distorting dashcam), ``kitti_views`` (real frames
as a narrower or turned camera), ``render`` (ray caster), ``flow`` (ground-truth flow),
``dataset`` (the KITTI layout on disk).
The names below are the package's public API; other packages import them from here, so the
modules behind them may be rearranged freely.
"""

from .city import make_sequence
from .corridor import make_path_sequence
from .dashcam import UDACITY_DISTORTION, DashcamConfig, DashcamDrive, render_dashcam
from .dataset import camera_offset_cam0, format_calib, generate_dataset, load_path
from .flow import flow_from_depth
from .kitti_views import KittiView, derive_kitti_view
from .route import CAMERA_HEIGHT_M, FRAME_RATE_HZ, make_trajectory

__all__ = [
    "CAMERA_HEIGHT_M",
    "FRAME_RATE_HZ",
    "UDACITY_DISTORTION",
    "DashcamConfig",
    "DashcamDrive",
    "KittiView",
    "camera_offset_cam0",
    "derive_kitti_view",
    "flow_from_depth",
    "format_calib",
    "generate_dataset",
    "load_path",
    "make_path_sequence",
    "make_sequence",
    "make_trajectory",
    "render_dashcam",
]
