"""The self-calibration pre-pass: a bounded sample of frame pairs of a file source, tracked, and its focal.

Only sources that can be read twice (video files, image folders, globs, KITTI folders) get one:
the pass opens the source with :func:`~deepvo.runtime.sources.readers.open_source`, keeps the frames
of up to ``MAX_PAIRS`` pairs spread evenly over its first ``MAX_FRAMES`` frames, tracks corners
between each pair's frames (:func:`~deepvo.runtime.camera.selfcal.track_corners`, on frames shrunk to
``TRACKING_WIDTH_PX``) and hands the tracks to :func:`~deepvo.runtime.camera.selfcal.estimate_focal`.
The run then opens the source afresh.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..camera.intrinsics import IntrinsicsSpec, default_intrinsics
from ..camera.selfcal import FocalEstimate, estimate_focal, track_corners
from ..sources.readers import SourceSpec, open_source

FILE_KINDS = ("video", "images", "glob", "kitti")
MAX_PAIRS = 30
# The pass is paid before the first row; 30 pairs at 480 px cost 0.5-2 s on two cores
# (docs/self_calibration.md; the most where many pairs turn).
# Every frame up to the last sampled one is decoded (the sources read in order): this bounds the
# pass's cost on a long video (24 s of 25 fps footage; about 2 s of decoding at 960x540).
MAX_FRAMES = 600
TRACKING_WIDTH_PX = 480
# A pair's frames are this far apart in time (at least one frame): more rotation per pair than
# consecutive frames of 25-60 fps footage give, still little enough for Lucas-Kanade.
PAIR_SPACING_S = 0.1


@dataclass(frozen=True)
class SelfCalibration:
    """What the pre-pass gives the run: the intrinsics to use, whether they are the default, and the estimate."""

    intrinsics: IntrinsicsSpec
    defaulted: bool
    estimate: FocalEstimate | None
    seconds: float


def _gray(image: np.ndarray, width: int) -> np.ndarray:
    """A decoded frame as 8-bit gray, shrunk to at most ``width`` pixels across."""
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = image[:, :, 0] if image.shape[2] == 1 else cv2.cvtColor(image, code)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype.kind == "f":
        image = np.clip(image * 255.0, 0, 255).astype(np.uint8)
    if image.shape[1] > width:
        height = max(1, round(image.shape[0] * width / image.shape[1]))
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    return image


def calibrate_focal(spec: SourceSpec, *, camera: int = 0, fps: float | None = None) -> SelfCalibration:
    """The focal of ``spec``'s camera from its own frames, or the documented default with the reason it is used."""
    start = time.perf_counter()
    with open_source(spec, camera=camera, fps=fps) as source:
        count = min(source.frame_count or MAX_FRAMES, MAX_FRAMES)
        rate = getattr(source, "rate", None) or fps or (10.0 if spec.kind == "kitti" else 25.0)
        gap = max(1, round(rate * PAIR_SPACING_S))
        firsts = np.unique(np.linspace(0, max(0, count - gap - 1), MAX_PAIRS).astype(int))
        wanted = set(firsts.tolist()) | set((firsts + gap).tolist())
        kept, size = {}, None
        for frame in source:
            if frame.index > max(wanted):
                break
            if frame.index in wanted and frame.image is not None:
                kept[frame.index] = _gray(frame.image, TRACKING_WIDTH_PX)
                size = size or frame.image.shape[1::-1]
    pairs = [
        track_corners(kept[i], kept[i + gap])
        for i in firsts.tolist()
        if i in kept and i + gap in kept and kept[i].shape == kept[i + gap].shape
    ]
    estimate = None
    if pairs:
        tracked = next(kept[i] for i in firsts.tolist() if i in kept)
        estimate = estimate_focal(pairs, width=tracked.shape[1], height=tracked.shape[0])
    seconds = time.perf_counter() - start
    if estimate is not None and estimate.confident:
        origin = (
            f"self-calibrated ({estimate.hfov_deg:.1f} deg, confidence {estimate.confidence:.2f} "
            f"from {estimate.pairs_used} pairs)"
        )
        return SelfCalibration(IntrinsicsSpec(origin, hfov_deg=estimate.hfov_deg), False, estimate, seconds)
    reason = estimate.reason if estimate is not None else "no frame pair could be read"
    if estimate is not None and estimate.hfov_deg is not None:
        # The rejected estimate too, so that a user can judge it against the lens they know.
        reason = (
            f"{estimate.hfov_deg:.1f} deg, confidence {estimate.confidence:.2f} from "
            f"{estimate.pairs_used} pairs; {reason}"
        )
    fallback = default_intrinsics()
    fallback = replace(fallback, origin=f"{fallback.origin}; self-calibration not confident: {reason}")
    return SelfCalibration(fallback, True, estimate, seconds)
