"""The head's motion of a pair, run only when it is used, answering what an always-running head answers."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ..model.session import NonFiniteOutput


class LazyHead:
    """The head's motion for each pair, run only when asked, with the state an always-running head would have.

    The head's LSTM state is reset every ``period`` steps (the manifest's ``state_reset_period``),
    so what it says of a pair depends on the pairs since the last reset alone. Pairs whose head
    output nobody asks for are kept, not run; when one is asked, the kept pairs since that reset
    are run first, so the answer is the one an always-running head gives, exactly. A model without
    a reset period (``period`` 0) keeps the last ``warmup`` pairs instead: its state is then
    rebuilt from those, an approximation.
    """

    def __init__(
        self,
        *,
        step: Callable[[np.ndarray], np.ndarray],
        reset: Callable[[], None],
        period: int,
        warmup: int = 8,
    ) -> None:
        self._step, self._reset, self.period, self.warmup = step, reset, period, warmup
        self._pending: list[np.ndarray] = []  # flows since the state was last brought up to date
        self._since_reset = 0  # steps an always-running head would have taken since its last reset
        self._stale = False  # the real state is not that of the always-running head at the pending pairs
        self._pairs = 0  # pairs taken: a pair's callable answers only while its pair is the newest
        self.steps = 0  # head steps run, replays included
        self.seconds = 0.0

    def new_pair(self, flow: np.ndarray) -> Callable[[], np.ndarray]:
        """Take this pair's (1, 2, H, W) flow and return the callable that runs the head on it, once."""
        if self.period > 0 and self._since_reset >= self.period:
            self._pending.clear()  # the always-running head resets here: nothing before counts
            self._stale, self._since_reset = True, 0
        self._pending.append(flow)
        self._since_reset += 1
        if self.period == 0 and len(self._pending) > self.warmup + 1:
            del self._pending[0]
            self._stale = True
        self._pairs += 1
        pair = self._pairs
        answer: list[np.ndarray] = []

        def run() -> np.ndarray:
            if answer:
                return answer[0]
            if pair != self._pairs:
                raise RuntimeError(
                    "LazyHead: a pair's head motion can only be asked while it is the newest pair"
                )
            start = time.perf_counter()
            try:
                if self._stale:
                    self._reset()
                self._stale = False
                pending, self._pending = self._pending, []
                for k, past in enumerate(pending):
                    self.steps += 1
                    try:
                        motion = self._step(past)
                    except NonFiniteOutput:
                        # The odometer has reset itself, as an always-running head would have at
                        # that pair; the pairs after it step on from there.
                        self._since_reset = len(pending) - 1 - k
                        if k == len(pending) - 1:
                            raise
                answer.append(motion)
            finally:
                self.seconds += time.perf_counter() - start
            return answer[0]

        return run
