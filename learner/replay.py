"""Frame-deduplicated replay memory, with k-step returns and prioritised sampling (the TD
targets that read its batches: `learner.targets`).

Stream (per game): for each episode `add_first(f_0)`, then for each step
`add_step(a_t, r_t, terminated, truncated, f_{t+1})`. After a step with `terminated` or
`truncated` the next call must be `add_first`; an `add_first` while an episode is still open
simply ends that episode there (its last frame has no transition and is never sampled as `obs`).

Storage: a circular buffer of `capacity` slots, one per frame, so an episode of T steps uses T+1
slots. Slot i (absolute index i, stored at i % capacity) holds

    frame          frame_shape, frame_dtype   f_i
    action         uint8                      a_i        (meaningful if has_transition)
    reward         float32                    r_i        (unscaled, as the game sent it)
    flags          uint8 bitfield             HAS_TRANSITION | TERMINATED | TRUNCATED
    episode_first  int64                      absolute index of f_0 of i's episode

Observation: for stack > 1, obs_shape = (stack, *frame_shape), channels first, oldest first;
for stack == 1 (ray vectors), obs_shape = frame_shape. Frames before an episode's start are its
first frame repeated (s_0 = [f0,f0,f0,f0], s_1 = [f0,f0,f0,f1], ...), never a previous episode's.

Validity: the retained window is absolute indices [max(0, n - capacity), n) after n frames.
The transition at i is sampleable iff it has a transition, i+1 is retained and every frame its
stack needs, max(episode_first, i - stack + 1) .. i, is retained. `len()` counts exactly these
and is kept incrementally (O(stack) per add), so it is O(1) to ask.

Sampling: uniform with replacement over valid transitions, by rejection sampling over absolute
indices of the window; stacks are rebuilt with one vectorised gather. Deterministic for a given
rng state and insertion history.

Memory: 7,056 + 14 bytes per pixel slot, so with episodes of >= 20 steps about 1.05 x 7,056
bytes per transition (50,000 in ~354 MB instead of ~706 MB for separate obs/next_obs frames
or 2.8 GB for separate stacks).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

HAS_TRANSITION = 1
TERMINATED = 2
TRUNCATED = 4
_ARRAY_KEYS = ("frames", "actions", "rewards", "flags", "episode_first")
_INT_KEYS = ("capacity", "stack", "next_index", "open_episode_first")
_PRIORITY_KEYS = ("priority", "max_priority")  # arrays, prioritised replay only


@dataclass(frozen=True)
class Batch:
    """A batch of B transitions, as numpy arrays ready to hand to a backend."""

    obs: np.ndarray  # [frame units] (B, *obs_shape), frame dtype
    actions: np.ndarray  # [action index] (B,) int64
    rewards: np.ndarray  # [game reward, unscaled] (B,) float32
    next_obs: np.ndarray  # [frame units] (B, *obs_shape), frame dtype
    terminated: np.ndarray  # [0/1] (B,) float32; 1.0 only for true terminals (no bootstrap)
    truncated: np.ndarray  # [0/1] (B,) float32; time limit (still bootstraps)
    # [1] (B,) float32, gamma^k for a k-step return (``rewards`` then holds the discounted sum
    # of k rewards and ``next_obs`` is s_{t+k}); None: one step, the backend's gamma.
    discount: np.ndarray | None = None
    # Prioritised replay only (None otherwise): [1] (B,) float32 importance weights
    # (N P(i))^-beta / max over the batch, and (B,) int64 absolute indices for the new priorities.
    weights: np.ndarray | None = None
    indices: np.ndarray | None = None

    def __post_init__(self) -> None:
        b = self.actions.shape[0] if self.actions.ndim == 1 else -1
        if b < 1:
            raise ValueError(f"Batch.actions must have shape (B,) with B >= 1, got {self.actions.shape}")
        if self.obs.ndim < 2 or self.obs.shape[0] != b:
            raise ValueError(f"Batch.obs must have shape (B={b}, ...), got {self.obs.shape}")
        if self.next_obs.shape != self.obs.shape or self.next_obs.dtype != self.obs.dtype:
            raise ValueError("Batch.next_obs must match obs in shape and dtype, got "
                             f"{self.next_obs.shape}/{self.next_obs.dtype} vs {self.obs.shape}/{self.obs.dtype}")
        for name, dtype in (("actions", np.int64), ("rewards", np.float32),
                            ("terminated", np.float32), ("truncated", np.float32)):
            value = getattr(self, name)
            if value.shape != (b,) or value.dtype != dtype:
                raise ValueError(f"Batch.{name} must be ({b},) {np.dtype(dtype)}, got {value.shape} {value.dtype}")
        for name, dtype in (("discount", np.float32), ("weights", np.float32),
                            ("indices", np.int64)):
            value = getattr(self, name)
            if value is not None and (value.shape != (b,) or value.dtype != dtype):
                raise ValueError(f"Batch.{name} must be None or ({b},) {np.dtype(dtype)}, got "
                                 f"{value.shape} {value.dtype}")

    @property
    def batch_size(self) -> int:
        """Number of transitions B."""
        return int(self.actions.shape[0])

    def check_fits(self, in_shape: tuple[int, ...], n_actions: int, obs_dtype: type) -> None:
        """ValueError unless obs is (B, *in_shape) of ``obs_dtype`` and every action < n_actions
        (what a backend checks before an update)."""
        want = (self.batch_size, *in_shape)
        if self.obs.shape != want or self.obs.dtype != obs_dtype:
            raise ValueError(f"batch.obs: expected {want} {np.dtype(obs_dtype)}, "
                             f"got {self.obs.shape} {self.obs.dtype}")
        if self.actions.min() < 0 or self.actions.max() >= n_actions:
            raise ValueError(f"batch.actions: must lie in [0, {n_actions})")


class FrameReplay:
    """Circular replay storing each frame once; see the module docstring for the full spec.

    Args:
        capacity: [frames] number of slots; must exceed `stack`.
        frame_shape: shape of one frame, e.g. (84, 84) pixels or (27,) rays.
        frame_dtype: dtype of one frame, e.g. uint8 pixels or float32 rays.
        stack: [frames] frames per observation (4 for pixels, 1 for rays).
    """

    def __init__(self, capacity: int, frame_shape: tuple[int, ...], frame_dtype: np.dtype | type,
                 stack: int, priority_alpha: float = 0.0) -> None:
        if not isinstance(stack, int) or stack < 1:
            raise ValueError(f"stack must be an int >= 1, got {stack!r}")
        if not isinstance(capacity, int) or capacity < max(2, stack + 1):
            raise ValueError(f"capacity must be an int > stack={stack} (and >= 2), got {capacity!r}")
        frame_shape = tuple(frame_shape)
        if not all(isinstance(d, (int, np.integer)) and d > 0 for d in frame_shape):
            raise ValueError(f"frame_shape must be positive ints, got {frame_shape!r}")
        self.capacity = capacity
        self.stack = stack
        self.frame_shape: tuple[int, ...] = tuple(int(d) for d in frame_shape)
        self.frame_dtype = np.dtype(frame_dtype)
        self.obs_shape: tuple[int, ...] = self.frame_shape if stack == 1 else (stack, *self.frame_shape)
        # np.zeros maps lazily zeroed pages, so a 354 MB buffer costs nothing until it is filled.
        self._frames = np.zeros((capacity, *self.frame_shape), self.frame_dtype)
        self._actions = np.zeros(capacity, np.uint8)
        self._rewards = np.zeros(capacity, np.float32)
        self._flags = np.zeros(capacity, np.uint8)
        self._episode_first = np.zeros(capacity, np.int64)
        self._next = 0  # [frames] absolute index of the next frame to write
        self._open_first = -1  # absolute index of the open episode's f_0; -1: add_first is due
        self._count = 0  # [transitions] sampleable now
        # Prioritised replay (Schaul et al. 2016, proportional) when priority_alpha > 0: slot s
        # holds p^alpha of its transition, and 0 exactly when that transition is not
        # sampleable (no transition yet, or a frame it needs was evicted).
        self.priority_alpha = float(priority_alpha)
        self._priority = np.zeros(capacity if priority_alpha else 0, np.float64)
        self._max_priority = 1.0  # [|TD error|] the largest seen; new transitions get it

    # ----------------------------------------------------------------------------- writing
    def add_first(self, frame: np.ndarray) -> None:
        """Start an episode with its reset frame f_0 (ending any unfinished one)."""
        frame = self._checked_frame(frame)
        self._write_frame(frame, self._next)
        self._open_first = self._next - 1

    def add_step(self, action: int, reward: float, terminated: bool, truncated: bool,
                 next_frame: np.ndarray) -> None:
        """Record (a_t, r_t, terminated, truncated) for the last frame and append f_{t+1}."""
        if self._open_first < 0:
            raise ValueError("add_step needs an open episode: call add_first first "
                             "(at the start and after every terminated/truncated step)")
        if not (isinstance(action, (int, np.integer)) and 0 <= action <= 255):
            raise ValueError(f"action must be an int in [0, 255], got {action!r}")
        if not np.isfinite(reward):
            raise ValueError(f"reward must be finite, got {reward!r}")
        if not isinstance(terminated, (bool, np.bool_)) or not isinstance(truncated, (bool, np.bool_)):
            raise ValueError(f"terminated/truncated must be bools, got {terminated!r}/{truncated!r}")
        next_frame = self._checked_frame(next_frame)
        i = self._next - 1
        self._write_frame(next_frame, self._open_first)  # evicts i+1-capacity, never slot i
        s = i % self.capacity
        self._actions[s] = action
        self._rewards[s] = reward
        self._flags[s] = HAS_TRANSITION | (TERMINATED * bool(terminated)) | (TRUNCATED * bool(truncated))
        # Always valid when made: its oldest frame, >= i - stack + 1, is within the newest
        # capacity > stack frames. It loses validity only later, in _write_frame's eviction.
        self._count += 1
        if self.priority_alpha:
            self._priority[s] = self._max_priority ** self.priority_alpha
        if terminated or truncated:
            self._open_first = -1

    def _checked_frame(self, frame: np.ndarray) -> np.ndarray:
        frame = np.asarray(frame)
        if frame.shape != self.frame_shape:
            raise ValueError(f"frame shape must be {self.frame_shape}, got {frame.shape}")
        if not np.can_cast(frame.dtype, self.frame_dtype, "safe"):
            raise ValueError(f"frame dtype {frame.dtype} does not cast safely to {self.frame_dtype}")
        if frame.dtype.kind == "f" and not np.isfinite(frame).all():
            raise ValueError("frame contains non-finite values")
        return frame

    def _write_frame(self, frame: np.ndarray, episode_first: int) -> None:
        n = self._next
        evicted = n - self.capacity
        if evicted >= 0:
            # Transitions whose earliest needed frame is exactly `evicted` stop being valid.
            # Those needing an earlier frame were already invalid; later ones are unaffected.
            for i in range(evicted, min(evicted + self.stack, n)):
                s = i % self.capacity
                if self._flags[s] & HAS_TRANSITION and \
                        max(int(self._episode_first[s]), i - self.stack + 1) == evicted:
                    self._count -= 1
                    if self.priority_alpha:
                        self._priority[s] = 0.0
        s = n % self.capacity
        if self.priority_alpha:
            self._priority[s] = 0.0
        self._frames[s] = frame
        self._actions[s] = 0
        self._rewards[s] = 0.0
        self._flags[s] = 0
        self._episode_first[s] = episode_first
        self._next = n + 1

    # ----------------------------------------------------------------------------- reading
    def __len__(self) -> int:
        """Number of sampleable transitions."""
        return self._count

    @property
    def window(self) -> tuple[int, int]:
        """Retained absolute frame indices [lo, hi)."""
        return max(0, self._next - self.capacity), self._next

    @property
    def nbytes(self) -> int:
        """[bytes] all array storage (allocated, whether filled or not)."""
        return sum(a.nbytes for a in (self._frames, self._actions, self._rewards,
                                      self._flags, self._episode_first))

    def is_valid(self, indices: np.ndarray) -> np.ndarray:
        """Vectorised validity (bool array) of transitions at absolute `indices`."""
        idx = np.asarray(indices, np.int64)
        lo, hi = self.window
        inside = (idx >= lo) & (idx + 1 < hi)
        s = np.where(inside, idx, 0) % self.capacity  # keep out-of-window reads harmless
        needed_from = np.maximum(self._episode_first[s], idx - self.stack + 1)
        return inside & (self._flags[s] & HAS_TRANSITION != 0) & (needed_from >= lo)

    def sample(self, batch_size: int, rng: np.random.Generator, n_step: int = 1,
               gamma: float = 1.0) -> Batch:
        """Draw `batch_size` transitions uniformly (with replacement) from the valid ones; with
        ``n_step`` > 1, as k-step returns (see `n_step_returns`)."""
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        if self._count == 0:
            raise ValueError("cannot sample from a replay with no valid transitions")
        if self.priority_alpha:
            return self._sample_prioritised(batch_size, rng, n_step, gamma)
        lo, hi = self.window
        span = hi - 1 - lo  # candidates are lo .. hi-2: the newest frame has no transition yet
        if 4 * self._count < span:
            # Rare (mostly zero-step episodes): rejection would need many rounds; enumerate.
            valid = lo + np.flatnonzero(self.is_valid(np.arange(lo, hi - 1)))
            return self._gather(valid[rng.integers(0, valid.size, size=batch_size)], n_step, gamma)
        chunks, have = [], 0
        while have < batch_size:
            candidates = rng.integers(lo, hi - 1, size=batch_size)
            candidates = candidates[self.is_valid(candidates)]
            chunks.append(candidates)
            have += candidates.size
        return self._gather(chunks[0] if len(chunks) == 1 else np.concatenate(chunks)[:batch_size],
                            n_step, gamma)

    def _sample_prioritised(self, batch_size: int, rng: np.random.Generator, n_step: int,
                            gamma: float) -> Batch:
        """P(i) = p_i^alpha / sum_j p_j^alpha over the sampleable transitions, with importance
        weights (N P(i))^-beta, beta = alpha (Dopamine's Rainbow: both 0.5), over the batch's
        largest; the batch names its absolute indices for `update_priorities`."""
        cumulative = np.cumsum(self._priority)
        total = cumulative[-1]
        slots = np.searchsorted(cumulative, rng.random(batch_size) * total, side="right")
        slots = np.minimum(slots, self.capacity - 1)
        lo, _ = self.window
        idx = lo + (slots - lo) % self.capacity  # the absolute index in the window of each slot
        weights = (self._count * self._priority[slots] / total) ** -self.priority_alpha
        batch = self._gather(idx, n_step, gamma)
        return dataclasses.replace(batch, weights=(weights / weights.max()).astype(np.float32),
                                   indices=idx)

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """New priorities |TD error| + 1e-6 for the transitions at absolute ``indices``, which
        must still be sampleable (an update happens between a sample and the next insert)."""
        raw = np.abs(np.asarray(td_errors, np.float64)) + 1e-6
        if not (self.priority_alpha and self.is_valid(indices).all() and np.isfinite(raw).all()):
            raise ValueError("update_priorities: a prioritised replay, sampleable indices and "
                             "finite errors are needed")
        self._priority[np.asarray(indices) % self.capacity] = raw ** self.priority_alpha
        self._max_priority = max(self._max_priority, float(raw.max()))

    def batch_at(self, indices: np.ndarray, n_step: int = 1, gamma: float = 1.0) -> Batch:
        """The transitions at absolute `indices` (all must be valid), stacks rebuilt; k-step
        returns as `sample` makes them."""
        idx = np.asarray(indices, np.int64)
        if idx.ndim != 1 or idx.size == 0 or not self.is_valid(idx).all():
            raise ValueError("batch_at needs a non-empty 1-d array of valid absolute indices")
        return self._gather(idx, n_step, gamma)

    def _gather(self, idx: np.ndarray, n_step: int = 1, gamma: float = 1.0) -> Batch:
        """batch_at without the validity check (sample has just done it)."""
        s = idx % self.capacity
        if n_step > 1:
            rewards, flags, end, discount = self.n_step_returns(idx, n_step, gamma)
        else:
            rewards, flags, end, discount = self._rewards[s], self._flags[s], idx + 1, None
        # Frame indices for stack+1 frames serve both obs ([:-1]) and next_obs ([1:]); clamping
        # to episode_first repeats f_0 instead of reaching into the previous episode. A k-step
        # next_obs ends at frame t+k instead of t+1 (same episode, so the same clamp).
        first = self._episode_first[s][:, None]
        offsets = np.arange(1 - self.stack, 1)
        obs_idx = np.maximum(idx[:, None] + offsets, first) % self.capacity
        next_idx = np.maximum(end[:, None] + offsets, first) % self.capacity
        if self.stack == 1:
            obs, next_obs = self._frames[obs_idx[:, 0]], self._frames[next_idx[:, 0]]
        else:
            obs, next_obs = self._frames[obs_idx], self._frames[next_idx]
        return Batch(obs=obs, actions=self._actions[s].astype(np.int64),
                     rewards=rewards, next_obs=next_obs,
                     terminated=((flags & TERMINATED) != 0).astype(np.float32),
                     truncated=((flags & TRUNCATED) != 0).astype(np.float32), discount=discount)

    def n_step_returns(self, idx: np.ndarray, n_step: int, gamma: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """k-step returns of the valid transitions at absolute ``idx``, k <= ``n_step``.

        For each t, k grows while step t+k-1 neither terminated nor was truncated and frame t+k
        has a transition of its own (so the episode goes on and frame t+k+1 is stored). It
        stops early at an episode's end, at the newest stored frame, and where an episode was
        cut off by the next reset. Returns (sum_{j<k} gamma^j r_{t+j} float32, the flags of
        step t+k-1, the absolute index t+k of the bootstrap frame, gamma^k float32).

        Easy to miss: a return cut at a truncated step still bootstraps from the frame after it
        (gamma^k times its value); only a terminated one does not (the backend reads
        ``terminated``).
        """
        s = idx % self.capacity
        rewards = self._rewards[s].copy()
        flags = self._flags[s].copy()
        steps = np.ones(idx.shape, np.int64)
        ended = TERMINATED | TRUNCATED
        going = (flags & ended) == 0
        for k in range(1, n_step):
            # Inductively idx + k <= newest frame: step idx + k - 1 had a transition.
            nxt = (idx + k) % self.capacity
            going &= (self._flags[nxt] & HAS_TRANSITION) != 0
            rewards = np.where(going, rewards + np.float32(gamma ** k) * self._rewards[nxt],
                               rewards).astype(np.float32)
            flags = np.where(going, self._flags[nxt], flags)
            steps += going
            going &= (self._flags[nxt] & ended) == 0
        discount = (np.float64(gamma) ** steps).astype(np.float32)
        return rewards, flags, idx + steps, discount

    # ----------------------------------------------------------------------------- checkpoint
    def state_dict(self) -> dict[str, np.ndarray | int]:
        """Numpy arrays (read-only views, not copies) and ints; no pickle needed to save them."""
        state: dict[str, np.ndarray | int] = {}
        for key in _ARRAY_KEYS:
            view = getattr(self, f"_{key}").view()
            view.flags.writeable = False
            state[key] = view
        state.update(capacity=self.capacity, stack=self.stack, next_index=self._next,
                     open_episode_first=self._open_first)
        if self.priority_alpha:
            state["priority"] = self._priority.copy()
            state["max_priority"] = np.array([self._max_priority])
        return state

    def load_state_dict(self, state: dict[str, np.ndarray | int]) -> None:
        """Restore from `state_dict()` output (arrays are copied in; shapes/dtypes must match)."""
        keys = _ARRAY_KEYS + _INT_KEYS + (_PRIORITY_KEYS if self.priority_alpha else ())
        if set(state) != set(keys):
            raise ValueError(f"replay state keys must be {sorted(keys)}, got {sorted(state)}")
        ints = {k: int(state[k]) for k in _INT_KEYS}
        if (ints["capacity"], ints["stack"]) != (self.capacity, self.stack):
            raise ValueError(f"state is for capacity={ints['capacity']}, stack={ints['stack']}; "
                             f"this replay has capacity={self.capacity}, stack={self.stack}")
        if ints["next_index"] < 0 or not -1 <= ints["open_episode_first"] < max(ints["next_index"], 0):
            raise ValueError(f"inconsistent counters next_index/open_episode_first: {ints}")
        for key in _ARRAY_KEYS:
            mine, theirs = getattr(self, f"_{key}"), np.asarray(state[key])
            if theirs.shape != mine.shape or theirs.dtype != mine.dtype:
                raise ValueError(f"state[{key!r}] must be {mine.shape} {mine.dtype}, got {theirs.shape} {theirs.dtype}")
        for key in _ARRAY_KEYS:
            getattr(self, f"_{key}")[...] = state[key]
        if self.priority_alpha:
            priority = np.asarray(state["priority"], np.float64)
            if priority.shape != self._priority.shape or not np.isfinite(priority).all():
                raise ValueError(f"state['priority'] must be ({self.capacity},) finite")
            self._priority[...] = priority
            self._max_priority = float(np.asarray(state["max_priority"])[0])
        self._next = ints["next_index"]
        self._open_first = ints["open_episode_first"]
        lo, hi = self.window
        self._count = int(self.is_valid(np.arange(lo, max(lo, hi - 1))).sum())


def bytes_per_transition(replay: FrameReplay) -> float:
    """[bytes/transition] all storage divided by sampleable transitions (benchmark figure)."""
    if len(replay) == 0:
        raise ValueError("bytes_per_transition needs a replay with at least one valid transition")
    return replay.nbytes / len(replay)
