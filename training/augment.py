"""Training-time augmentation: brightness, contrast, gamma and sensor noise, and left-right mirroring.

One draw of brightness, contrast and gamma applies to every frame of a chunk alike, so the two
frames of each pair differ only as a real camera's consecutive frames do (noise is drawn per
frame, as a sensor's is). It changes the frames, so the flow of an augmented pair must be computed
from them: a training split that is augmented reads frames and runs the flow front-end every step
and bypasses the flow cache, which then holds only the validation pairs (never augmented).
Torch-free: it works on the (T, 3, H, W) float32 frames in [-1, 1] that training reads.

Mirroring works on cached flow too: the flow of mirrored frames is the mirrored flow with its x
component negated, and the motion of a mirrored camera (x -> -x) has its yaw, roll and x
translation negated, exactly, for a principal point on the image's centre line (KITTI's is 1 % of
the width off it). It shows every turn both ways, so the head cannot learn a turning bias.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from deepvo.runtime.errors import ContractError, InputError


@dataclass(frozen=True)
class PhotometricAugmentation:
    """Ranges drawn per chunk; all zero (the default) is off. Intensities are on [0, 1]."""

    brightness: float = 0.0  # add U(-b, b)
    contrast: float = 0.0  # scale about the chunk's mean by U(1 - c, 1 + c)
    gamma: float = 0.0  # raise to exp(U(-g, g))
    noise_std: float = 0.0  # add N(0, s^2) per pixel, s ~ U(0, noise_std)

    def __post_init__(self) -> None:
        limits = {"brightness": 0.5, "contrast": 0.9, "gamma": 1.0, "noise_std": 0.2}
        for name, limit in limits.items():
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not 0.0 <= value <= limit:
                raise InputError(f"augment.{name} must be a number in [0, {limit}], got {value!r}")

    @property
    def enabled(self) -> bool:
        return any(getattr(self, f.name) > 0 for f in fields(self))

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_value(cls, value: Any) -> PhotometricAugmentation:
        """From a preset's or checkpoint's dict (or an instance): unknown keys are an error."""
        if isinstance(value, cls):
            return value
        if not isinstance(value, dict):
            raise InputError(f"augment must be an object like {{'brightness': 0.2}}, got {value!r}")
        try:
            return cls(**value)
        except TypeError as exc:
            raise ContractError(
                f"augment settings {sorted(value)} do not match {[f.name for f in fields(cls)]} ({exc})"
            ) from None


# [yaw, pitch, roll, tx, ty, tz] of T_prev_curr seen in a mirror: S R S and S t with S = diag(-1, 1, 1).
MIRROR_MOTION_SIGNS = np.array([-1.0, 1.0, -1.0, -1.0, 1.0, 1.0])


def mirror_motions(motions_6: np.ndarray) -> np.ndarray:
    """(T, 6) motions [yaw, pitch, roll, tx, ty, tz] -> those of the left-right mirrored camera."""
    return (motions_6 * MIRROR_MOTION_SIGNS).astype(motions_6.dtype)


def mirror_flow(flow: np.ndarray) -> np.ndarray:
    """(T, 2, H, W) flow -> the flow of the mirrored frames: columns reversed, x component negated."""
    out = mirror_frames(flow)
    out[:, 0] *= -1
    return out


def mirror_frames(frames: np.ndarray) -> np.ndarray:
    """(T, C, H, W) frames -> mirrored left-right."""
    return frames[..., ::-1].copy()


def augment_frames(
    frames: np.ndarray, augmentation: PhotometricAugmentation, rng: np.random.Generator
) -> np.ndarray:
    """(T, 3, H, W) float32 in [-1, 1] -> the same frames, augmented alike (noise per frame)."""
    if not augmentation.enabled:
        return frames
    a = augmentation
    brightness = rng.uniform(-a.brightness, a.brightness)
    contrast = rng.uniform(1.0 - a.contrast, 1.0 + a.contrast)
    gamma = float(np.exp(rng.uniform(-a.gamma, a.gamma)))
    x = (frames.astype(np.float32) + 1.0) * 0.5  # [0, 1]
    mean = float(x.mean())
    x = np.clip((x - mean) * contrast + mean + brightness, 0.0, 1.0) ** gamma
    if a.noise_std > 0:
        std = rng.uniform(0.0, a.noise_std)
        x = x + std * rng.standard_normal(x.shape, dtype=np.float32)
    return (np.clip(x, 0.0, 1.0) * 2.0 - 1.0).astype(np.float32)
