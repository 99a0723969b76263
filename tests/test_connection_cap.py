"""Silent connections hold a bounded number of a learner's descriptors (``protocol/gate.py``).

Issue 27, finding 4: 1,100 idle TCP connections took all 1,024 descriptors of a learner. The
gate keeps at most ``cap`` connections that no game holds; the oldest past it are shut down, an
admitted game's connection never is. All on 127.0.0.1; every loop that connects is bounded in
count, and every wait in time (generous bounds: a loaded 2-core machine).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import zmq

from experiment.design.config import quick_profile, save_config, with_overrides
from experiment.runs.run import free_endpoint
from protocol.gate import PENDING_CAP, ConnectionGate
from protocol.transport import _local_address

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = [sys.executable, str(ROOT / "launch.py")]


def _wait(condition, what: str, limit: float = 20.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + limit
    while not condition():
        assert time.monotonic() < deadline, f"not within {limit:g} s: {what}"
        time.sleep(0.05)


def _closed_by_peer(conn: socket.socket) -> bool:
    """The learner ended this connection: EOF (or a reset) after ZeroMQ's greeting bytes."""
    conn.setblocking(False)
    try:
        while True:
            data = conn.recv(4096)
            if not data:
                return True
    except BlockingIOError:
        return False
    except OSError:
        return True


def _port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


def _router(cap: int, deadline: float) -> tuple[zmq.Socket, ConnectionGate, str]:
    sock = zmq.Context.instance().socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    gate = ConnectionGate(sock, cap=cap, deadline=deadline)  # before bind: it sees every accept
    sock.bind("tcp://127.0.0.1:0")
    endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    gate.bound(_local_address(endpoint))
    return sock, gate, endpoint


def test_past_the_cap_the_oldest_silent_connections_are_shut_and_an_admitted_one_stays():
    cap, n = 8, 40
    sock, gate, endpoint = _router(cap, deadline=600.0)
    game = zmq.Context.instance().socket(zmq.DEALER)
    game.setsockopt(zmq.LINGER, 0)
    game.setsockopt(zmq.ROUTING_ID, b"game-0")
    silent: list[socket.socket] = []
    try:
        game.connect(endpoint)
        game.send(b"hello")
        assert sock.poll(20_000), "the game's message did not arrive"
        parts = sock.recv_multipart(copy=False)
        gate.admit(parts[0].bytes, parts[-1].get(zmq.SRCFD))
        for _ in range(n):
            silent.append(socket.create_connection(("127.0.0.1", _port(endpoint)), timeout=10))
        _wait(lambda: gate.shut >= n - cap, f"{n - cap} of {n} silent connections shut")
        assert gate.pending == cap and gate.shut == n - cap
        # The oldest went: the first n - cap see their connection end, the newest cap do not.
        _wait(lambda: all(_closed_by_peer(c) for c in silent[:n - cap]), "the oldest closed")
        assert not any(_closed_by_peer(c) for c in silent[n - cap:])
        game.send(b"still here")  # the admitted game's connection was never touched
        assert sock.poll(20_000), "the admitted game's connection was shut"
        assert sock.recv_multipart()[1] == b"still here"
    finally:
        for conn in silent:
            conn.close()
        game.close()
        gate.close()
        sock.close()


def test_a_connection_not_admitted_within_the_deadline_is_shut():
    sock, gate, endpoint = _router(cap=8, deadline=0.5)
    try:
        conn = socket.create_connection(("127.0.0.1", _port(endpoint)), timeout=10)
        _wait(lambda: _closed_by_peer(conn), "the silent connection closed at its deadline")
        # The gate counts a shutdown after making it: the peer can see its end first.
        _wait(lambda: gate.shut == 1, "the gate counted the shutdown")
        assert gate.shut == 1 and gate.pending == 0
        conn.close()
    finally:
        gate.close()
        sock.close()


def _fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def test_a_learner_flooded_with_silent_connections_stays_within_its_bound_and_trains(tmp_path):
    config = tmp_path / "config.json"
    save_config(with_overrides(quick_profile(), **{
        "total_frames": 600, "learner.learning_starts": 200, "acting.weight_period": 100,
        "acting.weight_lag": 100, "learner.credit_window": 400, "eval.final_episodes": 0,
        "eval.period": 0}), config)
    run_dir, endpoint = tmp_path / "run", free_endpoint()
    # Without keys (NULL security) a stranger completes ZeroMQ's handshake at once, so the
    # handshake deadline does not close its connection: only the cap does.
    learner = subprocess.Popen([*LAUNCH, "learner", "--config", str(config), "--run-dir",
                                str(run_dir), "--endpoint", endpoint, "--backend", "numpy-dqn",
                                "--no-progress", "--no-authentication"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    silent: list[socket.socket] = []
    try:
        _wait(lambda: (run_dir / "config.json").exists() or learner.poll() is not None,
              "the learner started", 60)
        assert learner.poll() is None, "the learner did not start"
        before = _fds(learner.pid)
        n = 3 * PENDING_CAP
        for _ in range(n):
            silent.append(socket.create_connection(("127.0.0.1", _port(endpoint)), timeout=10))
        # ZeroMQ may accept a burst before the gate hears of it; within seconds the learner is
        # back to its own descriptors plus at most the cap.
        _wait(lambda: _fds(learner.pid) <= before + PENDING_CAP,
              f"the learner's descriptors back within {before} + {PENDING_CAP}")
        _wait(lambda: sum(_closed_by_peer(c) for c in silent) >= n - PENDING_CAP,
              f"at least {n - PENDING_CAP} of the {n} silent connections closed by the learner")
        game = subprocess.run([*LAUNCH, "game", "--config", str(config), "--connect", endpoint,
                               "--no-progress", "--no-authentication"], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)
        assert game.returncode == 0, game.stdout + game.stderr
        out, _ = learner.communicate(timeout=120)
        assert learner.returncode == 0, out
        assert "learner: 600 frames" in out, out
    finally:
        for conn in silent:
            conn.close()
        if learner.poll() is None:
            learner.send_signal(signal.SIGINT)
            learner.communicate(timeout=60)
