"""Security (protocol/security.py): loopback by default, CURVE keys or --insecure beyond it, a ZAP
allow-list of game keys, and a refused game told so at once."""

from __future__ import annotations

import stat
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from experiment.runs.run import free_endpoint
from launch import cli
from protocol.messages import GetWeights, Weights, WeightsMsg
from protocol.models import ArchSpec, init_params
from protocol.monitor import HandshakeRefused
from protocol.security import (
    ClientKeys, Security, ServerKeys, load_public, write_key_pair,
)
from protocol.transport import GameChannel, LearnerChannel

ARCH = ArchSpec(name="dueling_mlp", in_shape=(26,), n_actions=7, hidden=(256, 256))


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    """A learner pair, an allowed game pair (in games/) and an unknown game pair (in other/)."""
    root = tmp_path_factory.mktemp("keys")
    return {"learner": write_key_pair(root, "learner"),
            "game": write_key_pair(root / "games", "game-0"),
            "other": write_key_pair(root / "other", "intruder"),
            "games_dir": root / "games"}


@pytest.fixture()
def learner(keys):
    public, secret = keys["learner"]
    channel = LearnerChannel(free_endpoint(),
                             security=Security(ServerKeys(secret, (keys["games_dir"],))))
    yield channel
    channel.close()


def _game(learner, secret: Path | None, server_public: Path | None) -> GameChannel:
    security = Security(ClientKeys(secret, server_public)) if secret else None
    return GameChannel(learner.endpoint, "game-0", security=security)


def _refused(learner, game, match: str) -> None:
    """``game`` sends a message and is refused at once; the learner never sees the message."""
    started = time.monotonic()
    with pytest.raises(HandshakeRefused, match=match):
        game.send(GetWeights(version=-1))  # may already know that it is refused
        game.recv(10, "weights")
    assert time.monotonic() - started < 5  # not the timeout
    assert not learner.poll(0.3)


# ------------------------------------------------------------------------------- key files
def test_key_pair_has_a_private_secret_and_is_never_overwritten(tmp_path):
    public, secret = write_key_pair(tmp_path / "k", "learner")
    assert (public.name, secret.name) == ("learner.key", "learner.key_secret")
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert "secret-key" not in public.read_text() and "secret-key" in secret.read_text()
    key = load_public(public)
    with pytest.raises(FileExistsError, match="--force"):
        write_key_pair(tmp_path / "k", "learner")
    assert load_public(public) == key
    write_key_pair(tmp_path / "k", "learner", force=True)
    assert load_public(public) != key and stat.S_IMODE(secret.stat().st_mode) == 0o600


def test_keys_command_writes_a_pair_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "keys"
    result = CliRunner().invoke(cli, ["keys", "--out", str(out), "--name", "game-0"])
    assert result.exit_code == 0, result.output
    assert str(out / "game-0.key") in result.output and "--server-key" in result.output
    assert stat.S_IMODE((out / "game-0.key_secret").stat().st_mode) == 0o600
    again = CliRunner().invoke(cli, ["keys", "--out", str(out), "--name", "game-0"])
    assert again.exit_code == 1 and "already exist" in again.output and "--force" in again.output
    assert len(again.output.strip().splitlines()) == 1
    forced = CliRunner().invoke(cli, ["keys", "--out", str(out), "--name", "game-0", "--force"])
    assert forced.exit_code == 0


# ------------------------------------------------------------------------------- handshakes
def test_an_allowed_game_exchanges_messages_over_curve(keys, learner):
    game = _game(learner, keys["game"][1], keys["learner"][0])
    try:
        game.send(GetWeights(version=-1))
        assert learner.poll(5)
        identity, msg = learner.recv()
        assert identity == b"game-0" and isinstance(msg, GetWeights)
        params = init_params(ARCH, np.random.default_rng(0))  # a Welcome's size: ~73k floats
        assert learner.send(identity, WeightsMsg(weights=Weights(version=0, arch_name=ARCH.name,
                                                                 params=params)))
        reply = game.recv(5, "weights")
        assert isinstance(reply, WeightsMsg)
        assert all(np.array_equal(reply.weights.params[k], v) for k, v in params.items())
    finally:
        game.close()


