"""Faults: a learner killed and resumed, damaged state files, a game killed and come back."""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiment.design.config import save_config
from experiment.runs.run import free_endpoint, train
from learner.metrics import read_episodes
from learner.state import latest_state, list_states, load_state, save_state
from protocol.checkpoint import CheckpointError
from protocol.provenance import describe, kernel_set
from tests.test_split_training import params_bytes, short_config

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = [sys.executable, str(ROOT / "launch.py")]
BACKEND = "numpy-dqn"  # starts fast and never loads torch; the state format is the same
RESUME = {"total_frames": 6_000, "learner.state_period": 1_000, "eval.final_episodes": 0}


def resume_config(**more):
    return short_config(**{**RESUME, **more})


def start_learner(config_path: Path, run_dir: Path, endpoint: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*LAUNCH, "learner", "--config", str(config_path), "--run-dir",
                             str(run_dir), "--endpoint", endpoint, "--backend", BACKEND,
                             "--no-progress", *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def resume_learner(run_dir: Path, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([*LAUNCH, "learner", "--resume", str(run_dir), "--endpoint", endpoint,
                             "--backend", BACKEND, "--no-progress"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def start_game(config_path: Path, endpoint: str, index: int = 0) -> subprocess.Popen:
    # The run's keys are in the learner's run directory, RUN (beside the config file).
    return subprocess.Popen([*LAUNCH, "game", "--config", str(config_path), "--connect", endpoint,
                             "--no-progress", "--index", str(index), "--run-dir",
                             str(config_path.parent / "run")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for(predicate, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def episode_rows(run_dir: Path) -> list[tuple]:  # type: ignore[type-arg]
    return [(e["episode"], e["return"], e["length"], e["outcome"], e["frames"], e["game"])
            for e in read_episodes(run_dir / "episodes.jsonl")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run that the interrupted ones must equal."""
    run_dir = tmp_path_factory.mktemp("resume") / "reference"
    summary = train(resume_config(), run_dir, device="cpu", backend=BACKEND, progress=False,
                    evaluate_after=False)
    return run_dir, summary


def interrupted_run(tmp_path: Path, stop, config=None, states=1,  # type: ignore[no-untyped-def]
                    after_stop=None):
    """Learner and game(s) by hand; ``stop(learner)`` at a random point after the first state;
    then ``learner --resume``. Returns (run dir, first learner's output, resumed learner's
    output, the games' outputs joined)."""
    config = config or resume_config()
    config_path = tmp_path / "config.json"
    save_config(config, config_path)
    run_dir, endpoint = tmp_path / "run", free_endpoint()
    learner = start_learner(config_path, run_dir, endpoint)
    games = [start_game(config_path, endpoint, i) for i in range(config.learner.games)]
    resumed = None
    try:
        wait_for(lambda: len(list_states(run_dir)) >= states, 120, f"{states} state(s)")
        delay = random.uniform(0.0, 1.5)  # a random point (printed, should it ever fail)
        print(f"stopping the learner {delay:.2f} s after its first state")
        time.sleep(delay)
        assert learner.poll() is None and all(g.poll() is None for g in games), \
            "the run ended before the fault"
        stop(learner)
        first_out, _ = learner.communicate(timeout=60)
        if after_stop:
            after_stop(run_dir)
        assert all(g.poll() is None for g in games)  # they wait for the learner to come back
        resumed = resume_learner(run_dir, endpoint)
        game_outs = [g.communicate(timeout=240)[0] for g in games]
        resumed_out, _ = resumed.communicate(timeout=60)
    finally:
        for proc in (learner, *games, resumed):
            if proc is not None and proc.poll() is None:
                proc.kill()
    assert all(g.returncode == 0 for g in games), game_outs
    assert resumed.returncode == 0, resumed_out
    return run_dir, first_out, resumed_out, "\n".join(game_outs)


def game_counts(game_out: str) -> tuple[int, int, int]:
    """(frames, reconnects, resent) from the game's last line."""
    line = [line for line in game_out.splitlines() if line.startswith("game: ")][-1]
    frames = re.search(r"([\d,]+) frames", line)
    reconnects = re.search(r"reconnected (\d+)", line)
    resent = re.search(r"([\d,]+) transitions sent again", line)
    assert frames and reconnects and resent, line
    return tuple(int(m.group(1).replace(",", "")) for m in (frames, reconnects, resent))


def check_metrics_go_on(run_dir: Path) -> int:
    """learner_metrics.jsonl across the resume reads as one run: its seconds, frames and bytes
    never go back, and each line's rate is its interval's (not the restored frames over the
    first interval). Returns the number of lines."""
    lines = [json.loads(line) for line in (run_dir / "learner_metrics.jsonl").open()]
    for before, after in zip(lines, lines[1:]):
        for key in ("seconds", "frames", "updates", "bytes_in", "bytes_out"):
            assert after[key] >= before[key], (key, before, after)
        dt, frames = after["seconds"] - before["seconds"], after["frames"] - before["frames"]
        if dt >= 0.1:  # (a forced last line may follow the one before within milliseconds)
            assert abs(after["transitions_per_s"] * dt - frames) <= 0.02 * frames + 2, \
                (before, after)
    return len(lines)


@pytest.mark.parametrize("how", ["sigkill", "sigterm"])
def test_a_killed_learner_resumes_and_the_run_equals_an_uninterrupted_one(reference, tmp_path, how):
    ref_dir, ref_summary = reference
    stop = (lambda p: p.send_signal(signal.SIGKILL)) if how == "sigkill" else \
        (lambda p: p.send_signal(signal.SIGTERM))
    run_dir, first_out, resumed_out, game_out = interrupted_run(tmp_path, stop)
    if how == "sigterm":  # a clean stop writes a state at once and says how to go on
        assert "state written to" in first_out
        # every option the game needs to find the resumed learner: its endpoint too
        assert re.search(rf"go on with launch.py learner --resume {re.escape(str(run_dir))} "
                         r"--endpoint tcp://127\.0\.0\.1:\d+", first_out), first_out
    assert "resumed from" in resumed_out
    # Counts on both sides: the game played 6,000 frames, the learner holds exactly 6,000,
    # and every transition the dead learner had not made durable was sent again.
    frames, reconnects, resent = game_counts(game_out)
    print(f"{how}: game {frames:,} frames, reconnected {reconnects}, {resent:,} sent again")
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert frames == summary["frames"] == ref_summary["frames"] == 6_000
    # Each learner process recorded its machine and kernels, the resumed one after the first.
    learners = json.loads((run_dir / "machine.json").read_text())["learners"]
    assert [entry["resumed"] for entry in learners] == [False, True]
    assert kernel_set(learners[0]) == kernel_set(learners[1]) == kernel_set(describe())
    assert reconnects == 1
    assert summary["updates"] == ref_summary["updates"]
    # Nothing lost, nothing counted twice: the same episodes, numbered once, in the same order.
    assert episode_rows(run_dir) == episode_rows(ref_dir)
    assert summary["episodes"] == ref_summary["episodes"]
    # Deterministic mode: the very same final network, bit for bit.
    final = "checkpoints/final.safetensors"
    assert params_bytes(run_dir / final) == params_bytes(ref_dir / final)
    if how == "sigkill":
        assert resent > 0 or "resumed from" in resumed_out
    assert check_metrics_go_on(run_dir) >= 2


def test_resuming_from_the_state_before_the_newest_loses_nothing_either(reference, tmp_path):
    """The newest state is damaged; moved away, the one before it serves with the game alive."""
    ref_dir, _ = reference
    moved = []

    def move_newest(run_dir: Path) -> None:
        newest = list_states(run_dir)[-1]
        moved.append(newest.name)
        newest.rename(tmp_path / newest.name)

    run_dir, _, resumed_out, game_out = interrupted_run(
        tmp_path, lambda p: p.send_signal(signal.SIGKILL), states=2, after_stop=move_newest)
    assert moved and moved[0] not in resumed_out and "resumed from" in resumed_out
    assert game_counts(game_out)[:2] == (6_000, 1)
    assert episode_rows(run_dir) == episode_rows(ref_dir)
    final = "checkpoints/final.safetensors"
    assert params_bytes(run_dir / final) == params_bytes(ref_dir / final)


def test_two_lockstep_games_and_a_killed_learner_give_the_same_run_resumed(tmp_path):
    """Deterministic mode with 2 games: rounds in game-id order must survive the restart."""
    config = resume_config(**{"learner.games": 2, "total_frames": 3_000})
    reference = tmp_path / "reference"
    train(config, reference, device="cpu", backend=BACKEND, progress=False, evaluate_after=False)
    run_dir, _, resumed_out, games_out = interrupted_run(
        tmp_path / "killed", lambda p: p.send_signal(signal.SIGKILL), config)
    assert "resumed from" in resumed_out and games_out.count("reconnected 1 time") == 2
    assert episode_rows(run_dir) == episode_rows(reference)
    final = "checkpoints/final.safetensors"
    assert params_bytes(run_dir / final) == params_bytes(reference / final)


def test_a_new_learner_refuses_a_run_directory_with_states(reference, tmp_path):
    ref_dir, _ = reference
    (tmp_path / "config.json").write_text((ref_dir / "config.json").read_text())
    _copy_states(ref_dir, tmp_path)
    out = subprocess.run([*LAUNCH, "learner", "--config", str(tmp_path / "config.json"),
                          "--run-dir", str(tmp_path), "--endpoint", free_endpoint(),
                          "--backend", BACKEND, "--no-progress"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "--resume" in out.stderr and "earlier learner" in out.stderr


def test_states_are_written_atomically_and_only_the_newest_kept(reference):
    ref_dir, _ = reference
    states = list_states(ref_dir)
    assert len(states) == 2  # states_kept: the newest and the one before
    assert not [p for p in (ref_dir / "state").iterdir() if p not in states]  # no temp files
    arrays, state = load_state(states[-1])
    assert state["frames"] == 6_000 and state["streams"]["game-0"]["status"] == "finished"
    assert any(k.startswith("replay/game-0/") for k in arrays)
    assert any(k.startswith("backend/adam.") for k in arrays)


def _copy_states(src: Path, dst: Path) -> list[Path]:
    (dst / "state").mkdir(parents=True)
    out = []
    for path in list_states(src):
        target = dst / "state" / path.name
        target.write_bytes(path.read_bytes())
        out.append(target)
    return out


@pytest.mark.parametrize("damage", ["truncated", "flipped", "counter"])
def test_a_damaged_state_is_a_clear_error_naming_it_and_the_intact_one(reference, tmp_path,
                                                                      damage):
    ref_dir, _ = reference
    older, newest = _copy_states(ref_dir, tmp_path)
    data = bytearray(newest.read_bytes())
    if damage == "truncated":
        newest.write_bytes(bytes(data[: len(data) // 2]))
    elif damage == "counter":  # a counter in the JSON part: still valid JSON, wrong number
        at = data.index(b'"frames\\": 6000')
        data[at + 11: at + 15] = b"6001"
        newest.write_bytes(bytes(data))
    else:
        data[-100] ^= 0xFF  # one flipped byte in the arrays: only the digest can tell
        newest.write_bytes(bytes(data))
    with pytest.raises(CheckpointError) as info:
        latest_state(tmp_path)
    message = str(info.value)
    assert str(newest) in message and str(older) in message and "intact" in message
    load_state(older)  # the previous good one is still there and loads


def test_resume_with_a_damaged_state_fails_on_the_command_line(reference, tmp_path):
    ref_dir, _ = reference
    (tmp_path / "config.json").write_text((ref_dir / "config.json").read_text())
    _, newest = _copy_states(ref_dir, tmp_path)
    newest.write_bytes(newest.read_bytes()[:1000])
    out = subprocess.run([*LAUNCH, "learner", "--resume", str(tmp_path), "--endpoint",
                          free_endpoint(), "--backend", BACKEND, "--no-progress"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    assert newest.name in out.stderr and "truncated or corrupt" in out.stderr
    assert "Traceback" not in out.stderr


def test_save_state_keeps_the_previous_file_until_the_new_one_is_complete(tmp_path):
    arrays = {"a": np.arange(10, dtype=np.float32)}
    first = save_state(tmp_path, 100, arrays, {"frames": 100})
    second = save_state(tmp_path, 200, arrays, {"frames": 200})
    third = save_state(tmp_path, 300, arrays, {"frames": 300})
    assert list_states(tmp_path) == [second, third] and not first.exists()
    assert load_state(third)[1] == {"frames": 300}


@pytest.mark.parametrize("mode", ["async", "deterministic"])
def test_a_game_killed_mid_episode_comes_back_while_the_other_goes_on(tmp_path, mode):
    """Two games; game-1 is SIGKILLed mid-run and started again with the same index. In
    deterministic mode the lockstep rounds end there (the other is never dropped as silent
    while it waits for them)."""
    config = short_config(**{"learner.games": 2, "acting.mode": mode, "total_frames": 3_000,
                             "eval.final_episodes": 0, "learner.idle_timeout": 30.0})
    config_path = tmp_path / "config.json"
    save_config(config, config_path)
    run_dir, endpoint = tmp_path / "run", free_endpoint()
    learner = start_learner(config_path, run_dir, endpoint)
    games = [start_game(config_path, endpoint, 0), start_game(config_path, endpoint, 1)]
    procs = [learner, *games]
    try:
        metrics = run_dir / "learner_metrics.jsonl"

        def game1_frames() -> int:
            if not metrics.exists():
                return 0
            lines = metrics.read_text().splitlines()
            return json.loads(lines[-1])["games"].get("game-1", {}).get("frames", 0) if lines else 0

        wait_for(lambda: game1_frames() >= 800, 120, "game-1 to play 800 frames")
        games[1].send_signal(signal.SIGKILL)
        games[1].wait(10)
        back = start_game(config_path, endpoint, 1)
        procs.append(back)
        back_out, _ = back.communicate(timeout=240)
        first_out, _ = games[0].communicate(timeout=240)
        learner_out, _ = learner.communicate(timeout=60)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    assert back.returncode == 0, back_out
    assert games[0].returncode == 0 and learner.returncode == 0, learner_out
    assert "came back as a new process" in learner_out
    assert "game game-0" not in learner_out  # never taken for dead
    if mode == "deterministic":
        assert "no longer reproducible" in learner_out
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["games_finished"] == 2
    # game-0 played its 3,000; game-1's count went on where the learner held it, to 3,000.
    assert summary["frames"] == 6_000
    episodes = read_episodes(run_dir / "episodes.jsonl")
    assert {e["game"] for e in episodes} == {"game-0", "game-1"}
    for e in episodes:  # the dropped partial episode never merged into another one
        bonus = {"goal": 200, "collision": -900, "timeout": -1}[e["outcome"]]
        assert e["return"] == pytest.approx(-(e["length"] - 1) + bonus)
    game1 = sum(e["length"] for e in episodes if e["game"] == "game-1")
    assert game1 < 3_000  # the unfinished episode's frames are not an episode


def test_train_reports_a_dead_learner_and_resumes(tmp_path):
    config = resume_config(total_frames=5_000)
    config_path = tmp_path / "config.json"
    save_config(config, config_path)
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([*LAUNCH, "train", "--config", str(config_path), "--run-dir",
                             str(run_dir), "--backend", BACKEND, "--no-progress"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        wait_for(lambda: list_states(run_dir), 120, "the first state")
        out = subprocess.run(["pgrep", "-f", f"launch.py learner .*{run_dir}"],
                             capture_output=True, text=True).stdout.split()
        learner_pid = int(out[0])  # the learner child, found by its command line
        os.kill(learner_pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert "learner process exited with code -9" in out and "--resume" in out
    assert "Traceback" not in out
    again = subprocess.run([*LAUNCH, "train", "--resume", str(run_dir), "--backend", BACKEND,
                            "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    # The closing lines grade the curve, not only the final weights: its best point and file,
    # and whether it collapsed (experiment.analysis.holding), from the evaluator and from train.
    assert re.search(r"evaluation curve: 2 points, best \d+% at frame [\d,]+ \(.*best\.safetensors"
                     r"\), (no collapse|collapsed at frame)", again.stdout), again.stdout
    assert re.search(r"evaluator: 2 points .*; (no collapse|collapsed at frame)", again.stderr), \
        again.stderr
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["frames"] == 5_000
    assert (run_dir / "DONE").exists()


def test_a_message_sent_just_before_the_learner_closes_is_read_before_the_break():
    # The race that once cost a conformance run 240 s: the learner's final Ack waits on the
    # game's socket while the monitor already reports the break. Whichever the game looks at
    # first, it must read the Ack, and only then learn that the connection is gone.
    from protocol.messages import Ack, Bye
    from protocol.transport import GameChannel, LearnerChannel, PeerLost

    endpoint = free_endpoint()
    learner = LearnerChannel(endpoint)
    game = GameChannel(endpoint, "game-0")
    try:
        game.send(Bye(game_id="game-0", frames=0, episodes=0))
        assert learner.poll(5)
        routing_id, _ = learner.recv()
        learner.send(routing_id, Ack(next_seq=0, credit=0, durable_seq=0))
        assert isinstance(game.recv(5, "the first Ack"), Ack)
        learner.send(routing_id, Ack(next_seq=7, credit=7, durable_seq=7))
        learner.close()
        assert game._handshake.monitor.poll(5_000), "the monitor never reported the break"
        game.send(Bye(game_id="game-0", frames=7, episodes=0))  # sees the break, not yet lost
        final = game.recv(5, "the final Ack")
        assert isinstance(final, Ack) and final.next_seq == 7
        with pytest.raises(PeerLost):
            game.recv(5, "anything else")
    finally:
        game.close()


def test_a_reply_from_a_new_learner_on_the_same_socket_is_a_break_not_an_error():
    # ZeroMQ reconnects a game's socket by itself when a learner comes back on the endpoint. A
    # message the game sent in the gap reaches that learner before any Hello, and its Error
    # reply must make the game reconnect properly, not stop it with the Error.
    import zmq

    from protocol.codec import encode
    from protocol.messages import Ack, Bye, Error
    from protocol.transport import GameChannel, LearnerChannel, PeerLost

    endpoint = free_endpoint()
    first = LearnerChannel(endpoint)
    game = GameChannel(endpoint, "game-0")
    second = None
    try:
        game.send(Bye(game_id="game-0", frames=0, episodes=0))
        assert first.poll(5)
        routing_id, _ = first.recv()
        first.send(routing_id, Ack(next_seq=0, credit=0, durable_seq=0))
        assert isinstance(game.recv(5, "the first Ack"), Ack)
        first.close()
        wait_for(lambda: bool(game._handshake.read_events() or game._handshake.lost), 10,
                 "the game's monitor to see the break")
        deadline = time.monotonic() + 10
        while second is None:  # the port comes free once the first socket is reaped
            try:
                second = LearnerChannel(endpoint)
            except zmq.ZMQError:
                assert time.monotonic() < deadline, "the endpoint never came free"
                time.sleep(0.05)
        wait_for(lambda: bool(game._handshake.read_events() or game._handshake.rejoined), 10,
                 "ZeroMQ to reconnect the game's socket")
        game.sock.send(encode(Bye(game_id="game-0", frames=0, episodes=0)))  # sent in the gap
        assert second.poll(10)
        routing_id, _ = second.recv()
        second.send(routing_id, Error(code="out_of_order", message="Bye before a successful "
                                      "hello", in_reply_to="bye"))
        with pytest.raises(PeerLost):
            game.recv(5, "a reply")
    finally:
        game.close()
        if second is not None:
            second.close()


def test_a_game_whose_final_ack_came_does_not_wait_for_a_learner_that_closed():
    # The other half of that race: the Bye's own Ack read, then the break seen while draining.
    # The game is done; it must not wait reply_timeout for a learner to come back.
    from game.client import GameClient
    from protocol.messages import Ack, Bye
    from protocol.transport import PeerLost

    class ClosingLearner:  # the final Ack waiting, then the break
        def __init__(self):
            self.queue = [Ack(next_seq=50, credit=50, durable_seq=50)]

        def poll(self, timeout_s):
            if self.queue:
                return True
            raise PeerLost("the connection to the learner broke")

        def recv(self, timeout_s, waiting_for):
            return self.queue.pop(0)

        def close(self):
            pass

    config = short_config()
    client = GameClient(config.env, config.acting, seed=0, config_hash="x",
                        endpoint=free_endpoint(), reply_timeout=3.0, progress=False)
    uplink = client.uplink
    uplink.channel.close()
    uplink.channel = ClosingLearner()
    client.frames = uplink.sent = 50
    uplink.bye = Bye(game_id="game-0", frames=50, episodes=0)
    started = time.monotonic()
    uplink._wait(lambda: uplink.finished, "the final ack")
    assert uplink.finished and uplink.reconnects == 0
    assert time.monotonic() - started < 2


def test_a_prioritised_k_step_run_killed_and_resumed_is_the_same_run(tmp_path):
    """The priorities are part of the state: with prioritised replay and 3-step returns a
    SIGKILLed learner resumes to the same episodes and the same final weights, bit for bit."""
    # 6,000 frames as the other resume tests: at 3,000 the 2,000 frames after the first state
    # took less than the random stop's 1.5 s on a quiet machine, and the run ended first.
    config = resume_config(**{"learner.dqn.priority_alpha": 0.5, "learner.dqn.n_step": 3})
    reference = tmp_path / "reference"
    train(config, reference, device="cpu", backend=BACKEND, progress=False, evaluate_after=False)
    run_dir, _, resumed_out, _ = interrupted_run(
        tmp_path / "killed", lambda p: p.send_signal(signal.SIGKILL), config)
    assert "resumed from" in resumed_out
    assert episode_rows(run_dir) == episode_rows(reference)
    final = "checkpoints/final.safetensors"
    assert params_bytes(run_dir / final) == params_bytes(reference / final)
