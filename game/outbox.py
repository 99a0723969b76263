"""The transitions a game has acted and not yet handed to its uplink, and the message they make.

One ``Transitions`` message per ``take`` (PROTOCOL.md section 4): for each transition the newest
frame of s_{t+1} (pixels: the last of the stacked frames; rays: the whole vector), whether it
starts an episode, and the step's values of every other per-transition field (action, reward,
terminated/truncated, branch, ε, outcome); and, for a transition that starts an episode, that
episode's first frame (``first_frames``, one per ``episode_start``). The columns are the
message's own (``Transitions.per_transition``): a field added to the message is recorded here
by name, with no list to extend.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from protocol.fields import schema
from protocol.messages import EnvSpec, Transitions

OUTBOX_OWN = ("frames", "episode_start")  # per-transition fields the outbox fills itself


class Columns:
    """Transitions as lists: one per per-transition field of the message, and first_frames."""

    def __init__(self) -> None:
        self.lists: dict[str, list[Any]] = {
            name: [] for name in (*Transitions.per_transition(), "first_frames")}

    def __len__(self) -> int:
        return len(self.lists["actions"])

    def message(self, game_id: str, seq: int, frame_shape: tuple[int, ...], dtype: np.dtype,
                **reports: float) -> Transitions:
        """These transitions as one message, the first of them ``seq``; ``reports``: the game's
        figures about itself (``Transitions.reports``, blocked_seconds)."""
        arrays: dict[str, np.ndarray] = {}
        for name, _, _, rule in schema(Transitions):
            if name not in self.lists:
                continue
            values = self.lists[name]
            if len(rule.dtypes) == 1:  # one dtype on the wire: actions uint8, rewards float32, ...
                arrays[name] = np.array(values, rule.dtypes[0])
            else:  # frames and first_frames: the EnvSpec's dtype
                arrays[name] = (np.stack(values).astype(dtype, copy=False) if values
                                else np.zeros((0, *frame_shape), dtype))
        return Transitions(game_id=game_id, seq=seq, **arrays, **reports)


class Outbox:
    """A game's transitions acted but not yet sent (one message per ``take``)."""

    def __init__(self, spec: EnvSpec, game_id: str) -> None:
        self.spec, self.game_id = spec, game_id
        self._columns = Columns()
        self._start: np.ndarray | None = None  # the next transition starts an episode here
        self._step_fields = set(Transitions.per_transition()) - set(OUTBOX_OWN)

    def __len__(self) -> int:
        return len(self._columns)

    def frame(self, obs: np.ndarray) -> np.ndarray:
        """What one transition carries: the newest pixel frame, or the whole ray vector."""
        return obs[-1] if self.spec.obs_mode == "pixels" else obs

    def start_episode(self, obs: np.ndarray) -> None:
        """The next transition recorded starts an episode whose first observation is ``obs``."""
        self._start = self.frame(obs)

    def record(self, obs: np.ndarray, **step: Any) -> None:
        """One transition, ending in observation ``obs``; ``step``: its value of every other
        per-transition field, by the message's names (actions=, rewards=, terminated=, ...)."""
        if step.keys() != self._step_fields:
            raise TypeError(f"Outbox.record: expected the fields {sorted(self._step_fields)}, "
                            f"got {sorted(step)}")
        lists = self._columns.lists
        lists["episode_start"].append(self._start is not None)
        if self._start is not None:
            lists["first_frames"].append(self._start)
            self._start = None
        lists["frames"].append(self.frame(obs))
        for name, value in step.items():
            lists[name].append(value)

    def take(self, seq: int, **reports: float) -> Transitions:
        """The message of every transition recorded (the first of them is ``seq``), with the
        game's ``reports`` (blocked_seconds=...); empties it."""
        msg = self._columns.message(self.game_id, seq, self.spec.frame_shape,
                                    np.dtype(self.spec.obs_dtype), **reports)
        self._columns = Columns()
        return msg
