"""What every learner backend must do (``learner.backends.Backend``), one test body each,
parametrised over the shipped backends: the TD target's terminal and truncated steps, rewards
scaled before the target, bootstrapping through the target network, the target's sync, bit-equal
runs from one seed with no global randomness, weights loaded into online and target, a state
that resumes exactly, and a non-finite update that changes nothing. What is one backend's own
(numpy's hand-written backward, torch's pixel networks and devices) is in test_numpy_dqn.py and
test_torch_dqn.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from learner.backends import BACKENDS, Backend, NonFiniteUpdate, make_backend
from learner.backends.numpy_dqn import huber
from learner.config import DQNConfig
from learner.replay import Batch
from protocol.models import ArchSpec, init_params, param_shapes

RAYS = ArchSpec("dueling_mlp", (27,), 7, (256, 256))
SMALL = ArchSpec("dueling_mlp", (5,), 3, (12, 8))
PIXELS = ArchSpec("nature_dueling_cnn", (4, 84, 84), 5)
PAPER = ArchSpec("mnih2013_dueling_cnn", (4, 84, 84), 5)  # the paper's network (Mnih 2013)
NAMES = sorted(BACKENDS)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def backend(name: str, arch: ArchSpec, config: DQNConfig, seed: int = 0) -> Backend:
    if name.startswith("torch"):
        pytest.importorskip("torch")
    return make_backend(name, arch, config, seed=seed, device="cpu")


def random_obs(arch: ArchSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    if arch.is_cnn:
        return rng.integers(0, 256, (n, *arch.in_shape), dtype=np.uint8)
    return rng.normal(size=(n, *arch.in_shape)).astype(np.float32)


def random_batch(arch: ArchSpec, n: int, rng: np.random.Generator) -> Batch:
    return Batch(obs=random_obs(arch, n, rng), actions=rng.integers(0, arch.n_actions, n),
                 rewards=rng.choice(np.array([200.0, -900.0, -1.0], np.float32), n),
                 next_obs=random_obs(arch, n, rng),
                 terminated=(rng.random(n) < 0.2).astype(np.float32),
                 truncated=(rng.random(n) < 0.1).astype(np.float32))


def params_bytes(params: dict[str, np.ndarray]) -> list[tuple[str, bytes]]:
    return [(name, value.tobytes()) for name, value in params.items()]


def target_params(agent: Backend) -> dict[str, np.ndarray]:
    """The target network's weights, from the state every backend writes (``target.NAME``)."""
    state = agent.state_dict()
    return {name: np.asarray(state[f"target.{name}"]) for name, _ in param_shapes(agent.arch)}


