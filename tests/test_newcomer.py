"""Issue 29's newcomer findings: start-up waits that say what they wait for, and how long."""

from __future__ import annotations

import pytest

import game.uplink
from experiment.config import quick_profile
from experiment.keys import KEYS_WAIT
from game.client import HANDSHAKE_WAIT, GameClient
from protocol.transport import PeerTimeout
from experiment.run import free_endpoint


def test_start_up_waits_are_long_enough_for_a_loaded_machine() -> None:
    # Issue 29: "waiting for the learner ... (45 of 60 s)" on a loaded machine; 15 s more and
    # train failed. Minutes, and the same for the keys as for the Welcome.
    assert HANDSHAKE_WAIT >= 180 and KEYS_WAIT == HANDSHAKE_WAIT


def test_a_game_without_its_learner_counts_the_whole_wait_to_the_deadline_it_keeps(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(game.uplink, "WAIT_NOTICE", 0.4)
    config = quick_profile()
    client = GameClient(config.env, config.acting, seed=0, config_hash="x",
                        endpoint=free_endpoint(), handshake_timeout=2.0, progress=False)
    with pytest.raises(PeerTimeout):
        client.run(10)
    lines = [line for line in capsys.readouterr().err.splitlines() if "waiting for" in line]
    assert len(lines) >= 2, lines
    # Every notice names the same total, the one waited; the waited part grows.
    assert all(line.endswith("of 2 s)") for line in lines), lines
    waited = [float(line.rsplit("(", 1)[1].split()[0]) for line in lines]
    assert waited == sorted(waited) and waited[-1] <= 2
