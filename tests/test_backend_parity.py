"""NumpyDQN against TorchDQN, its reference: the same updates, the same weights, states that
move from one to the other.

Parity tolerance (TorchDQN vs NumpyDQN from the same seed and batches): elementwise
rtol 1e-4 + atol 3e-5 after 1 and 10 updates, atol 5e-5 after 100, and 99.9% of all elements
within 1e-6. Why: the gradients agree to float32 rounding (~1e-9 absolute: other summation
orders in the GEMMs, the bias added inside torch's addmm, one forward over cat(obs, next_obs)).
Adam's first step is lr * g / (|g| + eps), i.e. +-lr to one ulp for |g| >> eps = 1e-8, but for
the odd element whose gradient is within a few eps of 0 the step follows g's last bits: a 1e-9
gradient difference can move it by up to lr * 1e-9 / eps = 0.1 lr. Seen over 20 seeds: <= 8e-6
(0.8% of lr) at 1, 10 and 100 updates, 99.9% of elements <= 3e-8. The small extra room at 100
is for rounding carried through 100 steps. Beyond rounding, two float32 runs part for good
when a pre-activation falls within rounding of the ReLU kink (the gradient jumps) or two Q(s', .)
nearly tie (the argmax flips); a quarter of unscreened 100-update runs hit one. The batches
are therefore screened: none puts a pre-activation of the online net within 1e-5 of 0 or its
top two Q(s', .) within 1e-5 of each other. Both trajectories are correct; only rounding differs.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from learner.backends.numpy_dqn import NumpyDQN
from learner.config import DQNConfig
from tests.test_numpy_dqn import RAYS, params_bytes, random_batch, screened_batch

pytest.importorskip("torch")  # the reference


@pytest.mark.parametrize("grad_clip_norm, updates, polyak", [
    (10.0, 100, {}), (0.25, 10, {}),
    (10.0, 100, {"target_update_period": 1, "target_tau": 0.05, "adam_eps": 1e-4}),
    (10.0, 100, {"al_alpha": 0.9}),
    (10.0, 100, {"al_alpha": 0.9, "target_update_period": 1, "target_tau": 0.05,
                 "policy_net": "target"}),
    (10.0, 100, {"loss": "squared"}),
    (10.0, 100, {"munchausen_tau": 0.03, "target_update_period": 1, "target_tau": 0.05}),
    (10.0, 100, {"al_alpha": 0.9, "k_step_discount": True}),
    (10.0, 100, {"al_alpha": 0.9, "importance_weights": True}),
    (10.0, 100, {"loss": "squared", "importance_weights": True})],
    ids=["clip-idle", "clip-binds", "polyak-eps", "advantage-learning", "policy-is-target",
         "squared-loss", "munchausen", "k-step-discount", "prioritised-huber",
         "prioritised-squared"])
def test_matches_torch_dqn_after_1_10_100_updates(one_torch_thread: object, grad_clip_norm: float,
                                                   updates: int, polyak: dict) -> None:
    """Clipping binds at 0.25 on every step (norms 0.5..1); 10 updates check that branch.
    polyak-eps: a target averaged at every update, and another Adam epsilon."""
    from learner.backends.torch_dqn import TorchDQN

    options = dict(polyak)
    k_step = options.pop("k_step_discount", False)  # batches of k-step returns, k in 1..3
    weighted = options.pop("importance_weights", False)  # prioritised replay's loss weights
    config = DQNConfig(**{"target_update_period": 25,  # 4 syncs by 100
                          "grad_clip_norm": grad_clip_norm, **options})
    ours, reference = NumpyDQN(RAYS, config, seed=0), TorchDQN(RAYS, config, seed=0)
    rng = np.random.default_rng(0)
    for n in range(1, updates + 1):
        batch = screened_batch(RAYS, ours.params(), rng)
        if k_step:
            batch = dataclasses.replace(batch, discount=(config.gamma ** rng.integers(
                1, 4, batch.batch_size)).astype(np.float32))
        if weighted:
            batch = dataclasses.replace(batch, weights=rng.uniform(
                0.1, 1.0, batch.batch_size).astype(np.float32))
        got, want = ours.update(batch), reference.update(batch)
        assert got.keys() == want.keys()
        for key in want:
            # q_mean is in reward units (/ reward_scale) and may be near 0: an absolute floor too
            assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-3 * (key == "q_mean")), key
        if grad_clip_norm < 1:
            assert want["grad_norm"] > grad_clip_norm  # the clipped branch is what is compared
        np.testing.assert_allclose(ours.td_errors, reference.td_errors, rtol=1e-4, atol=1e-5)
        if n in (1, 10, 100):
            atol = 5e-5 if n == 100 else 3e-5
            mine, theirs = ours.params(), reference.params()
            for name in theirs:
                np.testing.assert_allclose(mine[name], theirs[name], rtol=1e-4, atol=atol,
                                           err_msg=f"{name} after {n} updates")
            gaps = np.concatenate([np.abs(mine[k] - theirs[k]).ravel() for k in theirs])
            assert np.quantile(gaps, 0.999) <= 1e-6, n
    assert ours.n_updates == reference.n_updates == updates


def test_state_dict_is_interchangeable_with_torch_dqn(one_torch_thread: object) -> None:
    from learner.backends.torch_dqn import TorchDQN

    config = DQNConfig(target_update_period=3)
    batches = [random_batch(RAYS, 32, np.random.default_rng(k)) for k in range(5)]
    reference = TorchDQN(RAYS, config, seed=1)
    for batch in batches[:2]:
        reference.update(batch)
    ours = NumpyDQN(RAYS, config, seed=7)
    ours.load_state_dict(reference.state_dict())
    assert ours.state_dict().keys() == reference.state_dict().keys()
    for batch in batches[2:]:  # crosses the sync at update 3 with Adam's moments carried over
        ours.update(batch)
        reference.update(batch)
    for name, value in reference.params().items():
        np.testing.assert_allclose(ours.params()[name], value, rtol=1e-4, atol=3e-5)
    back = TorchDQN(RAYS, config, seed=9)
    back.load_state_dict(ours.state_dict())  # and the other way round
    assert params_bytes(back.params()) == params_bytes(ours.params())