def test_a_game_whose_key_is_not_allowed_is_refused_at_once(keys, learner, capfd):
    game = _game(learner, keys["other"][1], keys["learner"][0])
    try:
        _refused(learner, game, "not allowed.*intruder.key.*--allow-keys")
    finally:
        game.close()
    assert "refused a game whose public key" in capfd.readouterr().err


def test_a_plain_game_is_refused_by_a_curve_learner(keys, learner):
    game = _game(learner, None, None)
    try:
        _refused(learner, game, "requires CURVE keys.*--server-key")
    finally:
        game.close()


def test_a_game_with_the_wrong_learner_key_cannot_connect(keys, learner):
    game = _game(learner, keys["game"][1], keys["other"][0])  # not the learner's public key
    try:
        _refused(learner, game, "check that --server-key")
    finally:
        game.close()


def test_closing_a_curve_learner_stops_its_authenticator(keys):
    before = threading.active_count()
    channel = LearnerChannel(free_endpoint(), security=Security(
        ServerKeys(keys["learner"][1], (keys["game"][0],))))
    # The authenticator and the connection gate (protocol/gate.py): both stop on close.
    assert threading.active_count() == before + 2
    channel.close()
    assert threading.active_count() == before


# ------------------------------------------------------------------------------- exposure
def _any_address() -> str:
    return free_endpoint().replace("127.0.0.1", "0.0.0.0")


def test_binding_beyond_loopback_needs_keys_or_insecure(capsys):
    endpoint = _any_address()
    with pytest.raises(ValueError, match="needs CURVE keys.*launch.py keys.*--insecure"):
        LearnerChannel(endpoint)
    with pytest.raises(ValueError, match="needs CURVE keys.*--server-key"):
        GameChannel("tcp://192.0.2.1:5555", "game-0")
    assert capsys.readouterr().err == ""
    channel = LearnerChannel(endpoint, security=Security(insecure=True))
    channel.close()
    assert "warning: binding" in capsys.readouterr().err
    game = GameChannel("tcp://192.0.2.1:5555", "game-0", security=Security(insecure=True))
    game.close()
    assert "warning: connecting" in capsys.readouterr().err


def test_keys_also_allow_binding_beyond_loopback(keys, capsys):
    channel = LearnerChannel(_any_address(), security=Security(
        ServerKeys(keys["learner"][1], (keys["games_dir"],))))
    channel.close()
    assert "warning" not in capsys.readouterr().err


def test_the_cli_refuses_a_public_bind_without_keys_in_one_line():
    result = CliRunner().invoke(cli, ["learner", "--endpoint", _any_address(), "--no-progress"])
    assert result.exit_code == 1
    assert result.output.startswith("error: learner:") and "--insecure" in result.output
    assert len(result.output.strip().splitlines()) == 1
    half = CliRunner().invoke(cli, ["game", "--keys", __file__])
    assert half.exit_code != 0 and "--keys needs --server-key" in half.output


def test_nothing_is_loaded_with_pickle_or_anything_else_that_runs_code():
    """No file or message of ours goes through pickle, torch.load, numpy's pickle path or eval."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    banned = re.compile(r"\bimport pickle\b|\bfrom pickle\b|torch\.load\(|allow_pickle\s*=\s*True"
                        r"|\bpickle\.loads?\(|\beval\(|\bexec\(|\bmarshal\.|\bshelve\b|dill\b")
    sources = [p for folder in ("game", "learner", "protocol", "experiment", "benchmarks")
               for p in (root / folder).rglob("*.py")] + [root / "launch.py"]
    offenders = [f"{p.relative_to(root)}:{i}" for p in sources
                 for i, line in enumerate(p.read_text().splitlines(), 1) if banned.search(line)]
    assert len(sources) > 40 and offenders == []
