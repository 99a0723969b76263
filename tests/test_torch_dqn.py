"""Torch dueling double DQN: protocol parity, learning, validation, imports. What every backend
must do (targets, sync, determinism, state) is tests/test_backends.py's; the TD targets' torch
twins are held to the numpy reference in tests/test_targets.py."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from learner.backends.torch_dqn import (DQNConfig, TorchDQN, build_network, export_params,
                                        import_params)
from learner.replay import Batch
from protocol.models import ArchSpec, init_params, param_shapes, q_values
from tests.test_backends import params_bytes, random_batch, random_obs

RAYS = ArchSpec("dueling_mlp", (27,), 5, (256, 256))
RAYS_ONE_LAYER = ArchSpec("dueling_mlp", (7,), 3, (16,))
PIXELS = ArchSpec("nature_dueling_cnn", (4, 84, 84), 5)
PAPER = ArchSpec("mnih2013_dueling_cnn", (4, 84, 84), 5)  # the paper's network (Mnih 2013)
ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


# --------------------------------------------------------------------------- protocol parity
@pytest.mark.parametrize("arch", [RAYS, RAYS_ONE_LAYER, PIXELS, PAPER],
                         ids=lambda a: f"{a.name}{a.hidden}")
def test_torch_forward_matches_protocol_numpy_forward(arch: ArchSpec) -> None:
    rng = np.random.default_rng(0)
    params = init_params(arch, rng)
    net = build_network(arch)
    import_params(net, params)
    assert [(k, v.shape) for k, v in export_params(net).items()] == param_shapes(arch)
    obs = random_obs(arch, 16, rng)
    expected = q_values(arch, params, obs)
    with torch.no_grad():
        got = net(torch.from_numpy(obs)).numpy()
    assert got.shape == (16, arch.n_actions) and np.abs(expected).max() > 1e-3  # not trivially 0
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)


def test_initial_weights_are_the_protocol_init_for_the_seed() -> None:
    agent = TorchDQN(RAYS, DQNConfig(), seed=11)
    expected = init_params(RAYS, np.random.default_rng(11))
    assert params_bytes(agent.params()) == params_bytes(expected)
    other = TorchDQN(RAYS, DQNConfig(), seed=12)
    assert params_bytes(other.params()) != params_bytes(expected)


def test_export_import_round_trip() -> None:
    rng = np.random.default_rng(1)
    source = build_network(PIXELS, rng)
    exported = export_params(source)
    assert list(exported) == [name for name, _ in param_shapes(PIXELS)]
    assert all(v.dtype == np.float32 and v.flags.c_contiguous for v in exported.values())
    copy = build_network(PIXELS)  # zeros
    import_params(copy, exported)
    assert params_bytes(export_params(copy)) == params_bytes(exported)
    exported["conv1.weight"][...] = 0.0  # an export is a copy, not a view of live weights
    assert np.abs(export_params(source)["conv1.weight"]).max() > 0
    with pytest.raises(ValueError, match="names"):
        import_params(copy, {k: v for k, v in exported.items() if k != "value.bias"})
    with pytest.raises(ValueError, match="float32"):
        import_params(copy, {**exported, "value.bias": exported["value.bias"].astype(np.float64)})


# --------------------------------------------------------------------------- learning
def test_learns_a_two_state_bandit() -> None:
    arch = ArchSpec("dueling_mlp", (2,), 2, (16,))
    agent = TorchDQN(arch, DQNConfig(reward_scale=1.0), seed=0)
    states = np.eye(2, dtype=np.float32)[np.arange(32) % 2]
    actions = (np.arange(32) // 2) % 2
    rewards = np.where((np.arange(32) % 2) == actions, 1.0, -1.0).astype(np.float32)  # a = s pays
    ones = np.ones(32, np.float32)
    batch = Batch(states, actions, rewards, states, ones, np.zeros(32, np.float32))
    losses = [agent.update(batch)["loss"] for _ in range(200)]
    assert losses[-1] < 0.05 * losses[0]
    q = agent.q_values(np.eye(2, dtype=np.float32))
    assert q.argmax(axis=1).tolist() == [0, 1]
    np.testing.assert_allclose(q, [[1.0, -1.0], [-1.0, 1.0]], atol=0.25)  # lr 1e-3: not all the way


# --------------------------------------------------------------------------- validation, imports
@pytest.mark.parametrize("field, value", [("lr", 0.0), ("gamma", 1.0), ("batch_size", 0),
                                          ("target_update_period", 1.5), ("grad_clip_norm", -1.0),
                                          ("reward_scale", float("nan"))])
def test_config_rejects_bad_values_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        DQNConfig(**{field: value})


def test_update_rejects_a_batch_that_does_not_fit_the_arch() -> None:
    agent = TorchDQN(RAYS, DQNConfig(), seed=0)
    with pytest.raises(ValueError, match="obs"):
        agent.update(random_batch(RAYS_ONE_LAYER, 32, np.random.default_rng(0)))
    bad = random_batch(RAYS, 4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="actions"):
        agent.update(Batch(bad.obs, np.full(4, 5), bad.rewards, bad.next_obs, bad.terminated, bad.truncated))


def test_learner_imports_no_pygame_and_replay_no_torch() -> None:
    code = ("import sys, learner.replay; torch_free = 'torch' not in sys.modules; "
            "import learner.backends.torch_dqn; "
            "print(torch_free, 'pygame' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "False"]
