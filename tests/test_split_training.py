"""Processes: a real learner and a real game over loopback TCP, asserting counts and values."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiment.design.config import config_hash, quick_profile, save_config, with_overrides
from experiment.runs.run import free_endpoint, train
from protocol.checkpoint import load_weights
from learner.metrics import read_episodes

ROOT = Path(__file__).resolve().parents[1]

SHORT = {"total_frames": 3_000, "learner.learning_starts": 500, "acting.weight_period": 250,
         "acting.weight_lag": 250, "acting.send_batch": 50, "eval.final_episodes": 5,
         "learner.credit_window": 400}


def short_config(**more):
    return with_overrides(quick_profile(), **{**SHORT, **more})


def params_bytes(path: Path) -> bytes:
    _, params, _ = load_weights(path)
    return b"".join(a.tobytes() for a in params.values())


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "a"
    summary = train(short_config(), run_dir, device="cpu", progress=False)
    return run_dir, summary


def test_train_writes_a_complete_run_directory(first_run):
    run_dir, summary = first_run
    config = short_config()
    assert json.loads((run_dir / "config.json").read_text())["config_hash"] == config_hash(config)
    assert summary["frames"] == 3_000
    # A fixed update ratio: one update every 2nd frame from the 500th on, whatever the speeds.
    assert config.learner.train_period == 2
    assert summary["updates"] == len(range(500, 3_001, 2))
    episodes = read_episodes(run_dir / "episodes.jsonl")
    assert len(episodes) == summary["episodes"] > 10
    assert [e["episode"] for e in episodes] == list(range(len(episodes)))
    assert all(e["outcome"] in ("goal", "collision", "timeout") for e in episodes)
    frames = [e["frames"] for e in episodes]
    assert frames == sorted(frames) and frames[-1] <= 3_000
    assert sum(e["length"] for e in episodes) == frames[-1]
    for e in episodes:  # the return is rebuilt exactly from the game's rewards
        bonus = {"goal": 200, "collision": -900, "timeout": -1}[e["outcome"]]
        assert e["return"] == pytest.approx(-(e["length"] - 1) + bonus)
        assert sum(e["branches"].values()) == e["length"]
    assert episodes[0]["epsilon"] > episodes[-1]["epsilon"]
    arch, params, meta = load_weights(run_dir / "checkpoints" / "final.safetensors")
    assert arch.name == "dueling_mlp" and meta["version"] == "3000"
    assert summary["eval"]["episodes"] == 5


def test_same_seed_gives_bit_identical_runs_also_when_started_by_hand(first_run, tmp_path):
    run_dir, _ = first_run
    again = tmp_path / "b"
    train(short_config(), again, device="cpu", progress=False, evaluate_after=False)
    by_hand = tmp_path / "c"
    config = short_config()
    config_path = tmp_path / "config.json"
    save_config(config, config_path)
    endpoint = free_endpoint()
    launch = [sys.executable, str(ROOT / "launch.py")]
    learner = subprocess.Popen([*launch, "learner", "--config", str(config_path), "--run-dir",
                                str(by_hand), "--endpoint", endpoint, "--device", "cpu",
                                "--no-progress"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    game = subprocess.run([*launch, "game", "--config", str(config_path), "--connect", endpoint,
                           "--no-progress", "--run-dir", str(by_hand)], cwd=ROOT, timeout=300)
    _, said = learner.communicate(timeout=60)
    assert game.returncode == 0 and learner.returncode == 0
    # the learner ends by naming its network
    assert said.strip().splitlines()[-1].endswith(
        f"network: {by_hand / 'checkpoints' / 'final.safetensors'}"), said

    def episode_returns(d):
        return [(e["return"], e["length"], e["outcome"]) for e in read_episodes(d / "episodes.jsonl")]

    reference = episode_returns(run_dir)
    assert episode_returns(again) == reference and episode_returns(by_hand) == reference
    final = params_bytes(run_dir / "checkpoints" / "final.safetensors")
    assert params_bytes(again / "checkpoints" / "final.safetensors") == final
    assert params_bytes(by_hand / "checkpoints" / "final.safetensors") == final


def test_a_different_seed_gives_a_different_run(first_run, tmp_path):
    run_dir, _ = first_run
    other = tmp_path / "d"
    train(short_config(seed=1, total_frames=1_000), other, device="cpu", progress=False,
          evaluate_after=False)
    mine = [e["return"] for e in read_episodes(run_dir / "episodes.jsonl")][:10]
    theirs = [e["return"] for e in read_episodes(other / "episodes.jsonl")][:10]
    assert mine != theirs


def test_config_mismatch_is_a_clear_error_on_both_sides(tmp_path):
    endpoint = free_endpoint()
    launch = [sys.executable, str(ROOT / "launch.py")]
    learner = subprocess.Popen([*launch, "learner", "--seed", "1", "--run-dir", str(tmp_path / "x"),
                                "--endpoint", endpoint, "--device", "cpu", "--no-progress"],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(0.5)
    game = subprocess.run([*launch, "game", "--seed", "2", "--connect", endpoint, "--no-progress",
                           "--run-dir", str(tmp_path / "x")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert game.returncode != 0 and "config hash differs" in game.stderr
    # The learner answered and goes on (a stranger's Hello must not end a run), waiting for a
    # game that fits; stopped, it says what it refused.
    time.sleep(0.5)
    assert learner.poll() is None
    learner.send_signal(signal.SIGINT)
    learner_out, _ = learner.communicate(timeout=60)
    assert "config hash differs" in learner_out


def test_a_game_without_a_learner_times_out_clearly():
    from game.client import GameClient

    config = short_config()
    client = GameClient(config.env, config.acting, seed=0, config_hash="x",
                        endpoint=free_endpoint(), handshake_timeout=0.5, progress=False)
    from protocol.transport import PeerTimeout

    started = time.monotonic()
    with pytest.raises(PeerTimeout, match="welcome"):
        client.run(100)
    assert time.monotonic() - started < 5


def test_a_game_waiting_for_its_learner_says_so(monkeypatch, capsys):
    import game.uplink
    from game.client import GameClient
    from protocol.transport import PeerTimeout

    monkeypatch.setattr(game.uplink, "WAIT_NOTICE", 0.3)
    config = short_config()
    endpoint = free_endpoint()
    client = GameClient(config.env, config.acting, seed=0, config_hash="x", endpoint=endpoint,
                        handshake_timeout=1.6, progress=False)
    with pytest.raises(PeerTimeout, match="welcome"):
        client.run(100)
    waiting = [line for line in capsys.readouterr().err.splitlines() if "waiting" in line]
    assert len(waiting) >= 2
    assert waiting[0].startswith(f"game game-0: waiting for the learner at {endpoint} (0 of 1.6 s)")


def test_a_learner_waiting_for_its_games_says_so(tmp_path):
    config = with_overrides(short_config(), **{"learner.join_timeout": 3.0})
    save_config(config, tmp_path / "c.json")
    endpoint = free_endpoint()
    # launch.py's learner command, with the learner's notice every 1 s rather than every 15 s
    # (learner.server.WAIT_NOTICE), as the game's test above shortens the game's.
    launch = ("import sys, learner.server; learner.server.WAIT_NOTICE = 1.0; from launch import cli;"
              "cli(sys.argv[1:], prog_name='launch.py')")
    out = subprocess.run([sys.executable, "-c", launch, "learner", "--config",
                          str(tmp_path / "c.json"), "--run-dir", str(tmp_path / "run"),
                          "--endpoint", endpoint, "--backend", "numpy-dqn", "--no-progress"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1
    assert f"learner: waiting for a game on {endpoint} (1 of 3 s)" in out.stderr
    assert f"learner: waiting for a game on {endpoint} (2 of 3 s)" in out.stderr
    assert f"no game connected for 3 s on {endpoint}" in out.stderr


def test_train_reports_a_dead_child_and_leaves_no_orphan(tmp_path):
    # The game is killed from outside in mid-run: train must say so and stop the learner.
    config = short_config(total_frames=200_000)
    run_dir = tmp_path / "dead"
    script = (f"import sys; sys.path.insert(0, {str(ROOT)!r});"
              "from experiment.runs.run import train, RunFailed;"
              "from experiment.design.config import load_config;"
              f"c = load_config({str(tmp_path / 'c.json')!r});"
              f"train(c, __import__('pathlib').Path({str(run_dir)!r}), device='cpu', progress=False)")
    save_config(config, tmp_path / "c.json")
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    children = _wait_for_children(parent.pid, 3)  # the learner, the game and the evaluator
    time.sleep(2.0)
    game_pid = next(pid for pid in children if b" game " in Path(f"/proc/{pid}/cmdline")
                    .read_bytes().replace(b"\0", b" "))
    os.kill(game_pid, 9)
    out, _ = parent.communicate(timeout=60)
    assert parent.returncode != 0
    assert "game process exited with code -9" in out
    time.sleep(0.5)
    assert all(not Path(f"/proc/{pid}").exists() or _is_zombie(pid) for pid in children)


def _wait_for_children(pid: int, count: int, seconds: float = 20.0) -> list[int]:
    """The child pids of ``pid`` once there are ``count`` of them (asserts they come)."""
    children: list[int] = []
    for _ in range(int(seconds / 0.2)):
        time.sleep(0.2)
        children = _children(pid)
        if len(children) == count:
            break
    assert len(children) == count
    return children


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def _is_zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


@pytest.mark.parametrize("network, conv1", [("auto", (16, 4, 8, 8)),  # the paper's network
                                            ("nature_dueling_cnn", (32, 4, 8, 8))])
def test_pixels_run_end_to_end_on_the_cpu(tmp_path, network, conv1):
    config = short_config(**{"env.obs": "pixels", "total_frames": 400,
                             "learner.learning_starts": 200, "learner.train_period": 4,
                             "acting.weight_period": 100, "acting.weight_lag": 100,
                             "eval.final_episodes": 1, "learner.dqn.network": network,
                             # The end of the run is an evaluation point too (the evaluator's):
                             # one greedy episode, not the quick profile's 50, one at a time
                             # through the CNN; the test reads the final evaluation's.
                             "eval.episodes": 1})
    summary = train(config, tmp_path / "px", device="cpu", progress=False)
    assert summary["frames"] == 400 and summary["updates"] == len(range(200, 401, 4))
    arch, params, _ = load_weights(tmp_path / "px" / "checkpoints" / "final.safetensors")
    assert arch.name == {"auto": "mnih2013_dueling_cnn"}.get(network, network)
    assert params["conv1.weight"].shape == conv1
    assert np.isfinite(summary["eval"]["mean_return"])
    # The evaluator played the pixels network at the run's end, with the learner's update count.
    points = [json.loads(line) for line in (tmp_path / "px" / "eval.jsonl").open()]
    assert [(p["frame"], p["updates"], p["episodes"]) for p in points] == [
        (400, summary["updates"], 1)]


def test_async_mode_trains_end_to_end(tmp_path):
    config = short_config(**{"acting.mode": "async", "total_frames": 1_500})
    summary = train(config, tmp_path / "async", device="cpu", progress=False, evaluate_after=False)
    # The update ratio holds in async mode too; only the acting weights' versions float.
    assert summary["frames"] == 1_500 and summary["updates"] == len(range(500, 1_501, 2))


def test_ctrl_c_stops_both_processes_with_a_readable_message(tmp_path):
    import signal

    config = short_config(total_frames=500_000)
    save_config(config, tmp_path / "c.json")
    parent = subprocess.Popen([sys.executable, str(ROOT / "launch.py"), "train", "--config",
                               str(tmp_path / "c.json"), "--run-dir", str(tmp_path / "int"),
                               "--device", "cpu", "--no-progress"], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              start_new_session=True)
    children = _wait_for_children(parent.pid, 3)  # with the evaluator
    # Not a fixed sleep: the game and the learner are past their imports once an episode is in.
    episodes = tmp_path / "int" / "episodes.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (episodes.exists() and episodes.stat().st_size):
        time.sleep(0.1)
    time.sleep(1.0)  # and the evaluator, started with them, past its own
    os.killpg(parent.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole group
    out, _ = parent.communicate(timeout=60)
    assert parent.returncode == 1
    assert "interrupted" in out and "Traceback" not in out, out
    time.sleep(0.5)
    assert all(not Path(f"/proc/{pid}").exists() or _is_zombie(pid) for pid in children)


def test_a_credit_window_smaller_than_a_message_is_refused():
    with pytest.raises(ValueError, match="credit_window"):
        short_config(**{"learner.credit_window": 10})
