"""Torch dueling double DQN: protocol parity, TD targets, learning, determinism, checkpoints."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file

from learner.backends.torch_dqn import (DQNConfig, TorchDQN, build_network, export_params,
                                        import_params, td_target)
from learner.replay import Batch
from learner.targets import td_target as td_target_numpy
from protocol.models import ArchSpec, init_params, param_shapes, q_values

RAYS = ArchSpec("dueling_mlp", (27,), 5, (256, 256))
RAYS_ONE_LAYER = ArchSpec("dueling_mlp", (7,), 3, (16,))
PIXELS = ArchSpec("nature_dueling_cnn", (4, 84, 84), 5)
PAPER = ArchSpec("mnih2013_dueling_cnn", (4, 84, 84), 5)  # the paper's network (Mnih 2013)
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """Tiny nets gain nothing from threads, and on a busy 2-core runner torch's spinning
    worker threads made a 200-update test 10x slower; restore the caller's setting after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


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


# --------------------------------------------------------------------------- TD target
TD_TABLE = [  # reward, next_q_online, next_q_target, terminated, truncated, target (gamma 0.5)
    (1.0, [0.0, 5.0], [7.0, 3.0], 0.0, 0.0, 2.5),    # online argmax a=1, valued by target: 3
    (1.0, [0.0, 5.0], [7.0, 3.0], 1.0, 0.0, 1.0),    # terminated: no bootstrap
    (1.0, [0.0, 5.0], [7.0, 3.0], 0.0, 1.0, 2.5),    # truncated: still bootstraps
    (-2.0, [4.0, 1.0], [2.0, 9.0], 0.0, 1.0, -1.0),  # truncated, a=0 picked although target(1)=9
]


@pytest.mark.parametrize("reward, online, target, terminated, truncated, expected", TD_TABLE)
def test_td_target_terminated_stops_bootstrap_truncated_does_not(
        reward: float, online: list[float], target: list[float], terminated: float,
        truncated: float, expected: float) -> None:
    del truncated  # the point: the target has no truncated input at all
    y = td_target(torch.tensor([reward]), torch.tensor([online]), torch.tensor([target]),
                  torch.tensor([terminated]), 0.5)
    assert y.tolist() == [expected]


def test_td_target_torch_matches_numpy_reference() -> None:
    rng = np.random.default_rng(2)
    r, qo, qt = rng.normal(size=64), rng.normal(size=(64, 5)), rng.normal(size=(64, 5))
    term = (rng.random(64) < 0.3).astype(np.float64)
    got = td_target(*(torch.from_numpy(a) for a in (r, qo, qt, term)), 0.99).numpy()
    np.testing.assert_allclose(got, td_target_numpy(r, qo, qt, term, 0.99), rtol=1e-12)


def test_update_uses_terminated_and_ignores_truncated() -> None:
    rng = np.random.default_rng(3)
    base = random_batch(RAYS, 32, rng)
    flags = {"none": (0.0, 0.0), "truncated": (0.0, 1.0), "terminated": (1.0, 0.0)}
    losses = {}
    for name, (term, trunc) in flags.items():
        agent = TorchDQN(RAYS, DQNConfig(reward_scale=1.0), seed=0)
        batch = Batch(base.obs, base.actions, base.rewards, base.next_obs,
                      np.full(32, term, np.float32), np.full(32, trunc, np.float32))
        losses[name] = agent.update(batch)["loss"]
    assert losses["truncated"] == losses["none"] != losses["terminated"]


def test_rewards_are_scaled_before_the_target() -> None:
    batch = random_batch(RAYS, 32, np.random.default_rng(5))
    pre_scaled = Batch(batch.obs, batch.actions, batch.rewards * np.float32(0.01), batch.next_obs,
                       batch.terminated, batch.truncated)
    scaled = TorchDQN(RAYS, DQNConfig(reward_scale=0.01), seed=0).update(batch)
    unscaled = TorchDQN(RAYS, DQNConfig(reward_scale=1.0), seed=0).update(pre_scaled)
    assert scaled["loss"] == pytest.approx(unscaled["loss"], rel=1e-6)
    assert scaled["q_mean"] == pytest.approx(100.0 * unscaled["q_mean"], rel=1e-6)  # reward units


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


