"""The replay's sampling beyond one uniform step: k-step returns (``n_step_returns``, the batch's
``discount``) and prioritised sampling (priorities, importance weights, their state), checked
against the ground truth that tests/test_replay.py's Recorder keeps on the side."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from learner.replay import FrameReplay
from learner.sharded import ShardedReplay
from tests.test_replay import Recorder


# --------------------------------------------------------------------------- k-step returns
def expected_n_step(rec: Recorder, fid: int, n: int, gamma: float
                    ) -> tuple[float, int, bool, bool, int]:
    """Ground truth from the recorder alone: (return, bootstrap frame id, terminated, truncated,
    k) of the k-step return at frame ``fid``, k <= n, cut at an episode's end or the last frame
    stored with a transition of its own."""
    episode, t = rec.frames[fid]
    ids = rec.episodes[episode]
    total, k = 0.0, 0
    while k < n:
        here = ids[t + k]
        if here not in rec.steps:  # no transition at this frame: the return stops before it
            break
        _, reward, terminated, truncated = rec.steps[here]
        total += gamma ** k * reward
        k += 1
        if terminated or truncated:
            return total, ids[t + k], terminated, truncated, k
    _, _, terminated, truncated = rec.steps[ids[t + k - 1]]
    return total, ids[t + k], terminated, truncated, k


@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize("stack", [1, 4])
def test_n_step_returns_match_the_recorded_episodes(n: int, stack: int) -> None:
    """Sums, bootstrap frames (stacked, never across episodes), flags and gamma^k, against the
    ground truth, with terminated, truncated and cut-off episodes, the open last episode and a
    wrapped buffer."""
    gamma = 0.9
    rec = Recorder(capacity=97, stack=stack)
    rng = np.random.default_rng(n + 10 * stack)
    for _ in range(45):
        rec.first()
        for t in range(int(rng.integers(0, 9))):
            end = rng.random()
            rec.step(int(rng.integers(0, 5)), float(rng.integers(-3, 4)),
                     terminated=bool(end < 0.12), truncated=bool(0.12 <= end < 0.2))
            if not rec.open:
                break
    lo, hi = rec.replay.window
    idx = lo + np.flatnonzero(rec.replay.is_valid(np.arange(lo, hi - 1)))
    batch = rec.replay.batch_at(idx, n_step=n, gamma=gamma)
    assert (batch.discount is None) == (n == 1)
    next_ids, next_eps = rec.decode(batch.next_obs)
    obs_ids, _ = rec.decode(batch.obs)
    seen_k = set()
    for row, fid in enumerate(idx.tolist()):
        total, boot, terminated, truncated, k = expected_n_step(rec, fid, n, gamma)
        seen_k.add(k)
        episode, t = rec.frames[fid]
        assert obs_ids[row].tolist() == rec.stack_ids(episode, t)
        assert next_ids[row].tolist() == rec.stack_ids(episode, t + k), (fid, k)
        assert (next_eps[row] == episode).all()
        assert batch.rewards[row] == pytest.approx(total, rel=1e-6, abs=1e-6)
        assert (batch.terminated[row], batch.truncated[row]) == (float(terminated), float(truncated))
        want = gamma ** k if n > 1 else None
        assert want is None or batch.discount[row] == pytest.approx(want, rel=1e-6)
    assert max(seen_k) == n and (n == 1 or 1 in seen_k)  # full and cut-short returns both met


def test_one_step_sampling_is_unchanged_by_the_k_step_path() -> None:
    """n_step 1 draws and builds exactly the batches it always did (no discount column)."""
    rec = Recorder(capacity=200, stack=4)
    for e in range(30):
        rec.first()
        for t in range(6):
            rec.step(t % 5, float(t - e), terminated=t == 5)
    a = rec.replay.sample(64, np.random.default_rng(3))
    b = rec.replay.sample(64, np.random.default_rng(3), n_step=1, gamma=0.5)
    for name in ("obs", "actions", "rewards", "next_obs", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.discount is None and b.discount is None
    rec.check(a)


# --------------------------------------------------------------------------- prioritised
def prioritised(capacity: int = 60, stack: int = 2, alpha: float = 0.5) -> Recorder:
    rec = Recorder(capacity=capacity, stack=stack)
    rec.replay = FrameReplay(capacity, (2, 4), np.uint8, stack, priority_alpha=alpha)
    rng = np.random.default_rng(4)
    for _ in range(40):  # wraps the buffer: evictions must zero their priorities
        rec.first()
        for t in range(int(rng.integers(0, 6))):
            rec.step(int(rng.integers(0, 5)), float(t), terminated=bool(rng.random() < 0.2))
            if not rec.open:
                break
    return rec


def test_priorities_are_zero_exactly_where_nothing_can_be_sampled() -> None:
    rec = prioritised()
    replay = rec.replay
    lo, hi = replay.window
    idx = np.arange(lo, hi)
    np.testing.assert_array_equal(replay._priority[idx % replay.capacity] > 0,
                                  replay.is_valid(idx))
    assert (replay._priority > 0).sum() == len(replay) == rec.n_valid()


def test_prioritised_draws_follow_the_priorities_and_weigh_them_back() -> None:
    rec = prioritised(alpha=1.0)
    replay = rec.replay
    lo, hi = replay.window
    idx = lo + np.flatnonzero(replay.is_valid(np.arange(lo, hi - 1)))
    errors = np.linspace(0.0, 3.0, idx.size)
    replay.update_priorities(idx, errors)
    batch = replay.sample(20_000, np.random.default_rng(5))
    rec.check(dataclasses.replace(batch, weights=None, indices=None))
    p = errors + 1e-6
    want = p / p.sum()
    counts = np.bincount(np.searchsorted(idx, batch.indices), minlength=idx.size) / 20_000
    assert np.abs(counts - want).max() < 0.01  # 20,000 draws: a few standard errors
    drawn = want[np.searchsorted(idx, batch.indices)]
    w = (len(replay) * drawn) ** -1.0
    np.testing.assert_allclose(batch.weights, w / w.max(), rtol=1e-6)
    assert replay._max_priority == pytest.approx(3.0 + 1e-6)
    replay.add_first(rec.frame(len(rec.frames), 99))
    replay.add_step(0, 0.0, False, False, rec.frame(len(rec.frames) + 1, 99))
    new = replay.window[1] - 2
    assert replay._priority[new % replay.capacity] == pytest.approx(3.0 + 1e-6)  # the max


def test_prioritised_state_round_trip_samples_the_same() -> None:
    rec = prioritised()
    replay = rec.replay
    lo, hi = replay.window
    idx = lo + np.flatnonzero(replay.is_valid(np.arange(lo, hi - 1)))
    replay.update_priorities(idx, np.random.default_rng(6).random(idx.size))
    copy = FrameReplay(60, (2, 4), np.uint8, 2, priority_alpha=0.5)
    copy.load_state_dict(replay.state_dict())
    a, b = replay.sample(64, np.random.default_rng(7)), copy.sample(64, np.random.default_rng(7))
    for name in ("obs", "actions", "weights", "indices"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    with pytest.raises(ValueError, match="keys"):
        FrameReplay(60, (2, 4), np.uint8, 2).load_state_dict(replay.state_dict())
    with pytest.raises(ValueError, match="sampleable"):
        replay.update_priorities(np.array([hi + 5]), np.array([1.0]))
    with pytest.raises(ValueError, match="one game"):
        ShardedReplay(100, 2, (3,), np.float32, 1, priority_alpha=0.5)
