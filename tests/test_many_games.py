"""Many games, one learner: deterministic interleaving, late joins, a game that dies."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from experiment.design.config import save_config
from experiment.runs.run import free_endpoint, game_seed, train
from protocol.checkpoint import load_weights
from tests.test_split_training import ROOT, short_config

LAUNCH = [sys.executable, str(ROOT / "launch.py")]


def _episodes(run_dir: Path) -> list[tuple]:
    return [(e["game"], e["return"], e["length"]) for e in
            map(json.loads, (run_dir / "episodes.jsonl").open())]


def _weights(run_dir: Path) -> bytes:
    _, params, _ = load_weights(run_dir / "checkpoints" / "final.safetensors")
    return b"".join(a.tobytes() for a in params.values())


def test_two_games_are_deterministic_and_keep_the_update_ratio(tmp_path):
    config = short_config(**{"learner.games": 2, "total_frames": 1_000})
    a = train(config, tmp_path / "a", device="cpu", progress=False, evaluate_after=False)
    train(config, tmp_path / "b", device="cpu", progress=False, evaluate_after=False)
    assert a["frames"] == 2_000 and a["games"] == 2
    assert a["updates"] == len(range(500, 2_001, 2))  # the ratio is over both games' frames
    episodes = _episodes(tmp_path / "a")
    assert {g for g, _, _ in episodes} == {"game-0", "game-1"}
    assert _episodes(tmp_path / "b") == episodes
    assert _weights(tmp_path / "b") == _weights(tmp_path / "a")
    assert game_seed(0, 1) != game_seed(0, 0) == 0
    metrics = [json.loads(line) for line in (tmp_path / "a" / "learner_metrics.jsonl").open()]
    last = metrics[-1]
    assert set(last["games"]) == {"game-0", "game-1"}
    assert last["samples_per_insert"] == round(a["updates"] * 32 / 2_000, 3)
    assert all(g["weight_lag"] >= 0 and g["blocked_seconds"] >= 0 for g in last["games"].values())


def test_three_deterministic_games_end_cleanly(tmp_path):
    # Two games that said Bye wait for the third's last round: each must be acked and ended once.
    config = short_config(**{"learner.games": 3, "total_frames": 600,
                             "learner.learning_starts": 300})
    summary = train(config, tmp_path / "three", device="cpu", progress=False,
                    evaluate_after=False)
    assert summary["frames"] == 1_800 and summary["games"] == 3


def _learner(config_path: Path, run_dir: Path, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([*LAUNCH, "learner", "--config", str(config_path), "--run-dir",
                             str(run_dir), "--endpoint", endpoint, "--device", "cpu",
                             "--no-progress"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _game(config_path: Path, endpoint: str, index: int) -> subprocess.Popen:
    # The run's keys are in the learner's run directory, RUN (beside the config file).
    return subprocess.Popen([*LAUNCH, "game", "--config", str(config_path), "--connect", endpoint,
                             "--index", str(index), "--no-progress", "--run-dir",
                             str(config_path.parent / "run")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_async_a_late_game_joins_and_a_dead_game_is_dropped(tmp_path):
    config = short_config(**{"learner.games": 3, "acting.mode": "async", "total_frames": 4_000,
                             "learner.idle_timeout": 30.0, "learner.join_timeout": 10.0})
    # The dead game is found by the learner's probe ("its connection is gone"), not by its
    # silence: a long idle_timeout (the games wait twice that) keeps a loaded machine's pauses
    # from ending a live game.
    path = tmp_path / "c.json"
    save_config(config, path)
    endpoint = free_endpoint()
    learner = _learner(path, tmp_path / "run", endpoint)
    first = _game(path, endpoint, 0)
    doomed = _game(path, endpoint, 1)
    metrics = tmp_path / "run" / "learner_metrics.jsonl"
    for _ in range(600):  # until game-1 has streamed some frames
        time.sleep(0.1)
        lines = metrics.read_text().splitlines() if metrics.exists() else []
        if lines and json.loads(lines[-1])["games"].get("game-1", {}).get("frames", 0) > 500:
            break
    os.kill(doomed.pid, signal.SIGKILL)  # dies mid-episode, without a Bye
    late = _game(path, endpoint, 2)  # joins while the first is running
    assert first.wait(120) == 0 and late.wait(120) == 0
    out, _ = learner.communicate(timeout=120)
    # The dead game never came back: the run has less than its budget, and says so (exit 1).
    assert learner.returncode == 1 and "error: learner: the run is incomplete" in out, out
    assert "game game-1: its connection is gone: treated as dead" in out  # at once, by a probe
    summary = json.loads((tmp_path / "run" / "learner_summary.json").read_text())
    assert summary["complete"] is False and "of its 12,000 frames" in summary["incomplete"]
    games = {g for g, _, _ in _episodes(tmp_path / "run")}
    assert games == {"game-0", "game-1", "game-2"} and summary["games"] == 3
    assert 8_000 < summary["frames"] < 12_000  # two full games and part of the dead one
