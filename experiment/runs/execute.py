"""Running an experiment's runs: ``parallel`` at a time here, or as Ray tasks, never
destroying what is not an incomplete run's own."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from experiment.design.config import config_hash, save_config
from experiment.design.plan import DONE, Run
from experiment.runs.run import ROOT
from protocol.checkpoint import foreign_entries
from experiment.runs.tally import Overall, run_frames
from protocol.progress import ProgressLine

class ExperimentRefused(RuntimeError):
    """Going on would destroy something that is not this experiment's to destroy."""


def _clear(run_dir: Path) -> None:
    """An incomplete run restarts from its beginning: its old files would mix with the new.
    Only a run's own files go; anything else in the directory stops the experiment first
    (:func:`check_safe`)."""
    if run_dir.exists():
        keep = {"config.json", *foreign_entries(run_dir)}
        for entry in run_dir.iterdir():
            if entry.name not in keep:
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()


def complete_elsewise(run: Run) -> str | None:
    """Why ``run``'s directory holds a *complete* run of another config or backend (which a
    rerun would wipe), or None."""
    marker = run.run_dir / DONE
    if not marker.is_file() or run.done:
        return None
    try:
        done = json.loads(marker.read_text())
        backend = done.get("backend", run.backend)
        if backend != run.backend:
            return f"is complete with backend {backend}, not {run.backend}"
        return "is complete with another config" if done["config_hash"] != \
            config_hash(run.config) else None
    except (ValueError, KeyError, TypeError):
        return None  # an unreadable marker: an incomplete run


def check_safe(runs: list[Run]) -> None:
    """ExperimentRefused, before anything is started, if running ``runs`` would delete a file
    that no run wrote, or a run complete under another config or backend."""
    problems = []
    for run in runs:
        if run.done:
            continue
        foreign = foreign_entries(run.run_dir)
        if foreign:
            problems.append(f"{run.run_dir} holds {', '.join(foreign)}, which no run writes")
        why = complete_elsewise(run)
        if why:
            problems.append(f"{run.run_dir} {why}")
    if problems:
        shown = "; ".join(problems[:3]) + (f"; and {len(problems) - 3} more"
                                            if len(problems) > 3 else "")
        raise ExperimentRefused(f"not going on, to destroy nothing: {shown}. Use another --out, "
                                "or move those away yourself")


@dataclass(frozen=True)
class OnRay:
    """Where ``execute`` runs: on the Ray cluster ``ray`` (the connected module), each run a
    task of ``cpus`` CPUs and ``gpus`` GPUs (``--device cuda`` when it has one)."""

    ray: Any
    cpus: float = 1.0
    gpus: float = 0.0


def _start(run: Run, on_ray: OnRay | None = None):  # type: ignore[no-untyped-def]
    _clear(run.run_dir)
    run.run_dir.mkdir(parents=True, exist_ok=True)
    save_config(run.config, run.run_dir / "config.json")
    if on_ray is not None:
        from experiment.runs.cluster import start_train

        command = run.command(device="cuda" if on_ray.gpus else "cpu")[2:]  # after launch.py
        return start_train(on_ray.ray, command, run.run_dir / "train.log", on_ray.cpus,
                           on_ray.gpus)
    with (run.run_dir / "train.log").open("w") as log:  # the child keeps its own descriptor
        return subprocess.Popen(run.command(), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def execute(runs: list[Run], parallel: int, progress: ProgressLine,
            on_ray: OnRay | None = None, overall: Overall | None = None) -> list[str]:
    """Run every run not yet complete, ``parallel`` at a time (here, or as Ray tasks with
    ``on_ray``); returns the names that failed. ExperimentRefused first if that would destroy
    anything that is not an incomplete run's. ``overall``: the experiment's phases, ``runs``
    one of them, for a count and an ETA over all of them (``experiment/runs/tally.py``)."""
    check_safe(runs)
    overall = overall or Overall([("runs", runs)])
    todo = [run for run in runs if not run.done]
    running: dict[str, tuple[Run, subprocess.Popen, float]] = {}
    began: dict[str, float] = {}  # [wall s] each run's start, to time it by its learner's files
    failed: list[str] = []
    try:
        while todo or running:
            while todo and len(running) < parallel:
                run = todo.pop(0)
                running[run.name] = (run, _start(run, on_ray), time.monotonic())
                began[run.name] = time.time()
            for name, (run, proc, t0) in list(running.items()):
                if proc.poll() is not None:
                    del running[name]
                    if proc.returncode == 0 and run.done:
                        overall.complete(run, began[name])
                        # A complete run is never resumed: its learner states (two replays'
                        # worth) would only fill the disk, 31 runs over.
                        shutil.rmtree(run.run_dir / "state", ignore_errors=True)
                    else:
                        failed.append(name)
                        overall.failed += 1
                        progress.close()
                        why = getattr(proc, "error", "")  # a Ray task's own failure
                        print(f"experiment: run {name} failed (exit {proc.returncode}); "
                              f"see {run.run_dir / 'train.log'}" + (f"; {why}" if why else ""),
                              flush=True)
            progress.update(overall.line(runs, running, todo, parallel))
            time.sleep(0.5)
    except KeyboardInterrupt:
        for _, proc, _ in running.values():
            proc.terminate()
        for _, proc, _ in running.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        raise
    progress.close()
    return failed


def _projected(running: dict) -> float:  # type: ignore[type-arg]
    """[s] a run's length before any has ended, from how far the running ones have got (NaN
    until one has processed 5% of its frames): :meth:`Overall.pace` times its frames."""
    runs = [run for run, _, _ in running.values()]
    return Overall([]).pace(running) * run_frames(runs[0]) if runs else float("nan")
