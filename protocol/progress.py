"""A one-line live progress display on stderr, shared by the game and the learner processes.

It redraws in place (carriage return) at most ``interval`` seconds apart when stderr is a
terminal, cut to the terminal's width (a longer line would wrap, and every redraw would leave a
new line behind), and prints a plain line every ``log_interval`` seconds otherwise (a log file,
CI), so long work always shows that it is alive without flooding a file. A line still drawn when
something else is printed, or when the process exits, is ended first (:func:`end_lines`), so no
message runs into it.
"""

from __future__ import annotations

import atexit
import shutil
import sys
import time
import weakref
from typing import TextIO

_LIVE: "weakref.WeakSet[ProgressLine]" = weakref.WeakSet()


def end_lines() -> None:
    """End every progress line still drawn in place (before a message, and at exit)."""
    for line in list(_LIVE):
        line.close()


atexit.register(end_lines)


class ProgressLine:
    def __init__(self, enabled: bool = True, interval: float = 0.5, log_interval: float = 10.0,
                 stream: TextIO | None = None, columns: int | None = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty()
        self.interval = interval if self.tty else log_interval
        self.columns = columns  # None: the terminal's width at each redraw
        self._last = 0.0
        self._width = 0

    def _fit(self, text: str) -> str:
        columns = self.columns or shutil.get_terminal_size((100, 24)).columns
        room = max(10, columns - 1)  # the last column would wrap on some terminals
        return text if len(text) <= room else text[: room - 1] + "…"

    def update(self, text: str, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < self.interval:
            return
        self._last = now
        if self.tty:
            text = self._fit(text)
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
            _LIVE.add(self)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self, text: str | None = None) -> None:
        if text is not None:
            self.update(text, force=True)
        if self.enabled and self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()
        self._width = 0
        _LIVE.discard(self)


def rate(count: float, seconds: float) -> float:
    return count / seconds if seconds > 0 else 0.0
