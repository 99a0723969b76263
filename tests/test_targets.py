"""The TD targets (learner/targets.py, the numpy reference numpy-dqn trains with) and their torch
twins (learner/backends/torch_targets.py, which both torch-dqn paths train with): one table of
exact cases, run through each, and the twins held to the reference on random inputs. The table
and the reference are the definition; a twin has no copy of either, only this test."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from learner import targets

TD_TABLE = [  # reward, next_q_online, next_q_target, terminated, truncated, target (gamma 0.5)
    (1.0, [0.0, 5.0], [7.0, 3.0], 0.0, 0.0, 2.5),    # online argmax a=1, valued by target: 3
    (1.0, [0.0, 5.0], [7.0, 3.0], 1.0, 0.0, 1.0),    # terminated: no bootstrap
    (1.0, [0.0, 5.0], [7.0, 3.0], 0.0, 1.0, 2.5),    # truncated: still bootstraps
    (-2.0, [4.0, 1.0], [2.0, 9.0], 0.0, 1.0, -1.0),  # truncated, a=0 picked although target(1)=9
]


def _torch_targets():  # type: ignore[no-untyped-def]
    pytest.importorskip("torch")
    from learner.backends import torch_targets

    return torch_targets


def _numpy_td(*arrays: np.ndarray, gamma: float) -> np.ndarray:
    y = targets.td_target(*(a.astype(np.float32) for a in arrays), gamma)
    assert y.dtype == np.float32  # float32 in, float32 out: what the backend trains on
    return y


def _torch_td(*arrays: np.ndarray, gamma: float) -> np.ndarray:
    import torch

    tensors = (torch.from_numpy(a.astype(np.float32)) for a in arrays)
    return _torch_targets().td_target(*tensors, gamma).numpy()


TD_IMPLEMENTATIONS: dict[str, Callable[..., np.ndarray]] = {"numpy reference": _numpy_td,
                                                           "torch twin": _torch_td}


@pytest.mark.parametrize("implementation", list(TD_IMPLEMENTATIONS))
@pytest.mark.parametrize("reward, online, target, terminated, truncated, expected", TD_TABLE)
def test_td_target_terminated_stops_bootstrap_truncated_does_not(
        implementation: str, reward: float, online: list[float], target: list[float],
        terminated: float, truncated: float, expected: float) -> None:
    del truncated  # the point: the target has no truncated input at all
    y = TD_IMPLEMENTATIONS[implementation](np.array([reward]), np.array([online]),
                                           np.array([target]), np.array([terminated]), gamma=0.5)
    assert y.tolist() == [expected]


def _random_inputs(seed: int, n: int = 64, actions: int = 5) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"rewards": rng.normal(size=n), "next_q_online": rng.normal(size=(n, actions)),
            "next_q_target": rng.normal(size=(n, actions)),
            "q_target_s": rng.normal(size=(n, actions)),
            "actions": rng.integers(0, actions, n),
            "terminated": (rng.random(n) < 0.3).astype(np.float64),
            "discount": 0.99 ** rng.integers(1, 4, n).astype(np.float64)}  # k-step gamma^k


@pytest.mark.parametrize("gamma", ["one number", "per transition"])
def test_td_target_torch_twin_is_the_numpy_reference(gamma: str) -> None:
    import torch

    x = _random_inputs(2)
    g = 0.99 if gamma == "one number" else x["discount"]
    names = ("rewards", "next_q_online", "next_q_target", "terminated")
    got = _torch_targets().td_target(*(torch.from_numpy(x[k]) for k in names),
                                     g if gamma == "one number" else torch.from_numpy(g))
    np.testing.assert_allclose(got.numpy(), targets.td_target(*(x[k] for k in names), g),
                               rtol=1e-12)


@pytest.mark.parametrize("gamma", ["one number", "per transition"])
def test_munchausen_target_torch_twin_is_the_numpy_reference(gamma: str) -> None:
    """float32 both (as trained): the two log-softmaxes round differently, within 1e-5."""
    import torch

    x = {k: (v.astype(np.float32) if v.dtype == np.float64 else v)
         for k, v in _random_inputs(3).items()}
    g = 0.99 if gamma == "one number" else x["discount"]
    tau, alpha, clip = 0.03, 0.9, -1.0
    names = ("rewards", "q_target_s", "next_q_target", "actions", "terminated")
    got = _torch_targets().munchausen_target(
        *(torch.from_numpy(x[k]) for k in names),
        g if gamma == "one number" else torch.from_numpy(g), tau, alpha, clip)
    want = targets.munchausen_target(*(x[k] for k in names), g, tau, alpha, clip)
    assert want.dtype == np.float32
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-5)
    bonus = want - targets.munchausen_target(*(x[k] for k in names), g, tau, 0.0, clip)
    assert (bonus < 0).any()  # not vacuous: the bonus term is there
