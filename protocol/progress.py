"""A one-line live progress display on stderr, shared by the game and the learner processes.

It redraws in place (carriage return) at most ``interval`` seconds apart when stderr is a
terminal, and prints a plain line every ``log_interval`` seconds otherwise (a log file, CI), so
long work always shows that it is alive without flooding a file.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressLine:
    def __init__(self, enabled: bool = True, interval: float = 0.5, log_interval: float = 10.0,
                 stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty()
        self.interval = interval if self.tty else log_interval
        self._last = 0.0
        self._width = 0

    def update(self, text: str, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < self.interval:
            return
        self._last = now
        if self.tty:
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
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


def rate(count: float, seconds: float) -> float:
    return count / seconds if seconds > 0 else 0.0
