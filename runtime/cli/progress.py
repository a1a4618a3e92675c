"""The one-line progress display of the commands (vo-run, vo-batch, vo-train), redrawn in place on a terminal."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:  # the training loop draws its line too, without loading the runtime's stream
    from ..stream.pipeline import RunStats


class ProgressLine:
    """A line redrawn in place at most every ``interval_s`` where ``enabled`` (a terminal), else silent.

    ``close(keep=True)`` leaves the last text for good: the redrawn line ended on a terminal, printed
    once elsewhere (a log file reads one line per phase, not every redraw).
    """

    def __init__(self, *, stream: TextIO, enabled: bool, interval_s: float = 0.2) -> None:
        self.stream, self.enabled, self.interval_s = stream, enabled, interval_s
        self.started = time.monotonic()
        self._text: str | Callable[[], str] = ""
        self._last_draw = -float("inf")
        self._width = 0

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.started

    @property
    def text(self) -> str:
        """The last text given."""
        return self._text() if callable(self._text) else self._text

    def update(self, text: str | Callable[[], str], *, force: bool = False) -> None:
        """Show ``text`` (or what ``text()`` returns, made only when it is drawn); ``force`` skips the wait."""
        self._text = text
        now = time.monotonic()
        if self.enabled and (force or now - self._last_draw >= self.interval_s):
            self._last_draw = now
            line = self._text = self.text
            self.stream.write("\r" + line.ljust(self._width))
            self.stream.flush()
            self._width = len(line)

    def clear(self) -> None:
        """Blank the line so that ordinary messages start on a clean one."""
        if self.enabled and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()
            self._width = 0

    def break_line(self) -> None:
        """End the line being redrawn, keeping it, so that the next message starts on its own line."""
        if self.enabled and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0

    def close(self, *, keep: bool = False) -> None:
        """Blank the line, or with ``keep`` leave its last text on a line of its own."""
        if not keep:
            self.clear()
        elif self.enabled and self._width:
            self.stream.write("\r" + self.text.ljust(self._width) + "\n")
            self.stream.flush()
            self._width = 0
        elif self.text:
            self.stream.write(self.text + "\n")
            self.stream.flush()


def run_status(stats: RunStats, frame_index: int, *, total: int | None) -> str:
    """vo-run's line: a bar for a known length, else the frame; speed, distance and lost frames."""
    status = f"{stats.fps:5.1f} fps  {stats.distance_m:8.1f} m"
    if stats.skipped or stats.held:
        status += f"  skipped {stats.skipped}  held {stats.held}"
    if total:
        done = min(frame_index + 1, total)
        return f"{bar(done, total)} {done}/{total}  {status}"
    return f"frame {frame_index}  {status}"


def bar(done: int, total: int, width: int = 30) -> str:
    """``[###...]``: ``done`` of ``total`` (a full bar for nothing to do)."""
    filled = round(width * done / total) if total else width
    return f"[{'#' * filled}{'.' * (width - filled)}]"
