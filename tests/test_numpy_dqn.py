"""Numpy dueling double DQN: hand-written backward, targets, state, imports. Its parity with
TorchDQN is tests/test_backend_parity.py's, and what every backend must do tests/test_backends.py's.
"""

from __future__ import annotations

import dataclasses

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from learner.backends.numpy_dqn import (NumpyDQN, protocol_views, backward, dueling, flat_layout, forward, huber, squared,
                                        layer_views)
from learner.config import DQNConfig
from learner.replay import Batch
from protocol.models import ArchSpec, init_params, param_shapes, q_values

RAYS = ArchSpec("dueling_mlp", (27,), 7, (256, 256))
SMALL = ArchSpec("dueling_mlp", (5,), 3, (12, 8))
PIXELS = ArchSpec("nature_dueling_cnn", (4, 84, 84), 7)
ROOT = Path(__file__).resolve().parents[1]


def random_batch(arch: ArchSpec, n: int, rng: np.random.Generator) -> Batch:
    d = arch.in_shape[0]
    return Batch(obs=rng.normal(size=(n, d)).astype(np.float32),
                 actions=rng.integers(0, arch.n_actions, n),
                 rewards=rng.choice(np.array([200.0, -900.0, -1.0], np.float32), n),
                 next_obs=rng.normal(size=(n, d)).astype(np.float32),
                 terminated=(rng.random(n) < 0.2).astype(np.float32),
                 truncated=(rng.random(n) < 0.1).astype(np.float32))


def params_bytes(params: dict[str, np.ndarray]) -> list[tuple[str, bytes]]:
    return [(name, value.tobytes()) for name, value in params.items()]


def target_params(agent: NumpyDQN) -> dict[str, np.ndarray]:
    state = agent.state_dict()
    return {name: state[f"target.{name}"] for name, _ in param_shapes(agent.arch)}


# --------------------------------------------------------------------------- the math
@pytest.mark.parametrize("hidden", [(6,), (6, 4)])
def test_backward_matches_finite_differences(hidden: tuple[int, ...]) -> None:
    """The backend's own forward/backward, run in float64 on a tiny net, against central differences."""
    arch = ArchSpec("dueling_mlp", (4,), 3, hidden)
    rng = np.random.default_rng(0)
    flat = np.concatenate([v.ravel() for v in init_params(arch, rng).values()]).astype(np.float64)
    shapes = flat_layout(arch)  # same element count as the protocol layout, other order: irrelevant
    n = 5
    both = rng.normal(size=(2 * n, 4))  # obs rows [:n], next_obs rows [n:] as in update()
    actions = rng.integers(0, 3, n)
    offsets = np.array([-2.5, -0.4, 0.3, 1.7, 0.8])  # both Huber regions (delta 1)

    def loss_of(theta: np.ndarray) -> float:
        layers = layer_views(theta, shapes)
        acts = [np.empty((2 * n, w.shape[0])) for w, _ in layers]
        q = dueling(forward(layers, both, acts))[:n]
        return huber(q[np.arange(n), actions] - targets, 1.0)[0]

    layers = layer_views(flat, shapes)
    acts = [np.empty((2 * n, w.shape[0])) for w, _ in layers]
    q_sa = dueling(forward(layers, both, acts))[np.arange(n), actions]
    targets = q_sa - offsets
    assert (acts[0][:n] == 0).any() and (acts[0][:n] > 0).any()  # the ReLU mask matters
    _, dq_sa = huber(q_sa - targets, 1.0)
    grad = np.zeros_like(flat)
    backward(layers, layer_views(grad, shapes), both, acts, dq_sa, actions)
    eps = 1e-6
    numeric = np.array([(loss_of(flat + eps * e) - loss_of(flat - eps * e)) / (2 * eps)
                        for e in np.eye(flat.size)])
    assert np.abs(grad).max() > 1e-2
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-9)