def test_bootstraps_through_the_target_network() -> None:
    """s0 -> s1 pays 0 and continues (truncated, so still bootstrapped); s1 -> end pays 1."""
    arch = ArchSpec("dueling_mlp", (2,), 1, (16,))
    config = DQNConfig(reward_scale=1.0, gamma=0.9, target_update_period=10)
    agent = TorchDQN(arch, config, seed=0)
    eye = np.eye(2, dtype=np.float32)
    first = np.arange(32) % 2 == 0
    batch = Batch(eye[np.where(first, 0, 1)], np.zeros(32, np.int64),
                  np.where(first, 0.0, 1.0).astype(np.float32), eye[np.ones(32, np.int64)],
                  np.where(first, 0.0, 1.0).astype(np.float32), first.astype(np.float32))
    for _ in range(400):
        agent.update(batch)
    np.testing.assert_allclose(agent.q_values(eye)[:, 0], [0.9, 1.0], atol=0.05)


# --------------------------------------------------------------------------- determinism, state
@pytest.mark.parametrize("arch", [RAYS, PIXELS, PAPER], ids=lambda a: a.name)
def test_same_seed_same_batches_bit_identical(arch: ArchSpec) -> None:
    config = DQNConfig(target_update_period=2)
    batches = [random_batch(arch, 32, np.random.default_rng(k)) for k in range(5)]
    global_rng = torch.random.get_rng_state()
    agents = [TorchDQN(arch, config, seed=5) for _ in range(2)]
    for batch in batches:
        stats = [agent.update(batch) for agent in agents]
        assert stats[0] == stats[1]
    assert params_bytes(agents[0].params()) == params_bytes(agents[1].params())
    assert params_bytes(export_params(agents[0].target)) == params_bytes(export_params(agents[1].target))
    assert torch.equal(global_rng, torch.random.get_rng_state())  # randomness stays injected


def test_target_syncs_every_period() -> None:
    agent = TorchDQN(RAYS, DQNConfig(target_update_period=3), seed=0)
    rng = np.random.default_rng(4)
    start = params_bytes(export_params(agent.target))
    for n in range(1, 7):
        agent.update(random_batch(RAYS, 32, rng))
        target = params_bytes(export_params(agent.target))
        assert (target == params_bytes(agent.params())) == (n % 3 == 0)
        assert (target == start) == (n < 3)
    assert agent.n_updates == 6


@pytest.mark.parametrize("arch", [RAYS, PAPER], ids=lambda a: a.name)
def test_state_dict_round_trip_resumes_identically(tmp_path: Path, arch: ArchSpec) -> None:
    config = DQNConfig(target_update_period=4)
    batches = [random_batch(arch, 32, np.random.default_rng(k)) for k in range(6)]
    original = TorchDQN(arch, config, seed=0)
    for batch in batches[:3]:
        original.update(batch)
    state = original.state_dict()
    arrays = {k: v for k, v in state.items() if isinstance(v, np.ndarray)}
    assert set(state) - set(arrays) == {"n_updates"}
    save_file(arrays, str(tmp_path / "dqn.safetensors"))  # no pickle anywhere
    restored = TorchDQN(arch, config, seed=99)
    restored.load_state_dict({**load_file(str(tmp_path / "dqn.safetensors")), "n_updates": state["n_updates"]})
    for batch in batches[3:]:  # crosses a target sync at update 4
        assert original.update(batch) == restored.update(batch)
    assert params_bytes(original.params()) == params_bytes(restored.params())
    assert params_bytes(export_params(original.target)) == params_bytes(export_params(restored.target))
    assert restored.n_updates == 6
    with pytest.raises(ValueError, match="missing"):
        restored.load_state_dict({k: v for k, v in state.items() if k != "n_updates"})


def test_load_params_sets_online_and_target() -> None:
    expert = init_params(RAYS, np.random.default_rng(8))
    student = TorchDQN(RAYS, DQNConfig(), seed=0)
    student.load_params(expert)
    assert params_bytes(student.params()) == params_bytes(expert)
    assert params_bytes(export_params(student.target)) == params_bytes(expert)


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
