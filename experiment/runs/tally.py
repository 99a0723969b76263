"""The experiment's one progress line: an overall count and an overall ETA across its phases.

An experiment runs in phases (the experts, then the target runs, ``experiment/experiment.py``),
each through ``experiment.runs.execute.execute``. A newcomer saw the count restart at each phase
("runs 0/1 done", then "runs 0/12 done", elapsed 00:00:00 again) and an ETA of 1.9 h while only
evaluators were working (issue 29). So:

* **The count** is over every phase: "runs 3/13 done", with the phase's own count beside it.
* **The ETA** is frames left times seconds per frame, over parallel slots. The frames left are
  those of the runs still training (their learner's metrics say how far they are), of the runs
  not started and of the later phases' runs (experts and target runs differ in frames). Seconds
  per frame come from the runs completed so far, earlier phases included, each timed from its
  start to its learner's summary (``learner_summary.json``, written when its training ends):
  a run whose learner has finished and that only waits for its evaluator (niced, so slow on a
  busy machine) adds nothing to the ETA, and its evaluator-only time inflates no estimate. It
  shows as "evaluating" instead. Before any run has completed, the pace is that of the running
  ones (once one has processed 5% of its frames).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from experiment.design.plan import Run

SUMMARY = "learner_summary.json"  # written by a run's learner when its training is over


def frames_done(run_dir: Path) -> int:
    """The frames a running run's learner has processed, from its metrics file's last line."""
    path = run_dir / "learner_metrics.jsonl"
    try:
        with path.open("rb") as f:
            f.seek(max(path.stat().st_size - 8192, 0))
            last = f.read().splitlines()[-1]
        return int(json.loads(last)["frames"])
    except (OSError, IndexError, ValueError, KeyError, TypeError):
        return 0


def run_frames(run: Run) -> int:
    """The frames ``run`` trains on, all games together."""
    return run.config.total_frames * run.config.learner.games


def training_over(run: Run) -> bool:
    """Whether ``run``'s learner has finished (its evaluator may still be catching up)."""
    return (run.run_dir / SUMMARY).is_file()


def clock(seconds: float) -> str:
    """``seconds`` as M:SS under an hour, else as hours ("?" for NaN)."""
    if np.isnan(seconds):
        return "?"
    return time.strftime("%M:%S", time.gmtime(seconds)) if seconds < 3600 else \
        f"{seconds / 3600:.1f} h"


@dataclass
class Overall:
    """Every phase of an experiment, in order (a name and its runs); what the phases run so far
    have learnt of the pace: (training seconds, frames) of each run completed; and the counts."""

    phases: list[tuple[str, list[Run]]]
    started: float = field(default_factory=time.monotonic)
    trained: list[tuple[float, int]] = field(default_factory=list)
    completed: int = 0  # runs completed by this process
    failed: int = 0

    def __post_init__(self) -> None:
        # Which runs were complete before this process started (read once: each is a config hash).
        self.skipped = {run.name for _, phase in self.phases for run in phase if run.done}

    def complete(self, run: Run, began: float) -> None:
        """``run``, started at wall time ``began``, is complete: its training time is kept."""
        self.completed += 1
        try:
            seconds = (run.run_dir / SUMMARY).stat().st_mtime - began
        except OSError:
            return
        if seconds > 0:
            self.trained.append((seconds, run_frames(run)))

    def pace(self, running: dict[str, Any]) -> float:
        """[s per frame] of one run, from the completed ones (else the running ones; NaN)."""
        if self.trained:
            return sum(s for s, _ in self.trained) / sum(f for _, f in self.trained)
        guesses = []
        for run, _, t0 in running.values():
            frames = frames_done(run.run_dir)
            if run_frames(run) and frames >= 0.05 * run_frames(run):
                guesses.append((time.monotonic() - t0) / frames)
        return float(np.median(guesses)) if guesses else float("nan")

    def line(self, runs: list[Run], running: dict[str, Any], todo: list[Run],
             parallel: int) -> str:
        """The progress line while phase ``runs`` goes on: ``running`` (name -> (run, process,
        monotonic start)) and ``todo``, not started."""
        index = next(i for i, (_, phase) in enumerate(self.phases) if phase is runs)
        later = [r for _, phase in self.phases[index + 1:] for r in phase
                 if r.name not in self.skipped]
        total = sum(len(phase) for _, phase in self.phases)
        here = len(runs) - len(todo) - len(running)  # complete, skipped or failed
        training = {n: r for n, (r, _, _) in running.items() if not training_over(r)}
        evaluating = [n for n in running if n not in training]
        left_frames = sum(max(run_frames(r) - frames_done(r.run_dir), 0)
                          for r in training.values()) + sum(run_frames(r) for r in todo + later)
        left = left_frames * self.pace(running) / parallel
        phase = f" | {self.phases[index][0]}: {here}/{len(runs)}" if len(self.phases) > 1 else ""
        elapsed = time.strftime('%H:%M:%S', time.gmtime(time.monotonic() - self.started))
        return (f"experiment | runs {len(self.skipped) + self.completed}/{total} done "
                f"({len(self.skipped)} skipped, {self.failed} failed){phase} | running: "
                f"{', '.join(training) or '-'}"
                + (f" | evaluating only: {', '.join(evaluating)}" if evaluating else "")
                + f" | elapsed {elapsed} | left ~{clock(left)}")