def test_initial_weights_forward_and_params_follow_the_protocol() -> None:
    agent = NumpyDQN(RAYS, DQNConfig(), seed=11)
    expected = init_params(RAYS, np.random.default_rng(11))
    params = agent.params()
    assert [(k, v.shape) for k, v in params.items()] == param_shapes(RAYS)
    assert params_bytes(params) == params_bytes(expected)
    assert all(v.dtype == np.float32 and v.flags.c_contiguous for v in params.values())
    params["fc1.weight"][:] = 0.0  # a copy: the agent is not changed through it
    assert params_bytes(agent.params()) == params_bytes(expected)
    obs = np.random.default_rng(1).normal(size=(16, 27)).astype(np.float32)
    q = agent.q_values(obs)
    assert q.shape == (16, 7) and q.dtype == np.float32
    np.testing.assert_allclose(q, q_values(RAYS, expected, obs), rtol=0, atol=1e-6)


def test_huber_value_and_gradient_table() -> None:
    diff = np.array([-3.0, -1.0, -0.5, 0.0, 0.25, 2.0], np.float32)
    loss, grad = huber(diff, 1.0)
    expected = np.array([2.5, 0.5, 0.125, 0.0, 0.03125, 1.5]).mean()
    assert loss == pytest.approx(expected, rel=1e-6)
    np.testing.assert_array_equal(grad, np.array([-1.0, -1.0, -0.5, 0.0, 0.25, 1.0], np.float32) / 6)


def test_squared_loss_value_and_gradient_table() -> None:
    diff = np.array([-3.0, -0.5, 0.0, 2.0], np.float32)
    loss, grad = squared(diff)
    assert loss == pytest.approx((9 + 0.25 + 0 + 4) / 4, rel=1e-6)
    np.testing.assert_array_equal(grad, np.array([-6.0, -1.0, 0.0, 4.0], np.float32) / 4)


# --------------------------------------------------------------------------- screened batches
def screened_batch(arch: ArchSpec, params: dict[str, np.ndarray], rng: np.random.Generator,
                   margin: float = 1e-5) -> Batch:
    """A batch with no pre-activation within `margin` of the ReLU kink and no near-tied argmax."""
    while True:
        batch = random_batch(arch, 32, rng)
        x, closest = batch.obs, np.inf
        for i in range(1, len(arch.hidden) + 1):
            z = x @ params[f"fc{i}.weight"].T + params[f"fc{i}.bias"]
            closest, x = min(closest, float(np.abs(z).min())), np.maximum(z, 0)
        q = np.sort(q_values(arch, params, batch.next_obs), axis=1)
        if min(closest, float((q[:, -1] - q[:, -2]).min())) > margin:
            return batch


# --------------------------------------------------------------------------- TD target
def test_double_dqn_target_online_selects_target_evaluates() -> None:
    """The reported loss equals the spec's, computed here from protocol q_values."""
    # rewards scaled to <= 0.9, so most TD errors sit in Huber's quadratic part, where y shows
    config = DQNConfig(reward_scale=0.001, gamma=0.9, target_update_period=1000)
    agent = NumpyDQN(SMALL, config, seed=3)
    other = init_params(SMALL, np.random.default_rng(4))  # a target unlike the online net
    agent.load_state_dict({**agent.state_dict(), **{f"target.{k}": v for k, v in other.items()}})
    online, target = agent.params(), target_params(agent)
    assert params_bytes(target) == params_bytes(other)
    rng = np.random.default_rng(3)
    batch = random_batch(SMALL, 64, rng)
    q_next_online, q_next_target = (q_values(SMALL, p, batch.next_obs) for p in (online, target))
    assert (q_next_online.argmax(1) != q_next_target.argmax(1)).any()  # the choice is visible
    q_sa = q_values(SMALL, online, batch.obs)[np.arange(64), batch.actions]

    def loss_with(next_value: np.ndarray) -> float:
        y = 0.001 * batch.rewards + 0.9 * (1.0 - batch.terminated) * next_value
        return huber(q_sa - y, config.huber_delta)[0]

    double = np.take_along_axis(q_next_target, q_next_online.argmax(1)[:, None], 1)[:, 0]
    expected, vanilla = loss_with(double), loss_with(q_next_target.max(1))
    got = agent.update(batch)["loss"]
    assert got == pytest.approx(expected, rel=1e-5)
    assert abs(vanilla - expected) > 0.01 * expected  # a vanilla-DQN target would have failed


