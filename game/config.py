"""The game process's configuration: what it plays and how it acts. Pure dataclasses, and the
EnvSpec a game announces for its environment (``env_spec``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from game.env import OBS_MODES, observation_shape
from game.policy import EpsilonSchedule, TransferSchedule
from game.rays import DEFAULT_N_RAYS
from game.world import TASKS
from protocol.messages import EnvSpec

MODES = ("deterministic", "async")


@dataclass(frozen=True)
class EnvConfig:
    """Which environment the game runs."""

    task: str = "source"  # a game.world.TASKS name: "source", "target", "clutter" or "crowd"
    obs: str = "rays"  # "pixels" or "rays"
    n_rays: int = DEFAULT_N_RAYS  # rays for obs="rays"

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"EnvConfig.task: unknown task {self.task!r}; known: {sorted(TASKS)}")
        if self.obs not in OBS_MODES:
            raise ValueError(f"EnvConfig.obs: unknown observation mode {self.obs!r}; known: {OBS_MODES}")
        if not 4 <= self.n_rays <= 256:
            raise ValueError(f"EnvConfig.n_rays must be in 4..256, got {self.n_rays}")


@dataclass(frozen=True)
class ActingConfig:
    """How the game acts and how it keeps its acting weights fresh."""

    epsilon: EpsilonSchedule = field(default_factory=EpsilonSchedule)
    transfer: TransferSchedule = field(default_factory=TransferSchedule)  # off unless β0 > 0
    expert: str = ""  # path of the expert's checkpoint, followed on the transfer branch
    weight_period: int = 500  # [frames] K: the acting weights are refreshed every K frames
    weight_lag: int = 500  # [frames] at frame m·K the game acts with the weights of frame m·K - lag
    mode: str = "deterministic"  # "deterministic" (bit-reproducible) or "async" (latest weights)
    send_batch: int = 50  # [frames] transitions per message (also flushed at every K boundary)
    # ε-greedy with its random-action rate matched to an ε_T-greedy schedule's (issue 26's
    # control of exploration): with β0 > 0 here and no transfer phase of its own, the game
    # explores with ε(t)·(1 − p(t)), p this schedule's transfer probability, the rate at which
    # ε_T-greedy under it takes random actions. Off (β0 0) by default; left out of the config
    # hash at its default (a field added after runs were kept).
    explore_matched: TransferSchedule = field(default=TransferSchedule(),
                                              metadata={"later": True})

    def __post_init__(self) -> None:
        if self.weight_period < 1:
            raise ValueError(f"ActingConfig.weight_period must be >= 1, got {self.weight_period}")
        if self.weight_lag < 0 or self.weight_lag % self.weight_period:
            raise ValueError("ActingConfig.weight_lag must be a non-negative multiple of "
                             f"weight_period ({self.weight_period}), got {self.weight_lag}")
        if self.mode not in MODES:
            raise ValueError(f"ActingConfig.mode must be one of {MODES}, got {self.mode!r}")
        if self.transfer.enabled and not self.expert:
            raise ValueError("ActingConfig.expert: a transfer phase (transfer_belief > 0) needs "
                             "the path of an expert checkpoint")
        if not 1 <= self.send_batch <= self.weight_period:
            raise ValueError(f"ActingConfig.send_batch must be in 1..weight_period "
                             f"({self.weight_period}), got {self.send_batch}")
        if self.explore_matched.enabled and self.transfer.enabled:
            raise ValueError("ActingConfig.explore_matched matches plain ε-greedy to an ε_T-greedy "
                             "schedule: it cannot be combined with a transfer phase of its own")

    def explore_rate(self, frame: int) -> float:
        """The probability of the random-action branch's ε at ``frame``: ε(t), or ε(t)·(1 − p(t))
        with ``explore_matched``."""
        epsilon = self.epsilon(frame)
        if self.explore_matched.enabled:
            epsilon *= 1.0 - self.explore_matched(frame)
        return epsilon


def env_spec(env_config: EnvConfig) -> EnvSpec:
    """The EnvSpec a game announces for ``env_config``."""
    shape = observation_shape(env_config.obs, env_config.n_rays)
    pixels = env_config.obs == "pixels"
    return EnvSpec(task=env_config.task, obs_mode=env_config.obs, obs_shape=shape,
                   frame_shape=shape[1:] if pixels else shape,
                   obs_dtype="uint8" if pixels else "float32", n_actions=7,
                   stack=shape[0] if pixels else 1)
