"""vo-run --flow-preview: a PNG grid of a few evenly spaced source frames beside their optical flow.

The flow is drawn in the Middlebury colour wheel (Baker et al., "A Database and Evaluation
Methodology for Optical Flow", IJCV 2011) as torchvision's ``flow_to_image`` draws it: hue is the
direction, saturation the magnitude (white is still, full colour is the scale's top). All rows
share one scale so their colours compare: the 99th percentile of the flow shown (torchvision
takes each image's maximum, which one fast outlier washes out); the legend gives it in source
pixels per frame.

The stream's length is unknown in advance (a camera), so :class:`FlowSampler` keeps every
``stride``-th pair and doubles the stride (dropping every other kept pair) whenever it holds more
than ``KEEP_PER_ROW * rows``: a bounded number of thumbnails whatever the length, spread evenly
over the stream, from which the grid takes ``rows`` evenly spaced ones.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..files import atomic_write_bytes
from ..poses.records import PoseRecord
from ..sources.frames import Frame

DEFAULT_ROWS = 5
# Kept pairs per grid row, at most: picking rows from 2-4x as many keeps their spacing within 1.5x.
KEEP_PER_ROW = 4
SCALE_PERCENTILE = 99.0
TILE_WIDTH_PX = 480  # each frame and each flow image in the grid
FONT = cv2.FONT_HERSHEY_SIMPLEX
# Colours per segment of the wheel (red-yellow, yellow-green, green-cyan, cyan-blue, blue-magenta,
# magenta-red): Middlebury's, chosen for perceptually similar steps.
WHEEL_SEGMENTS = (15, 6, 4, 11, 13, 6)


def colour_wheel() -> np.ndarray:
    """(55, 3) RGB uint8 colours around the Middlebury wheel, red first."""
    rising = [np.floor(255 * np.arange(n) / n) for n in WHEEL_SEGMENTS]
    ry, yg, gc, cb, bm, mr = WHEEL_SEGMENTS
    full = np.full
    segments = [
        np.stack([full(ry, 255), rising[0], full(ry, 0)], 1),
        np.stack([255 - rising[1], full(yg, 255), full(yg, 0)], 1),
        np.stack([full(gc, 0), full(gc, 255), rising[2]], 1),
        np.stack([full(cb, 0), 255 - rising[3], full(cb, 255)], 1),
        np.stack([rising[4], full(bm, 0), full(bm, 255)], 1),
        np.stack([full(mr, 255), full(mr, 0), 255 - rising[5]], 1),
    ]
    return np.concatenate(segments).astype(np.uint8)


def flow_to_colour(flow_uv: np.ndarray, *, max_norm: float | None = None) -> np.ndarray:
    """(H, W, 2) flow (u right, v down) -> (H, W, 3) RGB uint8; full colour at ``max_norm`` (default: the max)."""
    flow = np.asarray(flow_uv, dtype=np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise InputError(f"expected an (H, W, 2) flow, got shape {flow.shape}")
    norm = float(np.sqrt((flow**2).sum(axis=2)).max()) if max_norm is None else float(max_norm)
    u, v = (flow / (norm + 1e-5)).transpose(2, 0, 1)  # torchvision's epsilon: still flow stays white
    wheel = colour_wheel().astype(np.float64) / 255.0
    n = len(wheel)
    radius = np.minimum(np.sqrt(u**2 + v**2), 1.0)
    position = (np.arctan2(-v, -u) / np.pi + 1.0) / 2.0 * (n - 1)
    k0 = np.floor(position).astype(np.int64)
    k1 = (k0 + 1) % n
    f = (position - k0)[..., None]
    colour = (1.0 - f) * wheel[k0] + f * wheel[k1]
    colour = 1.0 - radius[..., None] * (1.0 - colour)
    return np.floor(255.0 * colour).astype(np.uint8)


def source_flow(flow: np.ndarray, *, source_size: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """(1, 2, h, w) model-resolution flow -> (H, W, 2) at ``size`` (W, H), in pixels of a ``source_size`` frame.

    The model sees the whole source frame, resized, so its flow scales back by the size ratio.
    """
    _, _, h, w = flow.shape
    uv = np.ascontiguousarray(flow[0].transpose(1, 2, 0), dtype=np.float32)
    uv = cv2.resize(uv, size, interpolation=cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR)
    return uv * np.array([source_size[0] / w, source_size[1] / h], dtype=np.float32)


def as_bgr(image: np.ndarray) -> np.ndarray:
    """A source frame (gray, BGR or BGRA; uint8, uint16 or float in [0, 1]) as BGR uint8."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        image = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return image[:, :, :3]


