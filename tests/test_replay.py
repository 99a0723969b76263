"""Frame-deduplicated replay: exact stacks, episode boundaries, wrap-around, checkpoints, memory
(k-step returns and prioritised sampling: tests/test_replay_sampling.py).

Frames carry their own identity (absolute frame id and episode id), so every sampled stack can
be decoded and checked against a ground truth recorded on the side, independently of the
replay's bookkeeping.
"""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from learner.replay import Batch, FrameReplay, bytes_per_transition

PIXEL_BYTES = 84 * 84


class Recorder:
    """Feeds a FrameReplay and keeps the ground truth of everything it was fed."""

    def __init__(self, capacity: int, stack: int, mode: str = "ids") -> None:
        self.stack, self.mode = stack, mode
        shape, dtype = ((2, 4), np.uint8) if mode == "ids" else ((3,), np.float32)
        self.replay = FrameReplay(capacity, shape, dtype, stack)
        self.capacity = capacity
        self.frames: list[tuple[int, int]] = []  # frame id -> (episode, t)
        self.episodes: list[list[int]] = []  # episode -> its frame ids
        self.steps: dict[int, tuple[int, float, bool, bool]] = {}  # frame id -> its transition
        self.open = False

    def frame(self, frame_id: int, episode: int) -> np.ndarray:
        if self.mode == "ids":
            return np.frombuffer(np.array([frame_id, episode], "<u4").tobytes(), np.uint8).reshape(2, 4)
        return np.array([frame_id, episode, 0.5], np.float32)

    def decode(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(frame ids, episode ids), each (B, stack)."""
        if self.mode == "ids":
            ids = np.ascontiguousarray(obs).reshape(len(obs), -1, 8).view("<u4")
            return ids[..., 0].astype(np.int64), ids[..., 1].astype(np.int64)
        ids = obs.reshape(len(obs), -1, 3)
        return ids[..., 0].astype(np.int64), ids[..., 1].astype(np.int64)

    def first(self) -> None:
        fid, episode = len(self.frames), len(self.episodes)
        self.replay.add_first(self.frame(fid, episode))
        self.frames.append((episode, 0))
        self.episodes.append([fid])
        self.open = True

    def step(self, action: int, reward: float, terminated: bool = False, truncated: bool = False) -> None:
        fid, episode = len(self.frames), len(self.episodes) - 1
        self.replay.add_step(action, reward, terminated, truncated, self.frame(fid, episode))
        self.steps[fid - 1] = (action, reward, terminated, truncated)
        self.frames.append((episode, len(self.episodes[-1])))
        self.episodes[-1].append(fid)
        self.open = not (terminated or truncated)

    def stack_ids(self, episode: int, t: int) -> list[int]:
        ids = self.episodes[episode]
        return [ids[max(0, t - k)] for k in range(self.stack - 1, -1, -1)]

    def valid(self, fid: int) -> bool:
        """Ground truth: it has a transition and all frames of obs and next_obs are retained."""
        if fid not in self.steps:
            return False
        episode, t = self.frames[fid]
        needed = self.stack_ids(episode, t) + [self.episodes[episode][t + 1]]
        return min(needed) >= len(self.frames) - self.capacity

    def n_valid(self) -> int:
        lo = max(0, len(self.frames) - self.capacity)
        return sum(self.valid(f) for f in range(lo, len(self.frames)))

    def check(self, batch: Batch) -> None:
        obs_ids, obs_eps = self.decode(batch.obs)
        next_ids, next_eps = self.decode(batch.next_obs)
        for row in range(batch.batch_size):
            fid = int(obs_ids[row, -1])
            episode, t = self.frames[fid]
            assert self.valid(fid), f"sampled frame {fid} is not a valid transition"
            assert (obs_eps[row] == episode).all() and (next_eps[row] == episode).all()
            assert obs_ids[row].tolist() == self.stack_ids(episode, t)
            assert next_ids[row].tolist() == self.stack_ids(episode, t + 1)
            action, reward, terminated, truncated = self.steps[fid]
            assert batch.actions[row] == action and batch.rewards[row] == np.float32(reward)
            assert batch.terminated[row] == float(terminated) and batch.truncated[row] == float(truncated)


# --------------------------------------------------------------------------- exact stacks
STACK4_TABLE = [  # t: (frame numbers of s_t, of s_{t+1}), oldest first
    (0, [0, 0, 0, 0], [0, 0, 0, 1]),
    (1, [0, 0, 0, 1], [0, 0, 1, 2]),
    (2, [0, 0, 1, 2], [0, 1, 2, 3]),
    (3, [0, 1, 2, 3], [1, 2, 3, 4]),
    (4, [1, 2, 3, 4], [2, 3, 4, 5]),
]


@pytest.mark.parametrize("t, obs_frames, next_frames", STACK4_TABLE)
def test_pixel_stacks_at_episode_start(t: int, obs_frames: list[int], next_frames: list[int]) -> None:
    replay = FrameReplay(64, (84, 84), np.uint8, 4)
    for episode in (1, 2):  # episode 2 must not see episode 1's frames before its start
        replay.add_first(np.full((84, 84), 16 * episode, np.uint8))
        for k in range(1, 6):
            replay.add_step(k % 3, -1.0, False, k == 5, np.full((84, 84), 16 * episode + k, np.uint8))
    for episode, first in ((1, 0), (2, 6)):
        batch = replay.batch_at(np.array([first + t]))
        assert batch.obs.shape == (1, 4, 84, 84) and batch.obs.dtype == np.uint8
        assert (batch.obs[0] == (16 * episode + np.array(obs_frames))[:, None, None]).all()
        assert (batch.next_obs[0] == (16 * episode + np.array(next_frames))[:, None, None]).all()


def test_no_stack_mixes_episodes_and_next_obs_is_the_successor() -> None:
    rec = Recorder(capacity=400, stack=4)
    rng = np.random.default_rng(1)
    for _ in range(60):
        rec.first()
        for t in range(int(rng.integers(0, 9))):
            rec.step(int(rng.integers(0, 5)), float(t), terminated=bool(rng.random() < 0.1))
            if not rec.open:
                break
    rec.check(rec.replay.sample(512, np.random.default_rng(2)))


def test_terminated_and_truncated_flags_and_end_of_episode_rules() -> None:
    rec = Recorder(capacity=50, stack=2)
    rec.first(); rec.step(1, 200.0, terminated=True)   # frame 0 -> 1: crash/goal
    rec.first(); rec.step(2, -1.0, truncated=True)     # frame 2 -> 3: time limit
    rec.first(); rec.step(3, -1.0)                     # frame 4 -> 5, then left open
    batch = rec.replay.batch_at(np.array([0, 2, 4]))
    np.testing.assert_array_equal(batch.terminated, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(batch.truncated, [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(batch.actions, [1, 2, 3])
    with pytest.raises(ValueError, match="add_first"):
        FrameReplay(10, (3,), np.float32, 1).add_step(0, 0.0, False, False, np.zeros(3, np.float32))
    for end in ({"terminated": True}, {"truncated": True}):
        replay = FrameReplay(10, (3,), np.float32, 1)
        replay.add_first(np.zeros(3, np.float32))
        replay.add_step(0, 0.0, end.get("terminated", False), end.get("truncated", False), np.zeros(3, np.float32))
        with pytest.raises(ValueError, match="add_first"):
            replay.add_step(0, 0.0, False, False, np.zeros(3, np.float32))


# --------------------------------------------------------------------------- wrap-around
episodes_strategy = st.lists(
    st.tuples(st.integers(0, 12), st.sampled_from(["terminated", "truncated", "open"])),
    min_size=1, max_size=30)


@settings(max_examples=60, deadline=None)
@given(stack=st.sampled_from([1, 2, 4]), extra=st.integers(1, 25), episodes=episodes_strategy,
       mode=st.sampled_from(["ids", "rays"]), seed=st.integers(0, 2**16))
def test_wraparound_matches_ground_truth(stack: int, extra: int, episodes: list[tuple[int, str]],
                                         mode: str, seed: int) -> None:
    rec = Recorder(capacity=stack + extra, stack=stack, mode=mode)
    rng = np.random.default_rng(seed)
    i = 0
    while len(rec.frames) < 4 * rec.capacity:  # several times the capacity
        length, end = episodes[i % len(episodes)]
        i += 1
        rec.first()
        for t in range(length):
            last = t == length - 1
            rec.step(int(rng.integers(0, 256)), float(rng.normal()),
                     terminated=last and end == "terminated", truncated=last and end == "truncated")
        assert len(rec.replay) == rec.n_valid()
        if len(rec.replay):
            rec.check(rec.replay.sample(16, rng))
    with pytest.raises(ValueError) if len(rec.replay) == 0 else contextlib.nullcontext():
        rec.check(rec.replay.sample(64, rng))


def test_partial_episodes_are_never_sampled_past_their_end() -> None:
    rec = Recorder(capacity=100, stack=4)
    for _ in range(10):
        rec.first()
        for _ in range(3):
            rec.step(0, -1.0)  # never terminated: the next add_first cuts it
    last_frames = {ids[-1] for ids in rec.episodes}
    assert not rec.replay.is_valid(np.array(sorted(last_frames))).any()
    assert len(rec.replay) == 30
    obs_ids, _ = rec.decode(rec.replay.sample(1000, np.random.default_rng(0)).obs)
    assert not set(obs_ids[:, -1].tolist()) & last_frames


def test_sampling_is_uniform_over_valid_transitions_and_deterministic() -> None:
    rec = Recorder(capacity=40, stack=4)
    for length in [5, 0, 7, 3, 9, 2, 11, 6, 4]:
        rec.first()
        for _ in range(length):
            rec.step(0, 0.0)
    n = len(rec.replay)
    draws = 40_000
    batch = rec.replay.sample(draws, np.random.default_rng(3))
    counts = np.bincount(rec.decode(batch.obs)[0][:, -1], minlength=len(rec.frames))
    expected = draws / n
    sampled = counts[counts > 0]
    assert len(sampled) == n and np.all(np.abs(sampled - expected) < 5 * np.sqrt(expected))
    again = rec.replay.sample(draws, np.random.default_rng(3))
    np.testing.assert_array_equal(batch.obs, again.obs)


def test_sparse_replay_falls_back_and_still_samples_only_valid() -> None:
    rec = Recorder(capacity=200, stack=4)
    for _ in range(150):
        rec.first()  # zero-step episodes: almost nothing is sampleable
    rec.first(); rec.step(4, 1.0); rec.step(5, 2.0, terminated=True)
    assert len(rec.replay) == 2
    rec.check(rec.replay.sample(100, np.random.default_rng(0)))


def test_rays_stack_one() -> None:
    rec = Recorder(capacity=30, stack=1, mode="rays")
    for _ in range(8):
        rec.first()
        for t in range(5):
            rec.step(t, 0.25 * t, truncated=t == 4)
    batch = rec.replay.sample(64, np.random.default_rng(0))
    assert batch.obs.shape == (64, 3) and batch.obs.dtype == np.float32
    rec.check(batch)


# --------------------------------------------------------------------------- checkpoint
def test_state_dict_round_trip_gives_identical_samples() -> None:
    rec = Recorder(capacity=50, stack=4)
    for k in range(30):
        rec.first()
        for t in range(k % 7):
            rec.step(t, float(t), terminated=t == 5)
            if not rec.open:
                break
    state = rec.replay.state_dict()
    assert all(isinstance(v, (np.ndarray, int)) for v in state.values())
    buffer = io.BytesIO()
    np.savez(buffer, **state)
    buffer.seek(0)
    with np.load(buffer, allow_pickle=False) as loaded:
        restored_state = {k: loaded[k] if loaded[k].ndim else int(loaded[k]) for k in loaded.files}
    restored = FrameReplay(50, (2, 4), np.uint8, 4)
    restored.load_state_dict(restored_state)
    assert len(restored) == len(rec.replay)
    for replay in (rec.replay, restored):  # both continue the open episode identically
        replay.add_step(1, 1.0, False, False, rec.frame(999, 29))
    a, b = rec.replay.sample(128, np.random.default_rng(7)), restored.sample(128, np.random.default_rng(7))
    for field in ("obs", "actions", "rewards", "next_obs", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    with pytest.raises(ValueError, match="capacity"):
        FrameReplay(60, (2, 4), np.uint8, 4).load_state_dict(restored_state)


# --------------------------------------------------------------------------- memory
def test_memory_bound_for_50k_pixel_transitions() -> None:
    replay = FrameReplay(50_000, (84, 84), np.uint8, 4)  # lazily zeroed pages: cheap to allocate
    assert replay.nbytes == 50_000 * (PIXEL_BYTES + 1 + 4 + 1 + 8)
    steps = 20  # shortest realistic episode: T+1 slots hold T transitions
    transitions_when_full = 50_000 * steps // (steps + 1) - 4  # minus the stacks cut at the oldest end
    assert replay.nbytes / transitions_when_full <= 1.1 * PIXEL_BYTES
    assert replay.nbytes < 400e6


def test_full_small_pixel_buffer_len_and_bytes_per_transition() -> None:
    capacity, steps = 2_100, 20
    replay = FrameReplay(capacity, (84, 84), np.uint8, 4)
    frame = np.zeros((84, 84), np.uint8)
    for _ in range(3 * capacity // (steps + 1) + 5):  # wrap around a few times
        replay.add_first(frame)
        for t in range(steps):
            replay.add_step(0, -1.0, False, t == steps - 1, frame)
    lo, hi = replay.window
    assert hi - lo == capacity
    assert len(replay) == int(replay.is_valid(np.arange(lo, hi)).sum())
    assert len(replay) >= capacity * steps // (steps + 1) - 4
    assert bytes_per_transition(replay) <= 1.1 * PIXEL_BYTES


# --------------------------------------------------------------------------- validation
def test_bad_inputs_fail_loudly() -> None:
    with pytest.raises(ValueError, match="capacity"):
        FrameReplay(4, (84, 84), np.uint8, 4)
    replay = FrameReplay(10, (84, 84), np.uint8, 4)
    with pytest.raises(ValueError, match="shape"):
        replay.add_first(np.zeros((84, 83), np.uint8))
    with pytest.raises(ValueError, match="dtype"):
        replay.add_first(np.zeros((84, 84), np.float32))
    replay.add_first(np.zeros((84, 84), np.uint8))
    with pytest.raises(ValueError, match="action"):
        replay.add_step(256, 0.0, False, False, np.zeros((84, 84), np.uint8))
    with pytest.raises(ValueError, match="reward"):
        replay.add_step(0, float("nan"), False, False, np.zeros((84, 84), np.uint8))
    with pytest.raises(ValueError, match="no valid transitions"):
        replay.sample(1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="valid absolute indices"):
        replay.batch_at(np.array([0]))
    with pytest.raises(ValueError, match="actions"):
        Batch(np.zeros((2, 3), np.float32), np.zeros(2, np.int32), np.zeros(2, np.float32),
              np.zeros((2, 3), np.float32), np.zeros(2, np.float32), np.zeros(2, np.float32))
