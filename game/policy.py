"""Acting policies, as pure functions of a step count, Q-values and a random generator.

ε-greedy (the paper's source task): ε is annealed linearly from ``start`` to ``end`` over the first
``anneal_frames`` frames, then held at ``end`` (paper: 1.0 → 0.1 over 1 million frames). With
probability ε the action is uniform over the seven actions (branch ``EXPLORE``), otherwise it is
the argmax of the network's Q-values (branch ``EXPLOIT``; ties go to the lowest action index).

Every step draws exactly the same random numbers whatever the branch (one uniform for the branch,
one action index), so the stream of random numbers, and so a run, does not depend on which branch
was taken or on how long the Q-values took to compute.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from game.world import N_ACTIONS

#: Which branch of the policy chose an action; recorded with every transition.
EXPLOIT, EXPLORE, TRANSFER = 0, 1, 2
BRANCH_NAMES = ("exploit", "explore", "transfer")


@dataclass(frozen=True)
class EpsilonSchedule:
    """Linear annealing of the exploration rate."""

    start: float = 1.0  # ε at frame 0
    end: float = 0.1  # ε from ``anneal_frames`` on
    anneal_frames: int = 1_000_000  # [frames] length of the linear ramp

    def __post_init__(self) -> None:
        for name in ("start", "end"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"EpsilonSchedule.{name} must be in [0, 1], got {value}")
        if self.anneal_frames < 1:
            raise ValueError(f"EpsilonSchedule.anneal_frames must be >= 1, got {self.anneal_frames}")

    def __call__(self, frame: int) -> float:
        """ε at ``frame`` (0-based count of frames acted so far)."""
        fraction = min(max(frame, 0) / self.anneal_frames, 1.0)
        return self.start + fraction * (self.end - self.start)


def greedy(q_values: np.ndarray) -> int:
    """The best action of one row of Q-values (lowest index on ties)."""
    return int(np.argmax(q_values))


def epsilon_greedy(epsilon: float, q_fn: Callable[[], np.ndarray],
                   rng: np.random.Generator) -> tuple[int, int]:
    """(action, branch) under ε-greedy; ``q_fn`` is called only on the exploit branch."""
    explore = rng.random() < epsilon
    random_action = int(rng.integers(N_ACTIONS))  # drawn on both branches: see module docstring
    if explore:
        return random_action, EXPLORE
    return greedy(q_fn()), EXPLOIT
