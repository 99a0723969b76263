"""The conformance kit against the shipped backends and the real game."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from experiment.design.config import config_hash, save_config
from experiment.runs.run import free_endpoint, run_game
from game.config import env_spec
from game.policy import EpsilonSchedule
from learner.backends import BACKENDS
from protocol.conformance import (
    check_game, check_learner, format_checks, game_check_count, learner_check_count,
)
from protocol.fields import PROTOCOL_VERSION
from tests.test_split_training import ROOT, short_config


# Each patch breaks the reference learner in one family of checks (run as `python -c`).
BROKEN_LEARNERS = {
    # Serves every version at once, whatever the other games have sent: no lockstep.
    "no-lockstep": "S.LearnerServer._lockstep = property(lambda self: False)",
    # Forgets what it holds of a game that comes back: resume_seq 0 in every Welcome.
    "no-resume": "import learner.replies as R; W = R.Welcome; "
                 "R.Welcome = lambda **kw: W(**{**kw, 'resume_seq': 0})",
    # Answers GetWeights(-1) with the initial weights rather than the current ones.
    "stale-latest": "g = S.LearnerServer._get_weights; S.LearnerServer._get_weights = "
                    "lambda self, s, v: self._send_weights(s.identity, self.book.snapshots[0]) "
                    "if v == -1 else g(self, s, v)",
}


def _learner_checks(tmp_path, backend: str = "numpy-dqn", patch: str = "", **more):  # type: ignore[no-untyped-def]
    """Start a learner (the reference one, or broken by ``patch``) and run the kit on it; also
    the count of checks the kit says a conforming learner gets for that config."""
    config = short_config(**more)
    path = tmp_path / "c.json"
    save_config(config, path)
    endpoint = free_endpoint()
    args = ["learner", "--config", str(path), "--run-dir", str(tmp_path / "run"), "--endpoint",
            endpoint, "--backend", backend, "--device", "cpu", "--no-progress",
            "--no-authentication"]  # the kit is a scripted game without the run's keys
    start = [sys.executable, str(ROOT / "launch.py")] if not patch else [
        sys.executable, "-c", f"import sys; sys.argv = ['launch.py', *{args!r}]; "
        f"import learner.server as S; {patch}; import launch; launch.cli()"]
    learner = subprocess.Popen(start + (args if not patch else []), cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    said = []
    for line in learner.stdout:  # type: ignore[union-attr]
        said.append(line)  # bound, whatever the machine's load: the kit's timeouts start now
        if "listening on" in line:
            break
    try:
        checks = check_learner(endpoint, env_spec(config.env), config_hash(config),
                               mode=config.acting.mode, games=config.learner.games,
                               timeout=60 if not patch else 10)
    finally:
        if patch:
            learner.terminate()
        out, _ = learner.communicate(timeout=60)
    count = learner_check_count(config.learner.games, config.acting.mode,
                                config.acting.weight_period)
    return checks, "".join(said) + out, learner.returncode, count


@pytest.mark.parametrize("backend", sorted(BACKENDS))
def test_shipped_backends_pass_the_learner_checks(backend, tmp_path):
    checks, out, code, count = _learner_checks(tmp_path, backend)
    assert all(c.passed for c in checks), format_checks(checks) + "\n" + out
    # The kit's scripted game says Bye long before the config's budget: the learner ends, and
    # says (exit 1) that the run is incomplete.
    assert len(checks) == count == 49 and code == 1 and "the run is incomplete" in out, out
    assert any("§11 a game that reconnects" in c.name for c in checks)


@pytest.mark.parametrize("more", [{"learner.games": 2}, {"acting.mode": "async"}],
                         ids=["two-games", "async"])
def test_the_reference_learner_passes_with_two_games_and_in_async_mode(more, tmp_path):
    checks, out, code, count = _learner_checks(tmp_path, **more)
    assert all(c.passed for c in checks), format_checks(checks) + "\n" + out
    assert code == 1 and "the run is incomplete" in out, out  # the kit's games stop short
    assert len(checks) == count  # what PROTOCOL.md section 13 states
    if "learner.games" in more:
        assert sum("(lockstep)" in c.name for c in checks) == 4


@pytest.mark.parametrize("broken, more, failing", [
    ("no-lockstep", {"learner.games": 2}, "(lockstep) version 250 is not served before"),
    ("no-resume", {}, "§11 a game that reconnects"),
    ("stale-latest", {}, "§6 GetWeights(-1) is answered at once"),
], ids=["no-lockstep", "no-resume", "stale-latest"])
def test_the_kit_catches_a_learner_broken_in_each_new_family(broken, more, failing, tmp_path):
    checks, out, _, _ = _learner_checks(tmp_path, patch=BROKEN_LEARNERS[broken], **more)
    failed = [c.name for c in checks if not c.passed]
    assert any(failing in name for name in failed), format_checks(checks) + "\n" + out
    assert len(failed) <= 6, format_checks(checks)  # the rest of the learner still passes


def _game_checks(config, mode: str = "deterministic", **kit):  # type: ignore[no-untyped-def]
    endpoint = free_endpoint()
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(
        checks=check_game(endpoint, env_spec(config.env), config.acting.weight_period,
                          config.acting.weight_lag, config.total_frames, mode=mode, **kit)))
    thread.start()
    return endpoint, thread, result


@pytest.mark.parametrize("mode", ["deterministic", "async"])
def test_the_real_game_passes_the_game_checks(mode):
    # ε 0.5: about half the actions are argmax ones, which the kit checks against its weights.
    config = short_config(total_frames=1_000, **{"acting.mode": mode,
                                                 "acting.epsilon": EpsilonSchedule(0.5, 0.5, 1)})
    endpoint, thread, result = _game_checks(config, mode)
    summary = run_game(config, endpoint, progress=False)
    thread.join(60)
    checks = result["checks"]
    assert all(c.passed for c in checks), format_checks(checks)
    # Every check a conforming game gets (PROTOCOL.md section 13); the kit's learner restarted once.
    assert len(checks) == game_check_count() and summary["reconnects"] == 1
    acting = next(c for c in checks if "acts on the weights" in c.name)
    assert "§11 after coming back it sends its held messages again, the very same ones" in {
        c.name for c in checks}
    assert acting.passed


def test_the_kit_catches_a_game_that_ignores_credit():
    from protocol.conformance import random_transitions
    from protocol.messages import Bye, Hello
    from protocol.transport import GameChannel
    import numpy as np

    config = short_config(total_frames=300)
    spec = env_spec(config.env)
    endpoint = free_endpoint()
    result: dict = {}
    # Everything is sent before the kit binds (the DEALER queues it), so it all arrives at once,
    # however loaded the machine: straight past the Welcome's credit of 100, never waiting.
    rude = GameChannel(endpoint, "rude")
    rude.send(Hello(game_id="rude", seed=0, config_hash="x", mode="deterministic", env=spec))
    rng = np.random.default_rng(0)
    for seq in range(0, 300, 50):
        batch = random_transitions(spec, "rude", seq, 50, rng, episode_open=seq > 0)
        rude.send(batch)
    rude.send(Bye(game_id="rude", frames=300, episodes=0))
    thread = threading.Thread(target=lambda: result.update(
        checks=check_game(endpoint, spec, 250, 250, 300, timeout=10, hold=0.3, restart=False)))
    thread.start()
    thread.join(30)
    rude.close()
    failed = {c.name for c in result["checks"] if not c.passed}
    assert "§6 the game never sends past its credit" in failed


def _scripted_game(endpoint: str, spec, frames: int, K: int, lag: int, on_time: bool,  # type: ignore[no-untyped-def]
                   stale: bool = False) -> None:
    """A game written from PROTOCOL.md section 6 alone, with either weight schedule, choosing
    every action by argmax (branch 0) of the weights in effect; with ``stale``, broken: it
    keeps acting with the Welcome's weights. It does not reconnect (section 11)."""
    import numpy as np

    from protocol.conformance import random_transitions
    from protocol.messages import Ack, Bye, GetWeights, Hello, WeightsMsg
    from protocol.models import q_values
    from protocol.transport import GameChannel

    channel = GameChannel(endpoint, "game-0")
    try:
        channel.send(Hello(game_id="game-0", seed=0, config_hash="x", mode="deterministic",
                           env=spec))
        welcome = channel.recv(10, "welcome")
        credit, arch = welcome.credit, welcome.arch
        weights = {0: welcome.weights.params}
        rng, seq, waiting, ended = np.random.default_rng(0), 0, None, 0

        def take(msg) -> None:  # type: ignore[no-untyped-def]
            nonlocal credit, waiting
            if isinstance(msg, Ack):
                credit = max(credit, msg.credit)
            elif isinstance(msg, WeightsMsg) and msg.weights.version == waiting:
                weights[waiting], waiting = msg.weights.params, None

        previous = None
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
            batch = random_transitions(spec, "game-0", seq, 50, rng, episode_open=seq > 0)
            effect = max(0, seq // K * K - lag) if seq >= K else 0
            params = weights[0 if stale else effect]
            j = 0
            for i in range(50):  # s_t: the previous frame, or the reset frame (rays: stack 1)
                if batch.episode_start[i]:
                    previous, j = batch.first_frames[j], j + 1
                batch.actions[i] = int(np.argmax(q_values(arch, params, previous[None])[0]))
                previous = batch.frames[i]
            batch.branch[:] = 0
            channel.send(batch)
            seq += 50
            ended += int((batch.terminated | batch.truncated).sum())  # section 4: Bye.episodes
        channel.send(Bye(game_id="game-0", frames=frames, episodes=ended))
        channel.recv(10, "the final ack")
    finally:
        channel.close()


@pytest.mark.parametrize("on_time", [True, False], ids=["asks-on-time", "asks-early"])
def test_the_kit_accepts_both_weight_schedules_of_section_6(on_time: bool) -> None:
    config = short_config(total_frames=1_000)
    spec = env_spec(config.env)
    endpoint, thread, result = _game_checks(config, timeout=10, hold=0.3, restart=False)
    _scripted_game(endpoint, spec, 1_000, 250, 250, on_time)
    thread.join(30)
    checks = result["checks"]
    assert all(c.passed for c in checks), format_checks(checks)
    which = "asks on time" if on_time else "asks early"
    assert any(which in c.name for c in checks)


@pytest.mark.parametrize("broken", ["stale-weights", "no-reconnect", "not-async"])
def test_the_kit_catches_a_game_broken_in_each_new_family(broken: str) -> None:
    config = short_config(total_frames=1_000)
    spec = env_spec(config.env)
    mode = "async" if broken == "not-async" else "deterministic"
    endpoint, thread, result = _game_checks(config, mode, timeout=5, hold=0.3,
                                            restart=broken == "no-reconnect")
    try:
        _scripted_game(endpoint, spec, 1_000, 250, 250, True, stale=broken == "stale-weights")
    except Exception:  # stopped when its learner goes, or waiting for a version never sent
        assert broken in ("no-reconnect", "not-async")
    thread.join(30)
    failed = {c.name for c in result["checks"] if not c.passed}
    expected = {"stale-weights": "§6 it acts on the weights it is served",
                "no-reconnect": "§11 after the learner is lost the game comes back with Hello",
                "not-async": "§6 (async) at every multiple of K it asks for GetWeights"}[broken]
    assert any(name.startswith(expected) for name in failed), failed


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
    assert f"§3 version {PROTOCOL_VERSION - 1} gets Error(bad_version)" in failed
    assert "§3 an ext type gets Error(bad_encoding)" in failed
    assert any("too_large" in name for name in failed) and "§5 Hello gets a Welcome" in failed
    assert "§3 a missing field gets Error(bad_field)" not in failed  # right by accident


def test_a_learner_that_falls_silent_is_a_failed_check_not_a_traceback():
    """It welcomes, then never acks: the kit reports where its script stopped. (Before its
    Hello it answers everything with an Error, so that the kit's first checks go fast.)"""
    import numpy as np

    from protocol.messages import Error, Hello, Transitions, Weights, Welcome, arch_for
    from protocol.models import init_params
    from protocol.transport import LearnerChannel

    config = short_config()
    spec = env_spec(config.env)
    endpoint = free_endpoint()
    channel = LearnerChannel(endpoint)
    stop = threading.Event()

    def silent() -> None:
        arch = arch_for(spec)
        weights = Weights(version=0, arch_name=arch.name,
                          params=init_params(arch, np.random.default_rng(0)))
        while not stop.is_set():
            if channel.poll(0.05):
                identity, msg = channel.recv()
                if isinstance(msg, Hello) and msg.game_id == "conformance":
                    channel.send(identity, Welcome(run_id="silent", arch=arch, weights=weights,
                                                   weight_period=250, weight_lag=250, credit=100))
                elif not isinstance(msg, Transitions):
                    channel.send(identity, Error(code="bad_field", message="no", in_reply_to=""))

    thread = threading.Thread(target=silent)
    thread.start()
    try:
        # Every reply but the missing Acks comes at once: only the last wait runs its course.
        checks = check_learner(endpoint, spec, config_hash(config), timeout=10)
    finally:
        stop.set()
        thread.join(10)
        channel.close()
    last = checks[-1]
    assert not last.passed and last.name.startswith("the learner kept to the protocol")
    assert "PeerTimeout" in last.detail and "§5 Hello gets a Welcome" in {
        c.name for c in checks if c.passed}
