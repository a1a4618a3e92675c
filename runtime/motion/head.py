"""``--motion deepvo``: the DeepVO head's motion of each pair, composed as it comes (the seed's model, exactly)."""

from __future__ import annotations

import numpy as np

from .strategy import HeadCall, MotionStrategy, PairMotion


class HeadMotion(MotionStrategy):
    """Each pair's motion is the head's; nothing but the previous frame and the head's state is kept."""

    def start(self, frame_chw: np.ndarray, source_image: np.ndarray | None = None) -> None:
        """Nothing to keep: the previous frame's flow input is the strategy's own."""

    def pair_motion(
        self, frame_chw: np.ndarray, flow: np.ndarray, head: HeadCall, source_image: np.ndarray | None = None
    ) -> PairMotion:
        return head(), "head", "head"
