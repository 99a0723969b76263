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

from experiment.design.config import save_config
from experiment.runs.run import free_endpoint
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


# ------------------------------------------------------------------------------- keys by default
SMALL = ["--frames", "800", "--set", "learner.learning_starts=200", "--set",
         "acting.weight_period=200", "--set", "acting.weight_lag=200", "--set",
         "learner.credit_window=400", "--set", "eval.period=0"]


def test_the_readmes_hand_started_run_has_keys_and_a_strangers_hello_takes_no_place(tmp_path):
    """The README's two terminals (learner --run-dir, game --record-dir): the learner makes the
    run's keys, the game finds its own there; a plain peer that takes the game's id first gets
    no answer at all (the CURVE handshake refuses it) and the real game then trains the whole
    budget."""
    import zmq

    from game.config import env_spec
    from experiment.design.config import load_config
    from protocol.codec import encode
    from protocol.messages import Hello

    run_dir, endpoint = tmp_path / "a", free_endpoint()
    learner = subprocess.Popen([*LAUNCH, "learner", "--run-dir", str(run_dir), "--endpoint",
                                endpoint, "--backend", BACKEND, "--no-progress", *SMALL],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    stranger = zmq.Context.instance().socket(zmq.DEALER)
    try:
        wait_for(lambda: (run_dir / "config.json").exists() or learner.poll() is not None, 120,
                 "the learner to listen")
        assert learner.poll() is None
        keys = run_dir / "keys"
        assert (keys / "learner.key_secret").is_file() and (keys / "game-0.key_secret").is_file()
        assert (keys.stat().st_mode & 0o777) == 0o700
        assert ((keys / "game-0.key_secret").stat().st_mode & 0o777) == 0o600
        stranger.setsockopt(zmq.IDENTITY, b"game-0")
        stranger.setsockopt(zmq.LINGER, 0)
        stranger.connect(endpoint)
        config = load_config(run_dir / "config.json")
        from experiment.design.config import config_hash

        stranger.send(encode(Hello(game_id="game-0", seed=0, config_hash=config_hash(config),
                                   mode="deterministic", env=env_spec(config.env), next_seq=0,
                                   held_from=0)))
        assert not stranger.poll(3_000), "an unauthenticated peer was answered"
        game = subprocess.run([*LAUNCH, "game", "--connect", endpoint, "--record-dir",
                               str(run_dir), "--no-progress", *SMALL], cwd=ROOT,
                              capture_output=True, text=True, timeout=300)
        out, err = learner.communicate(timeout=300)
    finally:
        stranger.close(0)
        if learner.poll() is None:
            learner.kill()
            learner.wait()
    assert game.returncode == 0, game.stdout + game.stderr
    assert learner.returncode == 0, out + err
    assert f"(CURVE, the run's keys in {run_dir / 'keys'})" in err
    assert "warning" not in err + game.stderr
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["complete"] is True and summary["frames"] == 800


def test_a_game_that_knows_no_run_and_has_no_keys_is_one_line(tmp_path):
    out = subprocess.run([*LAUNCH, "game", "--connect", free_endpoint(), "--no-progress"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith("error: game: which run? give --run-dir RUN_DIR") and \
        "--no-authentication" in line


def test_going_without_keys_takes_a_flag_and_warns_on_every_start(tmp_path):
    out = subprocess.run([*LAUNCH, "learner", "--run-dir", str(tmp_path / "run"), "--endpoint",
                          free_endpoint(), "--backend", BACKEND, "--no-progress",
                          "--no-authentication", "--set", "learner.join_timeout=0.5"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "no game connected" in out.stderr
    assert out.stderr.splitlines()[0] == (
        "warning: learner: no CURVE keys (--no-authentication): any local user can join this "
        "run, take a game's place, send transitions and read the weights")
    assert not (tmp_path / "run" / "keys").exists()
    # The game warns before it connects; nobody listens, so it would wait for its first Welcome
    # (60 s): its first line is read, then it is stopped.
    game = subprocess.Popen([*LAUNCH, "game", "--connect", free_endpoint(), "--no-progress",
                             "--no-authentication"], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        first = game.stderr.readline()  # blocks until the line (or the end, if it exited)
    finally:
        game.kill()
        game.communicate(timeout=60)
    assert first.startswith("warning: game: no CURVE keys"), first


# ------------------------------------------------------------------------------- bounded replies
def test_a_flood_of_get_weights_gets_one_reply_per_version(tmp_path):
    """1,500 GetWeights(-1) of 36 bytes from one session, the learner ingesting nothing between
    them: one reply (the weights of that version), not 1,500 of the network's size."""
    import zmq

    from experiment.design.config import config_hash, load_config
    from game.config import env_spec
    from protocol.codec import decode, encode
    from protocol.messages import Error, GetWeights, Hello, Welcome, WeightsMsg

    run_dir, endpoint = tmp_path / "run", free_endpoint()
    learner = subprocess.Popen([*LAUNCH, "learner", "--run-dir", str(run_dir), "--endpoint",
                                endpoint, "--backend", BACKEND, "--no-progress",
                                "--no-authentication", "--set", "learner.join_timeout=30"],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    dealer = zmq.Context.instance().socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    try:
        wait_for(lambda: (run_dir / "config.json").exists() or learner.poll() is not None, 120,
                 "the learner to listen")
        config = load_config(run_dir / "config.json")
        dealer.setsockopt(zmq.IDENTITY, b"game-0")
        dealer.connect(endpoint)
        dealer.send(encode(Hello(game_id="game-0", seed=0, config_hash=config_hash(config),
                                 mode="deterministic", env=env_spec(config.env), next_seq=0,
                                 held_from=0)))
        assert dealer.poll(60_000)
        assert isinstance(decode(dealer.recv()), Welcome)
        for _ in range(1_500):
            dealer.send(encode(GetWeights(version=-1)), copy=True)
        # A barrier, not a timer: GetWeights(1) gets an Error at once, after every reply to
        # the flood (one connection's replies keep their order).
        dealer.send(encode(GetWeights(version=1)))  # not a multiple of K: refused
        replies, deadline = 0, time.monotonic() + 120
        while True:
            assert time.monotonic() < deadline and dealer.poll(60_000), "no barrier reply"
            reply = decode(dealer.recv())
            if isinstance(reply, Error):
                break
            replies += isinstance(reply, WeightsMsg)  # probe Acks aside
        assert replies == 1
    finally:
        dealer.close(0)
        learner.kill()
        learner.wait()


# ------------------------------------------------------------------------------- a displaced game
def test_a_game_whose_id_is_taken_over_notices_and_the_run_completes(tmp_path):
    """A DEALER named game-0 takes the id over (ROUTER_HANDOVER) mid-run and leaves: the real
    game hears nothing more on its orphaned connection, and within its liveness time (a quarter
    of its reply timeout here) it reconnects and the run gets its whole budget."""
    import zmq

    run_dir = tmp_path / "run"
    config_path = tmp_path / "config.json"
    save_config(short_config(**{"total_frames": 6_000, "learner.idle_timeout": 8.0,
                                "eval.period": 0}), config_path)
    endpoint = free_endpoint()
    no_keys = "--no-authentication"  # the squatter must complete the handshake to take the id
    learner = subprocess.Popen([*learner_args(run_dir, endpoint, config_path), no_keys],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    game = subprocess.Popen([*LAUNCH, "game", "--config", str(config_path), "--connect",
                             endpoint, "--no-progress", no_keys], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    squatter = zmq.Context.instance().socket(zmq.DEALER)
    try:
        metrics = run_dir / "learner_metrics.jsonl"

        def streaming() -> bool:
            lines = metrics.read_text().splitlines() if metrics.exists() else []
            return bool(lines) and json.loads(lines[-1])["frames"] > 500

        wait_for(lambda: streaming() or game.poll() is not None, 300, "the game to stream")
        assert game.poll() is None, "the run ended before the takeover"
        squatter.setsockopt(zmq.IDENTITY, b"game-0")
        squatter.setsockopt(zmq.LINGER, 0)
        squatter.connect(endpoint)
        # Taken over once the learner's messages for game-0 come here (its probe Acks).
        assert squatter.poll(60_000), "the takeover did not happen"
        squatter.close(0)
        game_out, _ = game.communicate(timeout=300)
        out, _ = learner.communicate(timeout=300)
    finally:
        squatter.close(0)
        for proc in (learner, game):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert game.returncode == 0, game_out
    assert "the learner has been silent for 4 s" in game_out, game_out
    assert learner.returncode == 0, out
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["complete"] is True and summary["frames"] == 6_000


# ------------------------------------------------------------------------------- descriptors
def test_idle_connections_are_closed_at_the_handshake_deadline_and_descriptors_are_raised(
        tmp_path):
    """200 TCP connections that never speak ZeroMQ: the learner closes each within its
    handshake deadline (10 s; ZeroMQ's default was 30 s), and it raised its soft limit on open
    files so that such connections do not take the descriptors its own files need."""
    import resource
    import socket as sockets

    from protocol.transport import HANDSHAKE_DEADLINE

    run_dir, endpoint = tmp_path / "run", free_endpoint()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    learner = subprocess.Popen([*LAUNCH, "learner", "--run-dir", str(run_dir), "--endpoint",
                                endpoint, "--backend", BACKEND, "--no-progress", "--set",
                                "learner.join_timeout=120"], cwd=ROOT, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL,
                               preexec_fn=lambda: resource.setrlimit(
                                   resource.RLIMIT_NOFILE, (min(1024, hard), hard)))
    conns = []
    try:
        wait_for(lambda: (run_dir / "config.json").exists() or learner.poll() is not None, 120,
                 "the learner to listen")
        limits = Path(f"/proc/{learner.pid}/limits").read_text()
        (line,) = [x for x in limits.splitlines() if x.startswith("Max open files")]
        assert int(line.split()[3]) == min(hard, 65_536) or hard <= 1024, line
        host, port = endpoint[len("tcp://"):].rsplit(":", 1)
        started = time.monotonic()
        for _ in range(200):
            conn = sockets.create_connection((host, int(port)), timeout=30)
            conns.append(conn)
        for conn in conns:  # each ends with EOF (or a reset) from the learner's side
            conn.settimeout(max(started + 2 * HANDSHAKE_DEADLINE - time.monotonic(), 0.1))
            try:
                while conn.recv(4096):  # its ZMTP greeting, then the close
                    pass
            except ConnectionResetError:
                pass
        assert time.monotonic() - started < 2 * HANDSHAKE_DEADLINE
        assert learner.poll() is None
    finally:
        for conn in conns:
            conn.close()
        learner.kill()
        learner.wait()


# ------------------------------------------------------------------------------- links
def test_a_resume_refuses_a_log_that_links_outside_the_run(tmp_path):
    """episodes.jsonl as a symbolic link to a file elsewhere: a resume would cut it back to the
    state's length. Refused in one line, the file outside untouched."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    save_config(short_config(), run_dir / "config.json")
    outside = tmp_path / "precious.jsonl"
    outside.write_text("a line of someone else's\n" * 100)
    (run_dir / "episodes.jsonl").symlink_to(outside)
    for args in ([*LAUNCH, "learner", "--resume", str(run_dir), "--endpoint", free_endpoint(),
                  "--backend", BACKEND, "--no-progress"],
                 [*LAUNCH, "train", "--resume", str(run_dir), "--backend", BACKEND,
                  "--no-progress"]):
        out = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert out.returncode == 1, out.stderr
        (line,) = out.stderr.strip().splitlines()
        assert f"{run_dir / 'episodes.jsonl'} is a symbolic link to {outside}" in line, line
        assert outside.read_text() == "a line of someone else's\n" * 100
        assert not (run_dir / "run.lock").exists()