def with_another_target(config: DQNConfig):  # type: ignore[no-untyped-def]
    """A SMALL agent whose target net differs from its online one, their params, a batch of 64."""
    agent = NumpyDQN(SMALL, config, seed=3)
    other = init_params(SMALL, np.random.default_rng(4))
    agent.load_state_dict({**agent.state_dict(), **{f"target.{k}": v for k, v in other.items()}})
    return agent, agent.params(), target_params(agent), random_batch(SMALL, 64,
                                                                     np.random.default_rng(5))


@pytest.mark.parametrize("alpha", [0.5, 0.9])
def test_advantage_learning_target_subtracts_alpha_times_the_target_nets_gap(alpha) -> None:
    """y - alpha (max_b Q_target(s, b) - Q_target(s, a)), from protocol q_values."""
    config = DQNConfig(reward_scale=0.001, gamma=0.9, target_update_period=1000, al_alpha=alpha)
    agent, online, target, batch = with_another_target(config)
    rows = np.arange(64)
    q_next_online, q_next_target = (q_values(SMALL, p, batch.next_obs) for p in (online, target))
    q_target_s = q_values(SMALL, target, batch.obs)
    q_sa = q_values(SMALL, online, batch.obs)[rows, batch.actions]
    double = np.take_along_axis(q_next_target, q_next_online.argmax(1)[:, None], 1)[:, 0]
    y = 0.001 * batch.rewards + 0.9 * (1.0 - batch.terminated) * double
    gap = q_target_s.max(1) - q_target_s[rows, batch.actions]
    assert (gap > 0).sum() > 32  # most sampled actions are not the target's greedy one
    expected = huber(q_sa - (y - alpha * gap), config.huber_delta)[0]
    wrong_sign = huber(q_sa - (y + alpha * gap), config.huber_delta)[0]
    got = agent.update(batch)["loss"]
    assert got == pytest.approx(expected, rel=1e-5)
    assert abs(wrong_sign - expected) > 0.01 * expected


# --------------------------------------------------------------------------- sync, determinism, state
def test_polyak_target_moves_tau_of_the_way_each_period() -> None:
    agent = NumpyDQN(SMALL, DQNConfig(target_update_period=2, target_tau=0.25), seed=0)
    rng = np.random.default_rng(3)
    before = agent._target.copy()
    agent.update(screened_batch(SMALL, agent.params(), rng))
    np.testing.assert_array_equal(agent._target, before)  # not on an off-period update
    agent.update(screened_batch(SMALL, agent.params(), rng))
    np.testing.assert_allclose(agent._target, before + 0.25 * (agent._online - before), atol=1e-7)
    assert not np.array_equal(agent._target, agent._online)


def test_policy_net_target_hands_out_the_averaged_weights() -> None:
    config = DQNConfig(target_update_period=1, target_tau=0.1, policy_net="target")
    agent = NumpyDQN(SMALL, config, seed=0)
    rng = np.random.default_rng(5)
    for _ in range(3):
        agent.update(screened_batch(SMALL, agent.params(), rng))
    assert params_bytes(agent.params()) == params_bytes(target_params(agent))
    online = {k: v.copy() for k, v in protocol_views(agent._layers).items()}
    assert params_bytes(agent.params()) != params_bytes(online)