class FlowSampler:
    """An observer of the stream keeping evenly spaced (frame, flow) thumbnails in bounded memory."""

    def __init__(self, *, rows: int = DEFAULT_ROWS, tile_width: int = TILE_WIDTH_PX) -> None:
        if rows < 1:
            raise InputError(f"a flow preview needs at least one row, got {rows}")
        self.rows, self.tile_width = rows, tile_width
        self.stride = 1
        self.pairs = 0  # pairs seen so far
        self.kept: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # (pair, frame, BGR tile, flow)

    def __call__(self, frame: Frame, record: PoseRecord, flow: np.ndarray | None) -> None:
        if flow is None or frame.image is None:
            return
        pair, self.pairs = self.pairs, self.pairs + 1
        if pair % self.stride:
            return
        height, width = frame.image.shape[:2]
        tile_height = max(1, round(self.tile_width * height / width))
        tile = cv2.resize(as_bgr(frame.image), (self.tile_width, tile_height), interpolation=cv2.INTER_AREA)
        uv = source_flow(flow, source_size=(width, height), size=(self.tile_width, tile_height))
        self.kept.append((pair, record.frame, tile, uv))
        if len(self.kept) > KEEP_PER_ROW * self.rows:
            self.stride *= 2
            self.kept = [item for item in self.kept if item[0] % self.stride == 0]

    def chosen(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """At most ``rows`` of the kept pairs, evenly spaced, first and last included."""
        if len(self.kept) <= self.rows:
            return list(self.kept)
        picks = np.round(np.linspace(0, len(self.kept) - 1, self.rows)).astype(int)
        return [self.kept[k] for k in picks]


def render_grid(samples: list[tuple[int, int, np.ndarray, np.ndarray]], *, title: str = "") -> np.ndarray:
    """The BGR grid: each sample's frame beside its flow, then a legend with the wheel and the scale."""
    if not samples:
        raise InputError("no frame pair to preview: the stream had fewer than two usable frames")
    magnitudes = [np.sqrt((uv**2).sum(axis=2)) for *_, uv in samples]
    norms = [float(m.max()) for m in magnitudes]
    max_norm = max(
        float(np.percentile(np.concatenate([m.ravel() for m in magnitudes]), SCALE_PERCENTILE)), 1e-3
    )
    rows = []
    for (_, frame, tile, uv), norm in zip(samples, norms, strict=True):
        colours = cv2.cvtColor(flow_to_colour(uv, max_norm=max_norm), cv2.COLOR_RGB2BGR)
        left, right = tile.copy(), colours
        _label(left, f"frame {frame}")
        _label(right, f"max {norm:.1f} px")
        rows.append(np.hstack([left, right]))
    width = rows[0].shape[1]
    rows = [r if r.shape[1] == width else cv2.resize(r, (width, r.shape[0])) for r in rows]
    return np.vstack([*rows, _legend(width, max_norm, title)])


def save_flow_preview(path: str | Path, sampler: FlowSampler, *, title: str = "") -> Path:
    """Write the grid of ``sampler``'s pairs to ``path`` as PNG, atomically."""
    ok, png = cv2.imencode(".png", render_grid(sampler.chosen(), title=title))
    if not ok:
        raise InputError(f"OpenCV could not encode the flow preview for {path}")
    return atomic_write_bytes(path, png.tobytes())


def _label(image: np.ndarray, text: str, *, at: tuple[int, int] = (8, 22)) -> None:
    """White text with a dark outline, readable on any frame."""
    cv2.putText(image, text, at, FONT, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, at, FONT, 0.6, (255, 255, 255), 1, cv2.LINE_AA)


def _legend(width: int, max_norm: float, title: str) -> np.ndarray:
    """A strip with the colour wheel (a disc: direction round it, magnitude out from the centre) and the scale."""
    size = 96
    axis = np.linspace(-max_norm, max_norm, size)
    uv = np.stack(np.meshgrid(axis, axis), axis=2)
    disc = cv2.cvtColor(flow_to_colour(uv, max_norm=max_norm), cv2.COLOR_RGB2BGR)
    outside = np.hypot(uv[..., 0], uv[..., 1]) > max_norm
    disc[outside] = 255
    strip = np.full((size + 16, width, 3), 255, np.uint8)
    strip[8 : 8 + size, 8 : 8 + size] = disc
    lines = [
        title,
        "flow colour: hue = direction (the disc: motion from its centre), saturation = magnitude",
        f"white = still, full colour = {max_norm:.1f} px/frame or more (source pixels; all rows on one scale)",
    ]
    for k, line in enumerate(filter(None, lines)):
        cv2.putText(strip, line, (size + 24, 30 + 26 * k), FONT, 0.5, (40, 40, 40), 1, cv2.LINE_AA)
    return strip
