"""The rays network's no-autograd update (learner/backends/torch_mlp.py) against the autograd
path it replaces: the same float32 numbers, bit for bit, for every option of the target and
the loss, and the same state to resume from."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from learner.backends.torch_dqn import DQNConfig, TorchDQN
from learner.replay import Batch
from protocol.models import ArchSpec

RAYS = ArchSpec("dueling_mlp", (27,), 7, (64, 48))
DEEP = ArchSpec("dueling_mlp", (9,), 3, (16, 16, 8))
QUICK = DQNConfig(al_alpha=0.9, target_update_period=1, target_tau=0.005, policy_net="target")


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def batch(arch: ArchSpec, n: int, rng: np.random.Generator, k_step: bool = False,
          weights: bool = False) -> Batch:
    obs = lambda: rng.normal(size=(n, *arch.in_shape)).astype(np.float32)  # noqa: E731
    return Batch(obs=obs(), actions=rng.integers(0, arch.n_actions, n),
                 rewards=rng.choice(np.array([200.0, -900.0, -1.0], np.float32), n),
                 next_obs=obs(), terminated=(rng.random(n) < 0.2).astype(np.float32),
                 truncated=(rng.random(n) < 0.1).astype(np.float32),
                 discount=(0.99 ** rng.integers(1, 4, n)).astype(np.float32) if k_step else None,
                 weights=rng.uniform(0.2, 1.0, n).astype(np.float32) if weights else None)


def states_equal(a: dict, b: dict) -> list[str]:  # type: ignore[type-arg]
    assert set(a) == set(b)
    return [k for k in a if not np.array_equal(np.asarray(a[k]), np.asarray(b[k]))]


CASES = {
    "quick profile": (RAYS, QUICK, {}),
    "hard sync, squared loss": (RAYS, DQNConfig(target_update_period=7, loss="squared"), {}),
    "clipping binds": (RAYS, dataclasses.replace(QUICK, grad_clip_norm=0.05), {}),
    "munchausen, k-step": (DEEP, DQNConfig(munchausen_tau=0.03, n_step=3), {"k_step": True}),
    "importance weights": (DEEP, dataclasses.replace(QUICK, priority_alpha=0.5),
                           {"weights": True}),
}


@pytest.mark.parametrize("case", CASES, ids=list(CASES))
def test_the_flat_update_gives_the_autograd_paths_numbers_bit_for_bit(case: str) -> None:
    arch, config, options = CASES[case]
    flat, reference = TorchDQN(arch, config, seed=3), TorchDQN(arch, config, seed=3, autograd=True)
    assert flat._flat is not None and reference._flat is None
    rng = np.random.default_rng(0)
    for n in range(40):
        b = batch(arch, 24, rng, **options)
        ours, theirs = flat.update(b), reference.update(b)
        assert ours == theirs, n  # loss, q_mean and grad_norm, exactly
        assert np.array_equal(flat.td_errors, reference.td_errors)
    assert states_equal(flat.state_dict(), reference.state_dict()) == []
    assert flat.params().keys() == reference.params().keys()


def test_a_flat_state_resumes_on_either_path_and_goes_on_identically() -> None:
    rng = np.random.default_rng(1)
    batches = [batch(RAYS, 32, rng) for _ in range(12)]
    first = TorchDQN(RAYS, QUICK, seed=0)
    for b in batches[:6]:
        first.update(b)
    state = first.state_dict()
    resumed = [TorchDQN(RAYS, QUICK, seed=9), TorchDQN(RAYS, QUICK, seed=9, autograd=True)]
    for agent in resumed:
        agent.load_state_dict(state)
    for b in batches[6:]:
        first.update(b)
        for agent in resumed:
            agent.update(b)
    for agent in resumed:
        assert states_equal(agent.state_dict(), first.state_dict()) == []
    with pytest.raises(ValueError, match="shape"):
        TorchDQN(RAYS, QUICK, seed=0).load_state_dict(
            {**state, "adam.fc1.bias.exp_avg": np.zeros(3, np.float32)})


def test_load_params_reaches_the_flat_vectors_the_update_trains() -> None:
    source = TorchDQN(RAYS, QUICK, seed=5)
    agent = TorchDQN(RAYS, QUICK, seed=6)
    agent.load_params(source.params())
    b = batch(RAYS, 32, np.random.default_rng(2))
    assert agent.update(b) == source.update(b)
    assert states_equal(agent.state_dict(), source.state_dict()) == []
