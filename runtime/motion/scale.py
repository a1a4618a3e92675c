"""The metric scale in time: a small Kalman filter on the distance driven per frame.

Scale changes slowly (it is the distance driven per frame), so :class:`ScaleFilter`, a filter on
speed and its change, smooths the per-pair measurements (the road's, :mod:`.road`, or the head's
norm) and gates out the wild ones.
"""

from __future__ import annotations

import numpy as np

KITTI_CAMERA_HEIGHT_M = 1.65
# A car's windscreen camera sits 1.2-1.5 m over the road (KITTI's roof rig, 1.65 m, is higher); the
# road's distances scale with the height, so the middle of that range is the guess, with a warning.
DEFAULT_CAMERA_HEIGHT_M = 1.35


class ScaleFilter:
    """Causal robust filter of metres per frame: a Kalman filter on speed and its change, with gating.

    The state is the speed (metres per frame) and its change per frame, so a steady braking or
    pulling away is followed without the half-window lag of a running median, and through a gap
    (a van covering the road) the estimate carries on with the last change and a growing
    uncertainty. Measurements have a relative error (``noise``: the plane's distance is relative
    to the scene); one further than ``gate`` standard deviations from the prediction is held back,
    and held-back values that keep coming and agree with each other (``window // 2`` of them within
    ``window`` frames, within ``agree`` of their median) are a real change rather than outliers and
    restart the filter there. The process noise (``q_speed``, ``q_accel``, per frame) allows what
    cars do at 10 Hz: a braking of 3 m/s^2 that sets in within half a second changes the change of
    speed by 0.006 m/frame^2 per frame (on a synthetic drive, half that made the filter trail a
    braking car by 8 %). A stop is not a gap: the caller resets the filter when the car stands.
    """

    def __init__(
        self,
        *,
        noise: float = 0.08,
        q_speed: float = 0.005,
        q_accel: float = 0.006,
        gate: float = 3.0,
        window: int = 9,
        agree: float = 0.2,
    ) -> None:
        self.noise, self.q_speed, self.q_accel, self.gate = noise, q_speed, q_accel, gate
        self.window, self.agree = window, agree
        self.reset()

    @property
    def value(self) -> float | None:
        """The current estimate of metres per frame (0 once braking has ended), or None before the first measurement."""
        return None if self._x is None else float(self._x[0])

    def _start(self, measurement: float) -> None:
        self._x = np.array([measurement, 0.0])  # (speed, change of speed per frame)
        self._P = np.diag([(self.noise * measurement) ** 2, (0.02 * measurement) ** 2])

    def update(self, measurement: float | None) -> float | None:
        """Take this frame's measurement (None: none) and return the filtered scale for this frame."""
        self._frame += 1
        if self._x is not None:
            F = np.array([[1.0, 1.0], [0.0, 1.0]])
            self._x = F @ self._x
            self._P = F @ self._P @ F.T + np.diag([self.q_speed**2, self.q_accel**2])
            if self._x[0] < 0:  # braking ends at a standstill, not in reverse
                self._x = np.zeros(2)
        self._held = [(f, v) for f, v in self._held if f > self._frame - self.window]
        self.last_accepted = False
        if measurement is None or not np.isfinite(measurement) or measurement <= 0:
            return self.value
        if self._x is None:
            self._start(float(measurement))
            self.last_accepted = True
            return self.value
        measurement = float(measurement)
        innovation = measurement - self._x[0]
        variance = self._variance(measurement)
        if innovation**2 <= self.gate**2 * variance:
            gain = self._P[:, 0] / variance
            self._x = self._x + gain * innovation
            self._P = self._P - np.outer(gain, self._P[0, :])
            self._held.clear()
            self.last_accepted = True
            return self.value
        self._held.append((self._frame, measurement))
        needed = max(1, self.window // 2)
        if len(self._held) >= needed:
            # The new level is what most held-back values agree on; a stray among them stays out.
            level = float(np.median([v for _, v in self._held]))
            agree = [v for _, v in self._held if abs(v - level) <= self.agree * level]
            if len(agree) >= needed:
                self._start(float(np.median(agree)))
                self._held.clear()
                self.last_accepted = True
        return self.value

    def _variance(self, measurement: float) -> float:
        """Variance of a measurement's innovation; its error is relative to the true value, between the two."""
        return float(self._P[0, 0] + (self.noise * max(float(self._x[0]), measurement)) ** 2)

    def reset(self) -> None:
        self._frame = 0
        # Whether the latest update's measurement went into the estimate (not None, not held back).
        self.last_accepted = False
        self._x: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._held: list[tuple[int, float]] = []
