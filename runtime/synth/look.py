"""Per-sequence camera randomisation: exposure, gamma, tint, vignetting, motion blur, noise, compression.

A :class:`Look` is drawn once per sequence (from the sequence's own generator, so a seed fixes
it) and applied to every rendered frame of both cameras. Only the pixels change: poses, depth
and ground-truth flow stay exact. Motion blur follows each pixel's own image motion (from its
depth and the camera's motion over the exposure), so it is right for rotation, forward motion
and near and far things alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MAX_BLUR_TAPS = 8


@dataclass(frozen=True)
class Look:
    """How the sequence's camera renders light; :data:`NEUTRAL` changes nothing."""

    exposure: float = 1.0  # gain on linear-ish intensity
    gamma: float = 1.0  # out = in ** gamma, on [0, 1]
    tint_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignetting: float = 0.0  # brightness lost at the image corners
    blur_fraction: float = 0.0  # the shutter is open this fraction of the frame interval
    noise_std: float = 0.0  # read noise, 8-bit levels
    shot_noise: float = 0.0  # photon noise: std = shot_noise * sqrt(level)
    jpeg_quality: int = 100  # the video path's frames are JPEG-compressed at this quality
    compress_frames: bool = False  # the image files too, not only the video

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Look:
        """A random look: from dim and flat to bright and contrasty, clean to noisy and blurred."""
        return cls(
            exposure=float(np.exp(rng.uniform(np.log(0.55), np.log(1.6)))),
            gamma=float(np.exp(rng.uniform(np.log(0.7), np.log(1.45)))),
            tint_bgr=tuple(float(v) for v in rng.uniform(0.9, 1.1, 3)),
            vignetting=float(rng.uniform(0.0, 0.45)),
            blur_fraction=float(rng.uniform(0.0, 0.4)) if rng.random() < 0.6 else 0.0,
            noise_std=float(rng.uniform(0.0, 5.0)),
            shot_noise=float(rng.uniform(0.0, 0.5)),
            jpeg_quality=int(rng.integers(25, 96)),
            compress_frames=bool(rng.random() < 0.5),
        )

    @property
    def is_neutral(self) -> bool:
        return self == NEUTRAL

    def apply(
        self, bgr: np.ndarray, *, rng: np.random.Generator, flow_exposure: np.ndarray | None = None
    ) -> np.ndarray:
        """(H, W, 3) uint8 -> (H, W, 3) uint8 as this camera sees it.

        ``flow_exposure`` (2, H, W): where each pixel moves over one frame interval (NaN where
        unknown); the image is averaged along ``blur_fraction`` of it.
        """
        if self.is_neutral:
            return bgr
        image = bgr.astype(np.float32)
        if self.blur_fraction > 0 and flow_exposure is not None:
            image = _motion_blur(image, np.nan_to_num(flow_exposure) * self.blur_fraction)
        height, width = bgr.shape[:2]
        gain = self.exposure * np.asarray(self.tint_bgr, np.float32)
        if self.vignetting > 0:
            y = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / (height / 2)
            x = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / (width / 2)
            r2 = (x[None, :] ** 2 + y[:, None] ** 2) / 2  # 1 at the corners
            image *= (1.0 - self.vignetting * r2)[..., None]
        image = 255.0 * np.clip(image * (gain / 255.0), 0.0, 1.0) ** self.gamma
        if self.noise_std > 0 or self.shot_noise > 0:
            std = np.sqrt(self.noise_std**2 + self.shot_noise**2 * image)
            image += std * rng.standard_normal(image.shape, dtype=np.float32)
        out = np.clip(image + 0.5, 0, 255).astype(np.uint8)
        return jpeg(out, self.jpeg_quality) if self.compress_frames else out


NEUTRAL = Look()


def jpeg(bgr: np.ndarray, quality: int) -> np.ndarray:
    """The image after a JPEG round trip at ``quality`` (1-100): blocking and ringing artefacts."""
    ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("OpenCV failed to JPEG-encode a frame")
    return cv2.imdecode(data, cv2.IMREAD_COLOR)


def _motion_blur(image: np.ndarray, flow_2hw: np.ndarray) -> np.ndarray:
    """Average the image along each pixel's motion path ``p + a * flow``, a in [0, 1]."""
    extent = float(np.max(np.abs(flow_2hw))) if flow_2hw.size else 0.0
    taps = int(min(MAX_BLUR_TAPS, np.ceil(extent)))
    if taps < 2:
        return image
    height, width = image.shape[:2]
    u = np.arange(width, dtype=np.float32)[None, :]
    v = np.arange(height, dtype=np.float32)[:, None]
    out = np.zeros_like(image)
    for a in np.linspace(0.0, 1.0, taps, dtype=np.float32):
        map_x = (u + a * flow_2hw[0]).astype(np.float32)
        map_y = (v + a * flow_2hw[1]).astype(np.float32)
        out += cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out / taps
