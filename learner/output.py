"""What the learner shows as it runs: console lines, the progress line, ``learner_metrics.jsonl``
and TensorBoard, and the evaluator's latest point.

==========================  =====================================================================
console                     ``learner: ...`` lines (``say``): refusals, games gone or back; peer
                            text in them is made printable and cut to 2 x PRINTABLE_LIMIT
progress line               the accounting's line (``learner/accounting.py``) and, once the
                            evaluator has a point, `` | eval S% at F``
learner_metrics.jsonl       a row of counters about once a second (every 0.5 s at most)
TensorBoard                 each training episode (``train/*``) and, with every metrics row,
                            rates, loss and Q-values (``learner/*``); steps are frames
==========================  =====================================================================

Nothing here decides anything the run computes: a learner with its output cut off trains the
same.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from learner.accounting import Accounting
from learner.metrics import EpisodeLog
from learner.tensorboard import EventWriter
from protocol.checkpoint import EVAL_LOG
from protocol.fields import PRINTABLE_LIMIT, printable
from protocol.progress import ProgressLine

SHOW_EVERY = 0.5  # [s] at most one metrics row and progress line this often (unless forced)


class EvalPoint:
    """The evaluator's latest point in ``run_dir``'s eval.jsonl, read again when it changes."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self._seen: tuple[float, dict[str, Any] | None] = (0.0, None)  # mtime, last point

    def line(self) -> str:
        """The point for the progress line ("" when there is none)."""
        path = self.run_dir / EVAL_LOG
        try:
            mtime = path.stat().st_mtime
        except FileNotFoundError:
            return ""
        if mtime != self._seen[0]:
            lines = path.read_bytes()[-4096:].splitlines()
            try:
                self._seen = (mtime, json.loads(lines[-1]) if lines else None)
            except ValueError:  # a line being written: read it next time
                pass
        point = self._seen[1]
        return "" if point is None else \
            f" | eval {point['success_rate']:.0%} at {point['frame']:,}"


class Output:
    """The learner's console, progress line, metrics rows and TensorBoard events."""

    def __init__(self, run_dir: Path, progress: bool, total_frames: int | None) -> None:
        self.progress = ProgressLine(progress)
        self.total_frames = total_frames
        # A line of counters about once a second: rates over any window can be read off later.
        self.metrics_file = (run_dir / "learner_metrics.jsonl").open("a", encoding="utf-8")
        self.tb = EventWriter(run_dir, "learner")
        self.eval = EvalPoint(run_dir)
        self.shown_at = 0.0  # [s] monotonic time of the last row

    def say(self, text: str) -> None:
        self.progress.close()
        # Peer text (an Error's message, a game id quoted in a refusal) reaches this line.
        print(f"learner: {printable(text, 2 * PRINTABLE_LIMIT)}", flush=True)

    def episode(self, record: dict[str, Any]) -> None:
        """A training episode ended (``EpisodeLog.on_episode``)."""
        length = max(int(record["length"]), 1)
        shares = {f"train/branch_{name}": count / length
                  for name, count in record["branches"].items()}
        self.tb.scalars(int(record["frames"]), {
            "train/return": record["return"], "train/success": float(record["outcome"] == "goal"),
            "train/length": record["length"], "train/epsilon": record["epsilon"], **shares})

    def show(self, accounting: Accounting, frames: int, updates: int, episodes: EpisodeLog,
             bytes_in: int, bytes_out: int, last_update: dict[str, float],
             force: bool = False) -> None:
        """A metrics row, TensorBoard scalars and the progress line, at most every SHOW_EVERY
        seconds unless ``force``."""
        now = time.monotonic()
        if not force and now - self.shown_at < SHOW_EVERY:
            return
        self.shown_at = now
        record = accounting.record(frames, updates, episodes.episodes, bytes_in, bytes_out)
        accounting.write(self.metrics_file, record)
        self.tb.scalars(frames, {
            **{f"learner/{key}": record[key] for key in (
                "updates_per_s", "transitions_per_s", "bytes_in_per_s", "bytes_out_per_s",
                "samples_per_insert") if key in record},
            **{f"learner/{key}": value for key, value in last_update.items()}})
        self.progress.update(accounting.line(record, self.total_frames, episodes.success_rate)
                             + self.eval.line(), force)

    def close(self) -> None:
        self.progress.close()
        self.metrics_file.close()
        self.tb.close()
