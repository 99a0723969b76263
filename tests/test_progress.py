"""The live progress line: it fits the terminal, and no message runs into it."""

from __future__ import annotations

import io

from protocol.progress import ProgressLine, end_lines


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_redraw_fits_the_terminal_and_clears_the_longer_line_before() -> None:
    out = Terminal()
    line = ProgressLine(stream=out, columns=40)
    line.update("x" * 100, force=True)
    first = out.getvalue()
    assert first.startswith("\r") and len(first) == 1 + 39 and first.endswith("…")
    line.update("short", force=True)
    assert out.getvalue()[len(first):] == "\r" + "short".ljust(39)  # the old one blanked
    line.close()
    assert out.getvalue().endswith("\n")


def test_a_live_line_is_ended_before_anything_else_is_printed() -> None:
    out = Terminal()
    line = ProgressLine(stream=out, columns=80)
    line.update("training 1,000 frames", force=True)
    end_lines()  # what launch.py's fail() does before its message, and what runs at exit
    assert out.getvalue().endswith("training 1,000 frames\n")
    end_lines()
    assert out.getvalue().count("\n") == 1  # ended once only


def test_a_log_file_gets_plain_lines() -> None:
    out = io.StringIO()
    line = ProgressLine(stream=out, log_interval=0.0)
    line.update("a" * 300)
    line.update("b")
    assert out.getvalue() == "a" * 300 + "\nb\n"  # not cut: a file has no width