def test_load_params_checks_them() -> None:
    """(That they set online and target is every backend's test, tests/test_backends.py.)"""
    expert = init_params(SMALL, np.random.default_rng(8))
    student = NumpyDQN(SMALL, DQNConfig(), seed=0)
    bad = [({**expert, "value.bias": np.zeros(2, np.float32)}, "value.bias"),
           ({**expert, "fc1.bias": expert["fc1.bias"].astype(np.float64)}, "fc1.bias"),
           ({**expert, "fc2.weight": np.full((8, 12), np.nan, np.float32)}, "non-finite"),
           ({k: v for k, v in expert.items() if k != "advantage.bias"}, "names")]
    for params, match in bad:
        with pytest.raises(ValueError, match=match):
            student.load_params(params)


def test_a_state_with_adam_steps_that_differ_is_refused() -> None:
    """(That a state resumes exactly is every backend's test, tests/test_backends.py.)"""
    agent = NumpyDQN(SMALL, DQNConfig(target_update_period=4), seed=0)
    for k in range(3):
        agent.update(random_batch(SMALL, 32, np.random.default_rng(k)))
    state = agent.state_dict()
    restored = NumpyDQN(SMALL, DQNConfig(target_update_period=4), seed=99)
    with pytest.raises(ValueError, match="Adam steps"):
        restored.load_state_dict({**state, "adam.fc1.bias.step": np.array(7.0, np.float32)})


# --------------------------------------------------------------------------- validation, imports
def test_rejects_pixels_and_devices_other_than_cpu() -> None:
    with pytest.raises(ValueError, match="dueling_mlp only; use torch-dqn for pixels"):
        NumpyDQN(PIXELS, DQNConfig(), seed=0)
    with pytest.raises(ValueError, match="device.*'cuda'"):
        NumpyDQN(SMALL, DQNConfig(), seed=0, device="cuda")
    assert NumpyDQN(SMALL, DQNConfig(), seed=0, device="auto").device == "cpu"


def test_rejects_batches_and_obs_that_do_not_fit() -> None:
    agent = NumpyDQN(SMALL, DQNConfig(), seed=0)
    with pytest.raises(ValueError, match="obs"):
        agent.update(random_batch(ArchSpec("dueling_mlp", (6,), 3, (12, 8)), 32, np.random.default_rng(0)))
    bad = random_batch(SMALL, 4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="actions"):
        agent.update(Batch(bad.obs, np.full(4, 3), bad.rewards, bad.next_obs, bad.terminated, bad.truncated))
    with pytest.raises(ValueError, match="obs"):
        agent.q_values(np.zeros((2, 5), np.float64))
    assert agent.n_updates == 0


def test_module_imports_no_torch() -> None:
    code = "import sys, learner.backends.numpy_dqn; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False"]


def test_munchausen_target_from_the_target_nets_soft_policy() -> None:
    """r + alpha clip(tau log pi(a|s), l0, 0) + gamma sum pi(a'|s') (Q(s', a') - tau log pi),
    pi = softmax(Q_target / tau), computed here from protocol q_values in float64."""
    tau, alpha, clip = 0.5, 0.9, -1.0
    config = DQNConfig(reward_scale=0.001, gamma=0.9, target_update_period=1000,
                       munchausen_tau=tau, munchausen_alpha=alpha, munchausen_clip=clip)
    agent, online, target, batch = with_another_target(config)
    rows = np.arange(64)

    def log_pi(q: np.ndarray) -> np.ndarray:
        z = q.astype(np.float64) / tau
        return z - np.log(np.exp(z).sum(1, keepdims=True))

    q_s, q_next = (q_values(SMALL, target, o) for o in (batch.obs, batch.next_obs))
    bonus = alpha * np.clip(tau * log_pi(q_s)[rows, batch.actions], clip, 0)
    soft = (np.exp(log_pi(q_next)) * (q_next - tau * log_pi(q_next))).sum(1)
    y = 0.001 * batch.rewards + bonus + 0.9 * (1.0 - batch.terminated) * soft
    assert (bonus < 0).all() and (bonus > clip * alpha).any()  # both sides of the clip matter
    q_sa = q_values(SMALL, online, batch.obs)[rows, batch.actions]
    expected = huber(q_sa - y, config.huber_delta)[0]
    no_bonus = huber(q_sa - (y - bonus), config.huber_delta)[0]
    assert agent.update(batch)["loss"] == pytest.approx(expected, rel=1e-5)
    assert abs(no_bonus - expected) > 1e-3 * expected  # 100x the tolerance above


