"""Acting policies, as pure functions of a frame count, Q-values and a random generator.

ε_T-greedy (section 3.2 of the paper; plain ε-greedy is the case β0 = 0). For frame t:

* transfer, with probability p1 = β0 (1 − t / T_tran) while t < T_tran, else 0: one of the
  expert's ``top_k`` best actions (k = 3 in the paper), chosen uniformly (branch ``TRANSFER``);
* explore, with probability p2 = ε (1 − p1): a uniformly random action (branch ``EXPLORE``);
* exploit, with probability p3 = (1 − ε)(1 − p1): the argmax of the student's own Q-values
  (branch ``EXPLOIT``; ties go to the lowest action index).

ε is annealed linearly from ``start`` to ``end`` over the first ``anneal_frames`` frames, then held
(paper: 1.0 → 0.1 over 1 million frames). T_tran is the transfer period, β0 the initial transfer
belief.

Every step draws exactly the same four random numbers whatever the branch (two uniforms for the
branches, one random action, one top-k index), so the stream of random numbers, and so a run,
does not depend on which branch was taken or on how long the Q-values took to compute. Q-values
are computed only on the branch that needs them.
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


@dataclass(frozen=True)
class TransferSchedule:
    """The transfer phase of ε_T-greedy; ``transfer_belief`` 0 turns it off (plain ε-greedy)."""

    transfer_belief: float = 0.0  # β0: probability of the transfer action at frame 0 (paper: 0.9)
    transfer_period: int = 1_000_000  # [frames] T_tran: the transfer phase ends here
    top_k: int = 3  # the transfer action is one of the expert's top-k actions (paper: 3)

    def __post_init__(self) -> None:
        if not 0.0 <= self.transfer_belief <= 1.0:
            raise ValueError(f"TransferSchedule.transfer_belief must be in [0, 1], "
                             f"got {self.transfer_belief}")
        if self.transfer_period < 1:
            raise ValueError(f"TransferSchedule.transfer_period must be >= 1, "
                             f"got {self.transfer_period}")
        if not 1 <= self.top_k <= N_ACTIONS:
            raise ValueError(f"TransferSchedule.top_k must be in 1..{N_ACTIONS}, got {self.top_k}")

    @property
    def enabled(self) -> bool:
        return self.transfer_belief > 0

    def __call__(self, frame: int) -> float:
        """p1, the probability of the transfer branch at ``frame``."""
        if frame >= self.transfer_period:
            return 0.0
        return self.transfer_belief * (1.0 - max(frame, 0) / self.transfer_period)


def greedy(q_values: np.ndarray) -> int:
    """The best action of one row of Q-values (lowest index on ties)."""
    return int(np.argmax(q_values))


def top_k(q_values: np.ndarray, k: int) -> np.ndarray:
    """The indices of the k largest Q-values, best first (lowest index first on ties)."""
    return np.argsort(-np.asarray(q_values), kind="stable")[:k]


def epsilon_t_greedy(epsilon: float, p_transfer: float, q_fn: Callable[[], np.ndarray],
                     expert_q_fn: Callable[[], np.ndarray] | None, rng: np.random.Generator,
                     k: int = 3) -> tuple[int, int]:
    """(action, branch) under ε_T-greedy (module docstring); ``expert_q_fn`` may be None when
    ``p_transfer`` is 0."""
    u_transfer, u_explore = rng.random(2)
    random_action = int(rng.integers(N_ACTIONS))
    pick = int(rng.integers(k))  # all four drawn on every branch: see the module docstring
    if u_transfer < p_transfer:
        assert expert_q_fn is not None, "a transfer probability > 0 needs an expert"
        return int(top_k(expert_q_fn(), k)[pick]), TRANSFER
    if u_explore < epsilon:
        return random_action, EXPLORE
    return greedy(q_fn()), EXPLOIT


def epsilon_greedy(epsilon: float, q_fn: Callable[[], np.ndarray],
                   rng: np.random.Generator) -> tuple[int, int]:
    """(action, branch) under plain ε-greedy: ε_T-greedy with no transfer phase."""
    return epsilon_t_greedy(epsilon, 0.0, q_fn, None, rng)