# --------------------------------------------------------------------------- the target
@pytest.mark.parametrize("name", NAMES)
def test_terminated_stops_bootstrap_truncated_does_not(name: str) -> None:
    base = random_batch(SMALL, 32, np.random.default_rng(4))
    flags = {"none": (0.0, 0.0), "truncated": (0.0, 1.0), "terminated": (1.0, 0.0)}
    losses = {}
    for case, (term, trunc) in flags.items():
        agent = backend(name, SMALL, DQNConfig(reward_scale=1.0))
        q_sa = agent.q_values(base.obs)[np.arange(32), base.actions]
        losses[case] = agent.update(Batch(base.obs, base.actions, base.rewards, base.next_obs,
                                          np.full(32, term, np.float32),
                                          np.full(32, trunc, np.float32)))["loss"]
    assert losses["truncated"] == losses["none"] != losses["terminated"]
    # A terminal step's target is its reward alone.
    assert losses["terminated"] == pytest.approx(huber(q_sa - base.rewards, 1.0)[0], rel=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_rewards_are_scaled_before_the_target(name: str) -> None:
    batch = random_batch(RAYS, 32, np.random.default_rng(5))
    pre_scaled = Batch(batch.obs, batch.actions, batch.rewards * np.float32(0.01), batch.next_obs,
                       batch.terminated, batch.truncated)
    scaled = backend(name, RAYS, DQNConfig(reward_scale=0.01)).update(batch)
    unscaled = backend(name, RAYS, DQNConfig(reward_scale=1.0)).update(pre_scaled)
    assert scaled["loss"] == pytest.approx(unscaled["loss"], rel=1e-6)
    assert scaled["q_mean"] == pytest.approx(100.0 * unscaled["q_mean"], rel=1e-6)  # reward units


@pytest.mark.parametrize("name", NAMES)
def test_bootstraps_through_the_target_network(name: str) -> None:
    """s0 -> s1 pays 0 and continues (truncated, so still bootstrapped); s1 -> end pays 1:
    Q = (0.9, 1)."""
    arch = ArchSpec("dueling_mlp", (2,), 1, (16,))
    agent = backend(name, arch, DQNConfig(reward_scale=1.0, gamma=0.9, target_update_period=10))
    eye = np.eye(2, dtype=np.float32)
    first = np.arange(32) % 2 == 0
    batch = Batch(eye[np.where(first, 0, 1)], np.zeros(32, np.int64),
                  np.where(first, 0.0, 1.0).astype(np.float32), eye[np.ones(32, np.int64)],
                  np.where(first, 0.0, 1.0).astype(np.float32), first.astype(np.float32))
    for _ in range(400):
        agent.update(batch)
    np.testing.assert_allclose(agent.q_values(eye)[:, 0], [0.9, 1.0], atol=0.05)


# --------------------------------------------------------------------------- sync, determinism
@pytest.mark.parametrize("name", NAMES)
def test_target_syncs_every_period(name: str) -> None:
    agent = backend(name, SMALL, DQNConfig(target_update_period=3))
    rng = np.random.default_rng(4)
    start = params_bytes(target_params(agent))
    for n in range(1, 7):
        agent.update(random_batch(SMALL, 32, rng))
        target = params_bytes(target_params(agent))
        assert (target == params_bytes(agent.params())) == (n % 3 == 0)
        assert (target == start) == (n < 3)
    assert agent.n_updates == 6


@pytest.mark.parametrize("name, arch", [("numpy-dqn", RAYS), ("torch-dqn", RAYS),
                                        ("torch-dqn", PIXELS), ("torch-dqn", PAPER)],
                         ids=lambda x: getattr(x, "name", x))
def test_same_seed_same_batches_bit_identical(name: str, arch: ArchSpec) -> None:
    config = DQNConfig(target_update_period=2)
    batches = [random_batch(arch, 32, np.random.default_rng(k)) for k in range(5)]
    global_numpy = np.random.get_state()[1].copy()
    torch = pytest.importorskip("torch") if name.startswith("torch") else None
    global_torch = torch.random.get_rng_state() if torch else None
    agents = [backend(name, arch, config, seed=5) for _ in range(2)]
    for batch in batches:
        stats = [agent.update(batch) for agent in agents]
        assert stats[0] == stats[1]
    assert params_bytes(agents[0].params()) == params_bytes(agents[1].params())
    assert params_bytes(target_params(agents[0])) == params_bytes(target_params(agents[1]))
    other = backend(name, arch, config, seed=6)
    assert params_bytes(other.params()) != params_bytes(backend(name, arch, config, 5).params())
    # Randomness stays injected: no global generator was drawn from.
    assert np.array_equal(np.random.get_state()[1], global_numpy)
    if torch:
        assert torch.equal(global_torch, torch.random.get_rng_state())


# --------------------------------------------------------------------------- weights and state
@pytest.mark.parametrize("name", NAMES)
def test_load_params_sets_online_and_target(name: str) -> None:
    expert = init_params(SMALL, np.random.default_rng(8))
    student = backend(name, SMALL, DQNConfig())
    student.load_params(expert)
    assert params_bytes(student.params()) == params_bytes(expert)
    assert params_bytes(target_params(student)) == params_bytes(expert)


@pytest.mark.parametrize("name, arch", [("numpy-dqn", SMALL), ("torch-dqn", RAYS),
                                        ("torch-dqn", PAPER)],
                         ids=lambda x: getattr(x, "name", x))
def test_state_dict_round_trip_resumes_identically(tmp_path: Path, name: str,
                                                   arch: ArchSpec) -> None:
    config = DQNConfig(target_update_period=4)
    batches = [random_batch(arch, 32, np.random.default_rng(k)) for k in range(6)]
    original = backend(name, arch, config, seed=0)
    for batch in batches[:3]:
        original.update(batch)
    state = original.state_dict()
    arrays = {k: v for k, v in state.items() if isinstance(v, np.ndarray)}
    assert set(state) - set(arrays) == {"n_updates"}
    save_file(arrays, str(tmp_path / "dqn.safetensors"))  # no pickle anywhere
    restored = backend(name, arch, config, seed=99)
    restored.load_state_dict({**load_file(str(tmp_path / "dqn.safetensors")),
                              "n_updates": state["n_updates"]})
    for batch in batches[3:]:  # crosses a target sync at update 4
        assert original.update(batch) == restored.update(batch)
    assert params_bytes(original.params()) == params_bytes(restored.params())
    assert params_bytes(target_params(original)) == params_bytes(target_params(restored))
    assert restored.n_updates == 6
    with pytest.raises(ValueError, match="missing"):
        restored.load_state_dict({k: v for k, v in state.items() if k != "n_updates"})


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("poison", ["inf reward", "nan observation"])
def test_a_non_finite_update_changes_nothing_and_says_so(name: str, poison: str) -> None:
    config = DQNConfig(target_update_period=1, target_tau=0.5)  # a target step would show too
    agent = backend(name, RAYS, config, seed=0)
    twin = backend(name, RAYS, config, seed=0)
    rng = np.random.default_rng(3)
    good = [random_batch(RAYS, 32, rng) for _ in range(3)]
    for batch in good[:2]:
        agent.update(batch), twin.update(batch)
    bad = random_batch(RAYS, 32, rng)
    if poison == "inf reward":
        bad.rewards[5] = np.inf
    else:
        bad.obs[7, 2] = np.nan
    before = agent.state_dict()
    with pytest.raises(NonFiniteUpdate, match="update 3: the loss .* not finite; it was not applied"):
        agent.update(bad)
    after = agent.state_dict()
    assert after.keys() == before.keys() and agent.n_updates == 2
    for key in before:
        assert np.array_equal(np.asarray(after[key]), np.asarray(before[key])), key
    assert agent.update(good[2]) == twin.update(good[2])  # it goes on as if nothing happened
