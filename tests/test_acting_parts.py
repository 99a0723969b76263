"""The acting loop's pure parts: the outbox (game/outbox.py) and the networks (game/network.py)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from game.config import EnvConfig, env_spec
from game.network import Expert, Network
from game.outbox import Outbox
from protocol import arch_for
from protocol.checkpoint import CheckpointError, save_weights
from protocol.messages import ProtocolError, Weights
from protocol.models import ArchSpec, init_params, q_values

RAYS, PIXELS = env_spec(EnvConfig()), env_spec(EnvConfig(obs="pixels"))


@pytest.mark.parametrize(("starts", "first_frames"), [
    ((True, False, False, False), [0]),        # an episode starts with the first transition
    ((False, False, True, False), [2]),        # one starts inside the message
    ((True, False, True, True), [0, 2, 3]),    # a one-step episode
    ((False, False, False, False), []),        # none starts here: first_frames is empty
])
@pytest.mark.parametrize("spec", [RAYS, PIXELS], ids=["rays", "pixels"])
def test_a_message_carries_the_first_frame_of_every_episode_it_starts(
        spec, starts: tuple[bool, ...], first_frames: list[int]) -> None:
    obs_shape = spec.obs_shape
    dtype = np.dtype(spec.obs_dtype)
    box = Outbox(spec, "g")
    ends = [*starts[1:], False]  # an episode starts exactly after one ended (here: truncated)
    for i, start in enumerate(starts):
        obs = np.full(obs_shape, 10 * i, dtype)
        if start:
            box.start_episode(obs + 1)  # the episode's first observation
        box.record(obs, actions=i % 7, rewards=-1.0, terminated=False, truncated=ends[i],
                   branch=1, epsilon=0.5, outcome=4 if ends[i] else 0)
    assert len(box) == 4
    msg = box.take(seq=40, blocked_seconds=1.5)
    assert len(box) == 0
    assert (msg.game_id, msg.seq, msg.blocked_seconds) == ("g", 40, 1.5)
    assert msg.episode_start.tolist() == list(starts)
    assert msg.frames.shape == (4, *spec.frame_shape) and msg.frames.dtype == dtype
    assert [int(f.flat[0]) for f in msg.frames] == [0, 10, 20, 30]  # the newest frame of s_{t+1}
    assert msg.first_frames.shape == (len(first_frames), *spec.frame_shape)
    assert [int(f.flat[0]) for f in msg.first_frames] == [10 * i + 1 for i in first_frames]
    assert msg.actions.tolist() == [0, 1, 2, 3] and msg.truncated.tolist() == ends


def test_a_network_is_checked_when_it_arrives_and_acts_as_q_values_does() -> None:
    arch = arch_for(RAYS, hidden=(16, 16))
    params = init_params(arch, np.random.default_rng(0))
    network = Network.arrived(Weights(version=500, arch_name=arch.name, params=params), arch)
    obs = np.random.default_rng(1).random(RAYS.obs_shape, dtype=np.float32)
    assert network.version == 500
    assert network.q_values(obs).tobytes() == q_values(arch, params, obs[None])[0].tobytes()
    other = arch_for(RAYS, hidden=(8,))
    with pytest.raises(ProtocolError, match="Weights.params"):
        Network.arrived(Weights(version=0, arch_name=arch.name, params=params), other)
    cnn = arch_for(PIXELS)
    with pytest.raises(ProtocolError, match="Weights.arch_name"):
        Network.arrived(Weights(version=0, arch_name=cnn.name, params=params), arch)


@pytest.mark.parametrize(("arch", "fits"), [
    (ArchSpec("dueling_mlp", RAYS.obs_shape, 7, (8,)), True),
    (ArchSpec("dueling_mlp", (5,), 7, (8,)), False),                 # other observations
    (ArchSpec("dueling_mlp", RAYS.obs_shape, 5, (8,)), False),       # other actions
])
def test_an_expert_must_fit_the_game(tmp_path, arch: ArchSpec, fits: bool) -> None:
    path = tmp_path / "expert.safetensors"
    save_weights(path, arch, init_params(arch, np.random.default_rng(0)), {})
    if fits:
        expert = Expert.load(str(path), RAYS)
        assert expert.arch == arch and expert.path == str(path)
        return
    with pytest.raises(CheckpointError, match=re.escape(
            f"expert {path} takes {arch.in_shape} -> {arch.n_actions} actions, but this game "
            f"gives {RAYS.obs_shape} and has 7 actions")):
        Expert.load(str(path), RAYS)


def test_the_outbox_records_the_message_s_own_fields_by_name() -> None:
    box = Outbox(RAYS, "g")
    box.start_episode(np.zeros(RAYS.obs_shape, np.float32))
    with pytest.raises(TypeError, match="expected the fields"):
        box.record(np.zeros(RAYS.obs_shape, np.float32), actions=1, rewards=-1.0)


def test_the_learner_keeps_what_each_game_reports_about_itself() -> None:
    from learner.accounting import Accounting
    from protocol.messages import Transitions

    accounting = Accounting(batch_size=4)
    box = Outbox(RAYS, "g")
    box.start_episode(np.zeros(RAYS.obs_shape, np.float32))
    box.record(np.zeros(RAYS.obs_shape, np.float32), actions=1, rewards=-1.0, terminated=False,
               truncated=False, branch=0, epsilon=0.1, outcome=0)
    counters = accounting.game("g")
    assert set(accounting.record(1, 0, 0, 0, 0)["games"]["g"]) == {  # type: ignore[index]
        "frames", "weight_lag", *Transitions.reports()}  # 0 before the game has said
    counters.report(box.take(0, blocked_seconds=2.25))
    assert accounting.record(1, 0, 0, 0, 0)["games"]["g"]["blocked_seconds"] == 2.25  # type: ignore[index]
    again = Accounting(batch_size=4)
    again.load_state(accounting.state(0, 0))
    assert again.game("g").reported == counters.reported
    old = accounting.state(0, 0)
    old["games"] = {"g": [500]}  # type: ignore[index]  # a state from before any report
    again.load_state(old)
    assert again.game("g").served_version == 500
