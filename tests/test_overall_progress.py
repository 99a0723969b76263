"""The experiment's progress line over all its phases (experiment/runs/tally.py, issue 29)."""

from __future__ import annotations

import json
import time
from pathlib import Path

from experiment.design.config import config_hash, quick_profile, with_overrides
from experiment.design.plan import Run
from experiment.design.plan import DONE
from experiment.runs.tally import Overall

FRAMES = 10_000


def _run(tmp_path: Path, name: str, done: bool = False) -> Run:
    run = Run(name, with_overrides(quick_profile(), total_frames=FRAMES), tmp_path / name)
    run.run_dir.mkdir(parents=True)
    if done:
        (run.run_dir / DONE).write_text(json.dumps({"config_hash": config_hash(run.config),
                                                    "backend": run.backend}))
    return run


def test_the_count_and_the_eta_run_over_every_phase(tmp_path: Path) -> None:
    experts = [_run(tmp_path, "expert_0", done=True)]
    targets = [_run(tmp_path, f"t{k}") for k in range(3)]
    overall = Overall([("experts", experts), ("target runs", targets)])
    overall.trained.append((100.0, FRAMES))  # an earlier run: 100 s of training
    # Expert phase: nothing to run, the 3 target runs are still ahead, 2 at a time.
    line = overall.line(experts, {}, [], parallel=2)
    assert "runs 1/4 done (1 skipped, 0 failed) | experts: 1/1" in line, line
    assert "left ~02:30" in line, line  # 3 runs x 100 s / 2
    # Target phase: t0 has finished training and waits only for its evaluator.
    (targets[0].run_dir / "learner_summary.json").write_text("{}")
    running = {"t0": (targets[0], None, time.monotonic())}
    line = overall.line(targets, running, targets[1:], parallel=2)
    assert "runs 1/4 done" in line and "target runs: 0/3" in line, line
    assert "running: - | evaluating only: t0" in line, line
    assert "left ~01:40" in line, line  # t0 adds nothing: 2 runs x 100 s / 2


def test_a_completed_run_counts_and_is_timed_by_its_learners_summary(tmp_path: Path) -> None:
    runs = [_run(tmp_path, "a"), _run(tmp_path, "b")]
    overall = Overall([("runs", runs)])
    began = time.time() - 50.0
    (runs[0].run_dir / "learner_summary.json").write_text("{}")
    overall.complete(runs[0], began)  # the evaluator's wait after the summary is not counted
    (seconds, frames), = overall.trained
    assert 49.0 < seconds < 52.0 and frames == FRAMES
    line = overall.line(runs, {}, runs[1:], parallel=1)
    assert "runs 1/2 done (0 skipped, 0 failed) | running: -" in line, line
    assert "experts" not in line and "left ~00:5" in line, line  # one phase: no phase count
