"""Issue 17, finding 8: a full disk at a state write and a read-only directory are one-line
errors, and the durable state stays usable. A small tmpfs stands for the disk (mounting needs
root; without it these tests are skipped, saying so)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from experiment.design.config import quick_profile, save_config, with_overrides

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = [sys.executable, str(ROOT / "launch.py")]


def _mount(where: Path, options: str) -> Iterator[Path]:
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                          capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    yield from _mount(tmp_path / "disk", "size=4m")


@pytest.fixture
def read_only(tmp_path: Path) -> Iterator[Path]:
    yield from _mount(tmp_path / "ro", "ro,size=1m")


def _config(tmp_path: Path) -> Path:
    path = tmp_path / "config.json"
    # A state is ~2.65 MB (replay 2,000 frames, weights, Adam): the first fits 4 MB, the second not.
    save_config(with_overrides(quick_profile(), **{
        "total_frames": 1_500, "learner.learning_starts": 300, "acting.weight_period": 100,
        "acting.weight_lag": 100, "learner.credit_window": 400, "learner.state_period": 500,
        "learner.replay_capacity": 2_000, "eval.period": 0, "eval.final_episodes": 0}), path)
    return path


def test_a_full_disk_at_a_state_write_is_one_line_and_keeps_the_last_state(
        tmp_path: Path, small_disk: Path) -> None:
    from learner.state import list_states, load_state

    run_dir = small_disk / "run"
    done = subprocess.run([*LAUNCH, "train", "--config", str(_config(tmp_path)), "--run-dir",
                           str(run_dir), "--backend", "numpy-dqn", "--no-progress"], cwd=ROOT,
                          capture_output=True, text=True, timeout=240)
    said = done.stdout + done.stderr
    assert done.returncode == 1 and "Traceback" not in said, said[-3000:]
    (line,) = [line for line in said.splitlines() if "no space left" in line]
    assert "learner state: could not write" in line and "free some there" in line
    assert "state-000000000500.safetensors, is intact" in line
    states = list_states(run_dir)
    assert [p.name for p in states] == ["state-000000000500.safetensors"]
    load_state(states[0])  # intact: its digest checks out
    assert not list((run_dir / "state").glob(".*tmp*"))  # no half-written file left behind


@pytest.mark.parametrize("command", [
    ["learner", "--run-dir", "{ro}/run", "--backend", "numpy-dqn", "--no-progress"],
    ["train", "--run-dir", "{ro}/run", "--backend", "numpy-dqn", "--no-progress"],
    ["keys", "--out", "{ro}/keys", "--name", "learner"],
], ids=["learner", "train", "keys"])
def test_a_read_only_directory_is_refused_in_one_line_before_anything_starts(
        read_only: Path, command: list[str]) -> None:
    args = [a.replace("{ro}", str(read_only)) for a in command]
    done = subprocess.run([*LAUNCH, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    said = done.stdout + done.stderr
    assert done.returncode == 1 and "Traceback" not in said, said[-2000:]
    errors = [line for line in said.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and ("cannot be written" in errors[0] or "read-only" in errors[0])
    assert "listening" not in said  # refused before the learner bound its socket


def test_too_many_open_files_at_a_state_write_is_one_line_and_keeps_the_last_state(
        tmp_path: Path) -> None:
    # In a child: its file limit lowered and used up, as 337 connections held by a stranger did.
    code = f"""
import resource, sys
import numpy as np
sys.path.insert(0, {str(ROOT)!r})
from learner.state import list_states, load_state, save_state
from protocol.checkpoint import DiskFault
run = {str(tmp_path / "run")!r}
save_state(run, 100, {{"a": np.zeros(10, np.float32)}}, {{"frames": 100}})
resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))
held = []
try:
    while True:
        held.append(open("/dev/null"))
except OSError:
    pass
try:
    save_state(run, 200, {{"a": np.ones(10, np.float32)}}, {{"frames": 200}})
except DiskFault as exc:
    print("FAULT", exc)
for f in held:
    f.close()
print("STATES", [p.name for p in list_states(run)])
load_state(list_states(run)[-1])
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "FAULT learner state: could not write" in done.stdout
    assert "too many open files in this process" in done.stdout
    assert "the states already on disk are untouched" in done.stdout
    assert "STATES ['state-000000000100.safetensors']" in done.stdout
