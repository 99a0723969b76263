"""Flush-to-zero inside a learner update (learner/backends/flush.py): on inside, restored after,
and what it does to Adam's decayed moments and to the weights."""

from __future__ import annotations

import numpy as np
import pytest

from learner.backends import flush
from learner.backends.flush import flush_denormals
from learner.backends.numpy_dqn import NumpyDQN
from learner.config import DQNConfig
from learner.replay import Batch
from protocol.models import ArchSpec

TINY = np.finfo(np.float32).tiny
CONTROL = ~0x3F  # MXCSR without its exception flags (bits 0-5), which any arithmetic may raise
DENORM_MIN = np.float32(1e-45)
needs_x86 = pytest.mark.skipif(not flush.ACTIVE, reason="flush-to-zero is x86-64 glibc only")


@needs_x86
def test_subnormals_flush_inside_and_the_callers_register_comes_back() -> None:
    before = flush.mxcsr() & CONTROL
    assert DENORM_MIN * np.float32(0.9) == DENORM_MIN  # IEEE: the decay is stuck there
    with flush_denormals():
        assert flush.mxcsr() & 0x8040 == 0x8040
        assert DENORM_MIN * np.float32(0.9) == 0  # FTZ
        assert np.float32(TINY) * np.float32(0.5) == 0
        assert np.float32(2 * TINY) * np.float32(0.75) == np.float32(1.5 * TINY)  # normals stay
    assert flush.mxcsr() & CONTROL == before
    assert DENORM_MIN * np.float32(0.9) == DENORM_MIN


@needs_x86
def test_an_exception_inside_still_restores_the_register() -> None:
    before = flush.mxcsr() & CONTROL
    with pytest.raises(ZeroDivisionError), flush_denormals():
        1 / 0  # noqa: B018
    assert flush.mxcsr() & CONTROL == before


def batch(rng: np.random.Generator, n: int = 16) -> Batch:
    obs = lambda: rng.normal(size=(n, 6)).astype(np.float32)  # noqa: E731
    return Batch(obs=obs(), actions=rng.integers(0, 3, n), rewards=rng.normal(size=n).astype(
        np.float32), next_obs=obs(), terminated=np.zeros(n, np.float32),
        truncated=np.zeros(n, np.float32))


@needs_x86
def test_decayed_moments_become_zero_and_the_weights_do_not_notice() -> None:
    arch = ArchSpec("dueling_mlp", (6,), 3, (8,))
    agents = [NumpyDQN(arch, DQNConfig(), seed=0) for _ in range(2)]
    dead = np.r_[0:6, 48]  # fc1's row 0 and bias 0: a unit that never fires gets no gradient
    for agent in agents:  # its moments, decayed into the subnormal range
        agent._layers[0][1][0] = -100.0
        agent._exp_avg[dead] = DENORM_MIN
        agent._exp_avg_sq[dead] = DENORM_MIN
    rng = np.random.default_rng(0)
    for b in [batch(rng) for _ in range(3)]:
        agents[0].update(b)  # flushed
        agents[1]._update(b)  # the same step without the flush (IEEE subnormals)
    assert np.all(agents[0]._grad[dead] == 0)
    assert np.all(agents[0]._exp_avg[dead] == 0) and np.all(agents[0]._exp_avg_sq[dead] == 0)
    assert np.all(agents[1]._exp_avg[dead] == DENORM_MIN)  # stuck at the smallest subnormal
    np.testing.assert_array_equal(agents[0]._online, agents[1]._online)
    live = np.setdiff1d(np.arange(agents[0]._exp_avg.size), dead)
    np.testing.assert_array_equal(agents[0]._exp_avg[live], agents[1]._exp_avg[live])
