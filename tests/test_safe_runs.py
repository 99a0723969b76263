"""Hand-started runs as safe as ``train`` (issue 27): one process per run directory, an exit
status that tells the truth about a truncated run, and a resume of a finished run that changes
nothing. Processes over 127.0.0.1 only."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiment.config import save_config
from experiment.run import free_endpoint
from learner.lock import LOCK_FILE, RunLock, RunLocked
from tests.test_split_training import short_config

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = [sys.executable, str(ROOT / "launch.py")]
BACKEND = "numpy-dqn"  # starts fast and never loads torch


def wait_for(predicate, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def snapshot(run_dir: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``run_dir`` with its size and modification time."""
    return {str(p.relative_to(run_dir)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


def learner_args(run_dir: Path, endpoint: str, config_path: Path | None = None) -> list[str]:
    where = ["--config", str(config_path)] if config_path else []
    return [*LAUNCH, "learner", *where, "--run-dir", str(run_dir), "--endpoint", endpoint,
            "--backend", BACKEND, "--no-progress"]


def game_args(run_dir: Path, endpoint: str) -> list[str]:
    # The game finds the run's keys through the run directory's config.json.
    return [*LAUNCH, "game", "--config", str(run_dir / "config.json"), "--connect", endpoint,
            "--no-progress"]


# ------------------------------------------------------------------------------- the lock
def test_a_run_directory_has_one_process_and_the_second_changes_nothing(tmp_path):
    run_dir = tmp_path / "run"
    config_path = tmp_path / "config.json"
    save_config(short_config(), config_path)
    lock = RunLock.take(run_dir)  # as a running learner holds it
    (run_dir / "config.json").write_text(config_path.read_text())
    (run_dir / "episodes.jsonl").write_text('{"the first run": 1}\n')
    before = snapshot(run_dir)
    try:
        for args in (learner_args(run_dir, free_endpoint(), config_path),
                     [*LAUNCH, "train", "--config", str(config_path), "--run-dir", str(run_dir),
                      "--backend", BACKEND, "--no-progress"],
                     [*LAUNCH, "learner", "--resume", str(run_dir), "--endpoint",
                      free_endpoint(), "--backend", BACKEND, "--no-progress"]):
            out = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
            assert out.returncode == 1, out.stdout + out.stderr
            assert out.stderr.strip().splitlines() == [
                f"error: {'learner: ' if 'learner' in args else ''}run directory {run_dir} is in "
                f"use by another process (pid {os.getpid()}): one learner or train per run "
                "directory; nothing was changed"], out.stderr
            assert snapshot(run_dir) == before
    finally:
        lock.release()
    RunLock.take(run_dir).release()  # released: free again


def test_the_kernel_releases_the_lock_of_a_killed_process(tmp_path):
    run_dir = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; sys.path.insert(0, sys.argv[1]); "
         "from learner.lock import RunLock; RunLock.take(sys.argv[2]); print('held', flush=True);"
         " time.sleep(120)", str(ROOT), str(run_dir)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunLocked, match=f"pid {holder.pid}"):
            RunLock.take(run_dir)
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=60)
        RunLock.take(run_dir).release()  # no stale lock after SIGKILL
    finally:
        holder.kill()
        holder.wait()


def test_a_lock_file_that_is_a_symlink_is_refused(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    outside = tmp_path / "precious"
    outside.write_text("keep me")
    (run_dir / LOCK_FILE).symlink_to(outside)
    with pytest.raises(RunLocked, match="symbolic link"):
        RunLock.take(run_dir)
    assert outside.read_text() == "keep me"


# ------------------------------------------------------------------------------- exit status
def test_a_truncated_hand_started_run_exits_non_zero_and_resume_completes_it(tmp_path):
    """A game that dies and never comes back: the learner finishes with fewer frames than its
    budget, says so, exits 1 and writes an incomplete summary; --resume with a new game goes on
    to the full budget; a resume of the finished run then refuses and changes nothing."""
    run_dir = tmp_path / "run"
    config_path = tmp_path / "config.json"
    save_config(short_config(**{"total_frames": 4_000, "learner.state_period": 500,
                                "learner.idle_timeout": 3.0, "learner.join_timeout": 3.0,
                                "eval.period": 0}), config_path)
    endpoint = free_endpoint()
    learner = subprocess.Popen(learner_args(run_dir, endpoint, config_path), cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    game = None
    try:
        wait_for(lambda: (run_dir / "config.json").exists() or learner.poll() is not None, 120,
                 "the learner to listen")
        game = subprocess.Popen(game_args(run_dir, endpoint), cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_for(lambda: (run_dir / "state").is_dir() and any((run_dir / "state").iterdir()),
                 300, "a first state")
        game.send_signal(signal.SIGKILL)
        game.wait(timeout=60)
        out, err = learner.communicate(timeout=300)
    finally:
        for proc in (learner, game):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    assert learner.returncode == 1, out + err
    (line,) = [line for line in err.splitlines() if line.startswith("error:")]
    assert "the run is incomplete" in line and "of its 4,000 frames" in line, err
    assert f"learner --resume {run_dir}" in line
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["complete"] is False and summary["frames"] < 4_000
    assert "of its 4,000 frames" in summary["incomplete"]

    endpoint = free_endpoint()
    resumed = subprocess.Popen([*LAUNCH, "learner", "--resume", str(run_dir), "--endpoint",
                                endpoint, "--backend", BACKEND, "--no-progress"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        game = subprocess.run(game_args(run_dir, endpoint), cwd=ROOT, capture_output=True,
                              text=True, timeout=300)
        out, err = resumed.communicate(timeout=300)
    finally:
        if resumed.poll() is None:
            resumed.kill()
            resumed.wait()
    assert game.returncode == 0, game.stdout + game.stderr
    assert resumed.returncode == 0, out + err
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["complete"] is True and summary["frames"] == 4_000

    before = snapshot(run_dir)
    again = subprocess.run([*LAUNCH, "learner", "--resume", str(run_dir), "--endpoint",
                            free_endpoint(), "--backend", BACKEND, "--no-progress"], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 1
    assert again.stderr.strip().splitlines() == [
        f"error: learner: {run_dir} holds a finished run (4,000 frames): there is nothing to "
        "resume; nothing was changed"], again.stderr
    assert snapshot(run_dir) == before
