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
    assert len(checks) >= 12 and learner.returncode == 0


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
