"""deepvo: a car's camera video in, its driving trajectory out. This module is the stable Python API.

    from deepvo import track

    for pose in track("drive.mp4", model="models/default", origin=(49.05, 8.40), heading=350):
        print(pose.frame, pose.time_s, pose.T_world_cam[:3, 3], pose.lat, pose.lon)

* :func:`track` streams the poses of anything vo-run reads (video, camera, image folder, glob,
  KITTI sequence); :func:`track_frames` those of numpy images already in memory. Both return a
  :class:`Track`, a generator of :class:`PoseRecord` (one per source frame) with running
  :class:`RunStats`, and vo-run itself is a loop over it. Their options (model, camera, motion)
  are a :class:`TrackOptions`, given as keywords or as one object.
* Errors: :class:`DeepVOError`, subclassed by :class:`InputError` (bad input) and
  :class:`ContractError` (a model that breaks the export contract).

The names are imported on first use, so ``import deepvo.training`` does not load onnxruntime and
``from deepvo import track`` never loads torch. The packages behind them (``deepvo.runtime``,
``deepvo.training``, ``deepvo.export``) are mapped from the checkout's top-level folders.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "track": "deepvo.runtime.stream.track",
    "track_frames": "deepvo.runtime.stream.track",
    "Track": "deepvo.runtime.stream.track",
    "TrackOptions": "deepvo.runtime.stream.options",
    "PoseRecord": "deepvo.runtime.poses.records",
    "RunStats": "deepvo.runtime.stream.pipeline",
    "DeepVOError": "deepvo.runtime.errors",
    "InputError": "deepvo.runtime.errors",
    "ContractError": "deepvo.runtime.errors",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'deepvo' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