def test_k_step_discount_replaces_gamma_per_transition() -> None:
    """With Batch.discount, y = r + discount (1 - terminated) Q_target(s', argmax Q_online)."""
    config = DQNConfig(reward_scale=0.001, gamma=0.9, target_update_period=1000)
    agent = NumpyDQN(SMALL, config, seed=3)
    online, target = agent.params(), target_params(agent)
    batch = random_batch(SMALL, 64, np.random.default_rng(6))
    discount = (0.9 ** np.random.default_rng(7).integers(1, 6, 64)).astype(np.float32)
    rows = np.arange(64)
    q_next_online, q_next_target = (q_values(SMALL, p, batch.next_obs) for p in (online, target))
    double = np.take_along_axis(q_next_target, q_next_online.argmax(1)[:, None], 1)[:, 0]
    q_sa = q_values(SMALL, online, batch.obs)[rows, batch.actions]
    y = 0.001 * batch.rewards + discount * (1.0 - batch.terminated) * double
    one_step = 0.001 * batch.rewards + 0.9 * (1.0 - batch.terminated) * double
    expected = huber(q_sa - y, config.huber_delta)[0]
    got = agent.update(dataclasses.replace(batch, discount=discount))["loss"]
    assert got == pytest.approx(expected, rel=1e-5)
    assert abs(huber(q_sa - one_step, config.huber_delta)[0] - expected) > 0.01 * expected


@pytest.mark.parametrize("field, value", [("n_step", 0), ("n_step", 101), ("n_step", 2.0),
                                          ("munchausen_tau", -0.1), ("munchausen_alpha", 1.5),
                                          ("munchausen_clip", 0.0)])
def test_new_target_options_are_validated(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        DQNConfig(**{field: value})
    with pytest.raises(ValueError, match="al_alpha"):
        DQNConfig(munchausen_tau=0.03, al_alpha=0.9)


@pytest.mark.parametrize("loss", ["huber", "squared"])
def test_importance_weights_weigh_each_samples_loss(loss: str) -> None:
    """loss = mean_B w_i l_i, and td_errors = |Q(s, a) - y| of the batch."""
    config = DQNConfig(reward_scale=0.001, gamma=0.9, target_update_period=1000, loss=loss)
    agent = NumpyDQN(SMALL, config, seed=3)
    online, target = agent.params(), target_params(agent)
    batch = random_batch(SMALL, 64, np.random.default_rng(8))
    weights = np.random.default_rng(9).uniform(0.0, 1.0, 64).astype(np.float32)
    rows = np.arange(64)
    q_next_online, q_next_target = (q_values(SMALL, p, batch.next_obs) for p in (online, target))
    double = np.take_along_axis(q_next_target, q_next_online.argmax(1)[:, None], 1)[:, 0]
    y = 0.001 * batch.rewards + 0.9 * (1.0 - batch.terminated) * double
    diff = q_values(SMALL, online, batch.obs)[rows, batch.actions] - y
    each = diff ** 2 if loss == "squared" else np.where(np.abs(diff) < 1, 0.5 * diff ** 2,
                                                        np.abs(diff) - 0.5)
    got = agent.update(dataclasses.replace(batch, weights=weights))["loss"]
    assert got == pytest.approx(float((weights * each).mean()), rel=1e-5)
    assert abs(got - float(each.mean())) > 0.05 * got
    np.testing.assert_allclose(agent.td_errors, np.abs(diff), rtol=1e-5, atol=1e-7)
