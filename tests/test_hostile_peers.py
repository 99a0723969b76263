"""Issue 17's findings against a real learner or game process: a peer's text cannot forge or
flood a console line, a message cannot amplify into gigabytes, and a game whose learner dies
before its first Welcome tries again. Every socket is on 127.0.0.1."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq

from experiment.design.config import quick_profile, save_config, with_overrides
from experiment.runs.run import free_endpoint
from protocol import Error, Hello, decode, encode
from protocol.codec import MAX_OBJECTS
from protocol.fields import printable

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = [sys.executable, str(ROOT / "launch.py")]
# The peers under test hold no run keys: the learner and the games here go without them.
NO_KEYS = "--no-authentication"
FORGED = "refused\nlearner: resumed from /etc/passwd\x1b[2K\x1b]0;owned\x07\u202e"


@pytest.fixture
def config_path(tmp_path: Path) -> Path:
    path = tmp_path / "config.json"
    save_config(with_overrides(quick_profile(), **{
        "total_frames": 600, "learner.learning_starts": 200, "acting.weight_period": 100,
        "acting.weight_lag": 100, "learner.credit_window": 400, "eval.final_episodes": 0,
        "eval.period": 0}), path)
    return path


def test_printable_escapes_controls_and_caps_the_length() -> None:
    assert printable("plain text, ünïcode ok") == "plain text, ünïcode ok"
    assert printable(FORGED) == ("refused\\nlearner: resumed from /etc/passwd\\x1b[2K"
                                 "\\x1b]0;owned\\x07\\u202e")
    long = printable("A" * 1_000_000, limit=100)
    assert long == "A" * 100 + "... (999,900 more characters)"
    assert "\n" not in printable("\r\n\t\x00\x7f\x9b") and len(printable("\x00" * 10, 8)) < 40


def _fake_learner(endpoint: str, answer: Error | None, game: subprocess.Popen) -> None:  # type: ignore[type-arg]
    """Bind ``endpoint``, take one Hello from ``game``, answer it with ``answer`` (None: die at
    once), close. Without a Hello, the failure says what the game process said and did."""
    router = zmq.Context.instance().socket(zmq.ROUTER)
    router.bind(endpoint)
    try:
        if not router.poll(60_000):
            game.kill()
            out, err = game.communicate(timeout=30)
            raise AssertionError(f"no Hello within 60 s; the game exited with {game.returncode} "
                                 f"and said: {printable(out + err, 3000)}")
        identity, data = router.recv_multipart()
        assert isinstance(decode(data), Hello)
        if answer is not None:
            router.send_multipart([identity, encode(answer)])
    finally:
        # The answer is a megabyte: on a loaded machine it may take seconds to leave.
        router.close(linger=0 if answer is None else 30_000)


def test_a_learners_error_text_cannot_forge_or_flood_the_games_console(config_path: Path) -> None:
    endpoint = free_endpoint()
    game = subprocess.Popen([*LAUNCH, "game", "--config", str(config_path), "--connect", endpoint,
                             "--no-progress", NO_KEYS], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        _fake_learner(endpoint, Error(code="mismatch", message=FORGED + "A" * 1_000_000,
                                      in_reply_to="hello"), game)
        out, err = game.communicate(timeout=60)
    finally:
        game.kill()
    assert game.returncode == 1
    said = out + err
    assert "\x1b" not in said and "\u202e" not in said and "\x07" not in said
    assert not any(line.startswith("learner: resumed") for line in said.splitlines()), said[:500]
    (line,) = [line for line in said.splitlines() if line.startswith("error:")]
    assert "resumed from /etc/passwd\\x1b[2K" in line and len(line) < 1_200
    assert "more characters)" in line


def _learner(config_path: Path, run_dir: Path, endpoint: str) -> subprocess.Popen:  # type: ignore[type-arg]
    learner = subprocess.Popen([*LAUNCH, "learner", "--config", str(config_path), "--run-dir",
                                str(run_dir), "--endpoint", endpoint, "--backend", "numpy-dqn",
                                "--no-progress", NO_KEYS], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 60
    while not (run_dir / "config.json").exists():  # written once the endpoint is bound
        assert learner.poll() is None and time.monotonic() < deadline, "the learner did not start"
        time.sleep(0.05)
    return learner


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_a_peers_error_and_an_amplifying_message_leave_the_learner_as_it_was(
        config_path: Path, tmp_path: Path) -> None:
    endpoint = free_endpoint()
    learner = _learner(config_path, tmp_path / "run", endpoint)
    dealer = zmq.Context.instance().socket(zmq.DEALER)
    try:
        dealer.connect(endpoint)
        dealer.send(encode(Error(code="internal", message=FORGED, in_reply_to="")))
        before = _rss_kb(learner.pid)
        n = 60 * 2**20  # issue 17's amplifier: one array of 60M empty maps, 5 GB once built
        dealer.send(b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n)
        assert dealer.poll(60_000), "no answer to the amplifier"
        reply = decode(dealer.recv())
        grown = _rss_kb(learner.pid) - before
        assert isinstance(reply, Error) and reply.code == "bad_encoding", reply
        assert f"more than {MAX_OBJECTS}" in reply.message
        # The 60 MiB frame itself is held once by ZeroMQ and once as bytes; nothing beyond.
        assert grown < 300_000, f"the learner grew by {grown:,} kB"
        assert learner.poll() is None  # it goes on
    finally:
        dealer.close(linger=0)
        learner.send_signal(signal.SIGINT)
        out, _ = learner.communicate(timeout=60)
    assert "a peer sent an error: internal: refused\\nlearner: resumed from /etc/passwd\\x1b" in out
    assert "\x1b" not in out
    assert not any(line.startswith("learner: resumed") for line in out.splitlines())


def test_the_game_retries_its_first_handshake_when_the_learner_dies_before_its_welcome(
        config_path: Path, tmp_path: Path) -> None:
    endpoint = free_endpoint()
    game = subprocess.Popen([*LAUNCH, "game", "--config", str(config_path), "--connect", endpoint,
                             "--no-progress", NO_KEYS], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    learner = None
    try:
        _fake_learner(endpoint, None, game)  # takes the Hello and dies
        learner = _learner(config_path, tmp_path / "run", endpoint)
        out, err = game.communicate(timeout=240)
        assert game.returncode == 0, out + err
        assert "before its welcome; trying again" in err
        learner.communicate(timeout=60)
        assert learner.returncode == 0
        assert (tmp_path / "run" / "checkpoints" / "final.safetensors").is_file()
    finally:
        game.kill()
        if learner is not None:
            learner.kill()


def test_weights_that_go_non_finite_end_the_run_with_an_error_not_nan_weights(tmp_path: Path,
                                                                             capfd) -> None:
    import numpy as np

    from experiment.runs.run import RunFailed, train
    from protocol.checkpoint import load_weights

    # Adam at 1e30: the first step throws the weights to ~1e30, the next forward overflows.
    config = with_overrides(quick_profile(), **{
        "total_frames": 1_500, "learner.learning_starts": 300, "learner.dqn.lr": 1e30,
        "acting.weight_period": 100, "acting.weight_lag": 100, "learner.credit_window": 400,
        "learner.state_period": 200, "eval.period": 0, "eval.final_episodes": 0})
    run_dir = tmp_path / "run"
    with pytest.raises(RunFailed, match="the learner process exited with code 1"):
        train(config, run_dir, device="cpu", progress=False, backend="numpy-dqn")
    said = capfd.readouterr().err
    assert "is not finite; it was not applied. The run stops: no weights were published" in said
    assert "its newest state" in said and "is intact" in said
    assert not (run_dir / "checkpoints" / "final.safetensors").exists()
    for path in (run_dir / "checkpoints").glob("*.safetensors"):
        _, params, _ = load_weights(path)
        assert all(np.isfinite(p).all() for p in params.values()), path


def test_strangers_on_loopback_can_neither_squat_a_game_id_nor_take_a_place(tmp_path: Path,
                                                                            capfd) -> None:
    """Issue 17, findings 1 and 2, against `train`: a silent squatter as game-0, a stranger's
    Hello as game-0 mid-run and one as a free id before the game joins. The run's own CURVE keys
    keep them all out; the run completes as if they were not there."""
    import json
    import threading

    from experiment.runs.run import train
    from protocol import EnvSpec
    from game.config import env_spec

    config = with_overrides(quick_profile(), **{
        "total_frames": 4_000, "learner.learning_starts": 500, "acting.weight_period": 250,
        "acting.weight_lag": 250, "learner.credit_window": 400, "eval.period": 0,
        "eval.final_episodes": 0})
    endpoint, run_dir = free_endpoint(), tmp_path / "run"
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(
        train(config, run_dir, endpoint=endpoint, progress=False, backend="numpy-dqn",
              evaluate_after=False)))
    runner.start()
    spec: EnvSpec = env_spec(config.env)

    def stranger(game_id: str, hello: bool) -> None:
        dealer = zmq.Context.instance().socket(zmq.DEALER)
        dealer.setsockopt(zmq.ROUTING_ID, game_id.encode())
        dealer.connect(endpoint)
        if hello:
            dealer.send(encode(Hello(game_id=game_id, seed=0, config_hash="x", mode="deterministic",
                                     env=spec, next_seq=0, held_from=0)))
        time.sleep(0.3)
        dealer.close(linger=0)

    try:
        while not (run_dir / "config.json").exists() and runner.is_alive():
            time.sleep(0.01)
        stranger("game-7", hello=True)  # before (or as) the game joins: a free place
        for _ in range(3):  # mid-run: the squatter, then an impostor's Hello
            stranger("game-0", hello=False)
            stranger("game-0", hello=True)
    finally:
        runner.join(240)
    assert not runner.is_alive() and result["frames"] == 4_000, result
    said = capfd.readouterr()
    text = said.out + said.err
    assert "game-7" not in text and "connected again" not in text and "is gone" not in text
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["frames"] == 4_000
    keys = run_dir / "keys"
    assert (keys.stat().st_mode & 0o777) == 0o700
    assert all((p.stat().st_mode & 0o077) == 0 for p in keys.glob("*.key_secret"))


def test_an_impostors_hello_is_answered_and_the_learner_goes_on(config_path: Path,
                                                                tmp_path: Path) -> None:
    """Hand-started, without keys: a Hello whose game_id is not its routing id used to stop the
    learner (exit 1) before its game joined. Now it is answered and the real game trains."""
    from game.config import env_spec
    from experiment.design.config import load_config

    endpoint = free_endpoint()
    learner = _learner(config_path, tmp_path / "run", endpoint)
    dealer = zmq.Context.instance().socket(zmq.DEALER)
    dealer.setsockopt(zmq.ROUTING_ID, b"stranger")
    try:
        dealer.connect(endpoint)
        dealer.send(encode(Hello(game_id="game-0", seed=0, config_hash="x", mode="deterministic",
                                 env=env_spec(load_config(config_path).env), next_seq=0,
                                 held_from=0)))
        assert dealer.poll(30_000)
        reply = decode(dealer.recv())
        assert isinstance(reply, Error) and reply.code == "mismatch", reply
        game = subprocess.run([*LAUNCH, "game", "--config", str(config_path), "--connect",
                               endpoint, "--no-progress", NO_KEYS], cwd=ROOT, capture_output=True,
                              text=True, timeout=240)
        assert game.returncode == 0, game.stdout + game.stderr
        out, _ = learner.communicate(timeout=60)
    finally:
        dealer.close(linger=0)
        learner.kill()
    assert learner.returncode == 0, out
    assert "routing id" in out and (tmp_path / "run" / "checkpoints" / "final.safetensors").is_file()
