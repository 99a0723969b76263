"""The transitions a game has acted and not yet handed to its uplink, and the message they make.

One ``Transitions`` message per ``take`` (PROTOCOL.md section 4): for each transition the newest
frame of s_{t+1} (pixels: the last of the stacked frames; rays: the whole vector), the action,
reward, terminated/truncated, branch, ε and outcome; and, for a transition that starts an
episode, that episode's first frame (``first_frames``, one per ``episode_start``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.messages import EnvSpec, Transitions


@dataclass
class Columns:
    """Transitions as lists, one per field of the message."""

    frames: list[np.ndarray] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    terminated: list[bool] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)
    episode_start: list[bool] = field(default_factory=list)
    first_frames: list[np.ndarray] = field(default_factory=list)
    branch: list[int] = field(default_factory=list)
    epsilon: list[float] = field(default_factory=list)
    outcome: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.actions)

    def message(self, game_id: str, seq: int, frame_shape: tuple[int, ...],
                dtype: np.dtype, blocked_seconds: float = 0.0) -> Transitions:
        """These transitions as one message, the first of them ``seq``."""
        return Transitions(
            game_id=game_id, seq=seq, frames=np.stack(self.frames).astype(dtype, copy=False),
            actions=np.array(self.actions, np.uint8), rewards=np.array(self.rewards, np.float32),
            terminated=np.array(self.terminated, bool), truncated=np.array(self.truncated, bool),
            episode_start=np.array(self.episode_start, bool),
            first_frames=(np.stack(self.first_frames).astype(dtype, copy=False) if self.first_frames
                          else np.zeros((0, *frame_shape), dtype)),
            branch=np.array(self.branch, np.uint8), epsilon=np.array(self.epsilon, np.float32),
            outcome=np.array(self.outcome, np.uint8), blocked_seconds=blocked_seconds)


class Outbox:
    """A game's transitions acted but not yet sent (one message per ``take``)."""

    def __init__(self, spec: EnvSpec, game_id: str) -> None:
        self.spec, self.game_id = spec, game_id
        self._columns = Columns()
        self._start: np.ndarray | None = None  # the next transition starts an episode here

    def __len__(self) -> int:
        return len(self._columns)

    def frame(self, obs: np.ndarray) -> np.ndarray:
        """What one transition carries: the newest pixel frame, or the whole ray vector."""
        return obs[-1] if self.spec.obs_mode == "pixels" else obs

    def start_episode(self, obs: np.ndarray) -> None:
        """The next transition recorded starts an episode whose first observation is ``obs``."""
        self._start = self.frame(obs)

    def record(self, action: int, reward: float, terminated: bool, truncated: bool, branch: int,
               epsilon: float, outcome: int, obs: np.ndarray) -> None:
        """One transition, ending in observation ``obs``."""
        box = self._columns
        box.episode_start.append(self._start is not None)
        if self._start is not None:
            box.first_frames.append(self._start)
            self._start = None
        box.frames.append(self.frame(obs))
        box.actions.append(action)
        box.rewards.append(reward)
        box.terminated.append(terminated)
        box.truncated.append(truncated)
        box.branch.append(branch)
        box.epsilon.append(epsilon)
        box.outcome.append(outcome)

    def take(self, seq: int, blocked_seconds: float = 0.0) -> Transitions:
        """The message of every transition recorded (the first of them is ``seq``); empties it."""
        msg = self._columns.message(self.game_id, seq, self.spec.frame_shape,
                                    np.dtype(self.spec.obs_dtype), blocked_seconds)
        self._columns = Columns()
        return msg
