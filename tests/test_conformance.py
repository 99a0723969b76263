"""The conformance kit against the shipped backends and the real game."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from experiment.config import config_hash, save_config
from experiment.run import free_endpoint, run_game
from game.client import env_spec
from learner.backends import BACKENDS
from protocol.conformance import check_game, check_learner, format_checks
from tests.test_split_training import ROOT, short_config


@pytest.mark.parametrize("backend", sorted(BACKENDS))
def test_shipped_backends_pass_the_learner_checks(backend, tmp_path):
    config = short_config()
    path = tmp_path / "c.json"
    save_config(config, path)
    endpoint = free_endpoint()
    learner = subprocess.Popen([sys.executable, str(ROOT / "launch.py"), "learner", "--config",
                                str(path), "--run-dir", str(tmp_path / "run"), "--endpoint",
                                endpoint, "--backend", backend, "--device", "cpu",
                                "--no-progress"], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    checks = check_learner(endpoint, env_spec(config.env), config_hash(config))
    out, _ = learner.communicate(timeout=60)
    assert all(c.passed for c in checks), format_checks(checks) + "\n" + out
    assert len(checks) >= 37 and learner.returncode == 0


def test_the_real_game_passes_the_game_checks():
    config = short_config(total_frames=1_000)
    endpoint = free_endpoint()
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(
        checks=check_game(endpoint, env_spec(config.env), config.acting.weight_period,
                          config.acting.weight_lag, config.total_frames)))
    thread.start()
    run_game(config, endpoint, progress=False)
    thread.join(60)
    checks = result["checks"]
    assert all(c.passed for c in checks), format_checks(checks)
    assert len(checks) >= 7


def test_the_kit_catches_a_game_that_ignores_credit():
    from protocol.conformance import random_transitions
    from protocol.messages import Bye, Hello
    from protocol.transport import GameChannel
    import numpy as np

    config = short_config(total_frames=300)
    spec = env_spec(config.env)
    endpoint = free_endpoint()
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(
        checks=check_game(endpoint, spec, 250, 250, 300, timeout=10, hold=0.3)))
    thread.start()
    rude = GameChannel(endpoint, "rude")
    rude.send(Hello(game_id="rude", seed=0, config_hash="x", mode="deterministic", env=spec))
    rude.recv(10, "welcome")
    rng = np.random.default_rng(0)
    for seq in range(0, 300, 50):  # straight past the Welcome's credit of 100, never waiting
        batch = random_transitions(spec, "rude", seq, 50, rng, episode_open=seq > 0)
        rude.send(batch)
    rude.send(Bye(game_id="rude", frames=300, episodes=0))
    thread.join(30)
    rude.close()
    failed = {c.name for c in result["checks"] if not c.passed}
    assert "the game never sends past its credit" in failed


def _scripted_game(endpoint: str, spec, frames: int, K: int, lag: int, on_time: bool) -> None:  # type: ignore[no-untyped-def]
    """A game written from PROTOCOL.md section 6 alone, with either weight schedule."""
    import numpy as np

    from protocol.conformance import random_transitions
    from protocol.messages import Ack, Bye, GetWeights, Hello, WeightsMsg
    from protocol.transport import GameChannel

    channel = GameChannel(endpoint, "game-0")
    channel.send(Hello(game_id="game-0", seed=0, config_hash="x", mode="deterministic", env=spec))
    credit = channel.recv(10, "welcome").credit
    rng, seq, waiting = np.random.default_rng(0), 0, None

    def take(msg) -> None:  # type: ignore[no-untyped-def]
        nonlocal credit, waiting
        if isinstance(msg, Ack):
            credit = max(credit, msg.credit)
        elif isinstance(msg, WeightsMsg) and msg.weights.version == waiting:
            waiting = None

    while seq < frames:
        if seq and seq % K == 0:  # every transition below m·K is sent (batches end on K)
            version = seq - lag if on_time else seq
            if version >= 1:
                waiting = version
                channel.send(GetWeights(version=version))
                while waiting is not None:
                    take(channel.recv(10, "weights"))
        while seq + 50 > credit:
            take(channel.recv(10, "an ack"))
        channel.send(random_transitions(spec, "game-0", seq, 50, rng, episode_open=seq > 0))
        seq += 50
    channel.send(Bye(game_id="game-0", frames=frames, episodes=0))
    channel.recv(10, "the final ack")
    channel.close()


@pytest.mark.parametrize("on_time", [True, False], ids=["asks-on-time", "asks-early"])
def test_the_kit_accepts_both_weight_schedules_of_section_6(on_time: bool) -> None:
    config = short_config(total_frames=1_000)
    spec = env_spec(config.env)
    endpoint = free_endpoint()
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(
        checks=check_game(endpoint, spec, 250, 250, 1_000, timeout=10, hold=0.3)))
    thread.start()
    _scripted_game(endpoint, spec, 1_000, 250, 250, on_time)
    thread.join(30)
    checks = result["checks"]
    assert all(c.passed for c in checks), format_checks(checks)
    which = "asks on time" if on_time else "asks early"
    assert any(which in c.name for c in checks)


def test_the_kit_catches_a_learner_that_answers_with_the_wrong_codes():
    """A deliberately broken learner: it answers every message with Error(bad_field)."""
    from protocol.messages import Error
    from protocol.transport import LearnerChannel

    config = short_config()
    endpoint = free_endpoint()
    channel = LearnerChannel(endpoint)
    stop = threading.Event()

    def broken() -> None:
        while not stop.is_set():
            if channel.poll(0.05):
                identity, _ = channel.recv()
                channel.send(identity, Error(code="bad_field", message="no", in_reply_to=""))

    thread = threading.Thread(target=broken)
    thread.start()
    try:
        checks = check_learner(endpoint, env_spec(config.env), config_hash(config), timeout=5)
    finally:
        stop.set()
        thread.join(10)
        channel.close()
    failed = {c.name for c in checks if not c.passed}
    assert "§3 version 1 gets Error(bad_version)" in failed
    assert "§3 an ext type gets Error(bad_encoding)" in failed
    assert any("too_large" in name for name in failed) and "Hello gets a Welcome" in failed
    assert "§3 a missing field gets Error(bad_field)" not in failed  # right by accident
