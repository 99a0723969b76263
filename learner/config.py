"""The learner's configuration: replay, pacing and the DQN's hyper-parameters. Pure dataclasses
(no torch), so that a run's full config can be built, hashed and checked by either process.

Choices the paper leaves open, and why:

* ``target_update_period`` 1,000 updates: the usual hard sync of DQN-family code at this scale.
  The quick profile (``experiment/design/config.py``) averages instead (``target_tau`` 0.005 every
  update), acts with that average (``policy_net`` "target") and uses advantage learning
  (``al_alpha`` 0.9): its evaluation curves swung between 100% and 0% greedy success without
  them (README, "Learning that holds").
* ``train_period`` and ``updates_per_train`` 1: one update per received frame by default. The quick
  profile updates every 2 frames (it learned as fast and more stably in our tuning runs) and the
  paper profile every 4 frames, as Nature DQN does.
* ``learning_starts`` 1,000 frames: enough for the first mini-batches to span many episodes.
* ``reward_scale`` 0.01: the rewards are +200, -900 and -1; scaled, the TD errors stay within a
  few units, where the Huber loss (delta 1) and Adam at 0.001 behave.
* ``loss`` "huber" with ``huber_delta`` 1: a deviation, not a choice left open: the paper's loss
  is the squared TD error, L_i = E[(y_i - Q(s, a))^2] (``loss`` "squared", which the paper
  profile uses). Huber is quadratic within δ of the target, so on scaled rewards the two differ
  only for TD errors above one unit (100 reward points).
* ``network`` "auto": the dueling MLP for rays and the paper's pixel network
  (``mnih2013_dueling_cnn``, ``protocol/models.py``) for pixels; ``nature_dueling_cnn`` by name.
* ``grad_clip_norm`` 10: a guard against the rare -900 surprise, not a tuning knob.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from protocol.fields import DEFAULT_MAX_MESSAGE_BYTES
from protocol.models import ARCH_NAMES

DEVICES = ("auto", "cpu", "cuda")
# Where a learner trains unless told: "auto" is cuda when torch sees a GPU, else cpu (the numpy
# backend takes it as cpu). Every command's --device defaults to it.
DEFAULT_DEVICE = "auto"
MIN_MESSAGE_BYTES, MAX_MESSAGE_BYTES = 64 * 2**10, 2**30
LOSSES = ("huber", "squared")
NETWORKS = ("auto", *ARCH_NAMES)
MAX_N_STEP = 100  # [steps] bound of DQNConfig.n_step
MAX_LAYERS, MAX_UNITS = 64, 16_384  # bounds of DQNConfig.hidden (16,384² floats: 1 GB a layer)
MAX_GAMES = 256  # bound of LearnerConfig.games: each is a process, a key pair and a replay shard
# Fields added after runs were kept: at their default they are left out of the config hash, so a
# run written before them keeps its hash (``experiment.design.config.config_hash``).
LATER = {"later": True}


@dataclass(frozen=True)
class DQNConfig:
    """Dueling double DQN hyper-parameters (the paper's table where it gives them)."""

    lr: float = 1e-3  # Adam step size (paper)
    gamma: float = 0.99  # discount per step (paper)
    batch_size: int = 32  # [transitions] per update (paper)
    huber_delta: float = 1.0  # [scaled reward] Huber quadratic-to-linear point
    target_update_period: int = 1000  # [updates] between target-network updates
    # Fraction of the online weights blended into the target at each of those updates:
    # target <- (1 - tau) target + tau online. 1 is DQN's hard copy; small values with a period
    # of 1 are Polyak averaging (DDPG, SAC, Stable-Baselines3's tau).
    target_tau: float = 1.0
    # Advantage learning (Baird 1999; Bellemare et al. 2016, "Increasing the action gap"): the
    # target loses alpha (max_b Q_target(s, b) - Q_target(s, a)), which widens the gaps between
    # actions and keeps the optimal policy. 0: the plain double-DQN target.
    al_alpha: float = 0.0
    # Which network's weights the games act with and the evaluator and checkpoints get: "online",
    # as DQN does, or "target", which with Polyak averaging (target_tau < 1) is an exponential
    # average of the online weights over about 1 / target_tau updates (Polyak-Ruppert averaging:
    # it smooths the step-to-step noise of SGD at a constant step size).
    policy_net: str = "online"
    adam_eps: float = 1e-8  # Adam's epsilon (torch's default; Rainbow/Dopamine use 1.5e-4)
    grad_clip_norm: float = 10.0  # max global gradient L2 norm
    reward_scale: float = 0.01  # factor applied to the game's rewards before the TD target
    hidden: tuple[int, ...] = (256, 256)  # [units] hidden layers of the rays MLP
    # The TD loss: "huber" (delta huber_delta) or "squared", the paper's (y - Q(s, a))^2.
    loss: str = field(default="huber", metadata=LATER)
    # The network (protocol.models): "auto" (the MLP for rays, mnih2013_dueling_cnn for pixels)
    # or an architecture by name.
    network: str = field(default="auto", metadata=LATER)
    # [steps] k-step returns (Sutton 1988; Rainbow's n = 3): the target sums up to n_step
    # discounted rewards and bootstraps gamma^k from s_{t+k}, cut short at an episode's end.
    n_step: int = field(default=1, metadata=LATER)
    # Munchausen DQN (Vieillard et al. 2020), 0: off. The entropy temperature tau of the soft
    # policy pi = softmax(Q_target / tau) [scaled reward units]; the target becomes
    #   r + munchausen_alpha * clip(tau log pi(a|s), munchausen_clip, 0)
    #     + gamma^k (1 - terminated) sum_a' pi(a'|s') (Q_target(s', a') - tau log pi(a'|s'))
    # in place of the double-DQN max (it is a soft, KL-regularised relative of advantage
    # learning, which it excludes).
    munchausen_tau: float = field(default=0.0, metadata=LATER)
    munchausen_alpha: float = field(default=0.9, metadata=LATER)
    munchausen_clip: float = field(default=-1.0, metadata=LATER)  # [scaled reward] l_0 < 0
    # Prioritised replay (Schaul et al. 2016, proportional), 0: uniform. Transitions are drawn
    # with probability ~ (|TD error| + 1e-6)^alpha and their losses weighted by (N P)^-alpha over
    # the batch's largest (beta = alpha, Dopamine's Rainbow uses 0.5 for both); one game only.
    priority_alpha: float = field(default=0.0, metadata=LATER)

    def __post_init__(self) -> None:
        for name in ("lr", "huber_delta", "grad_clip_norm", "reward_scale", "adam_eps"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not value > 0 or not math.isfinite(value):
                raise ValueError(f"DQNConfig.{name} must be a finite number > 0, got {value!r}")
        if not isinstance(self.gamma, (int, float)) or not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"DQNConfig.gamma must be in [0, 1), got {self.gamma!r}")
        if not isinstance(self.al_alpha, (int, float)) or not 0.0 <= self.al_alpha < 1.0:
            raise ValueError(f"DQNConfig.al_alpha must be in [0, 1), got {self.al_alpha!r}")
        if self.policy_net not in ("online", "target"):
            raise ValueError(f"DQNConfig.policy_net must be 'online' or 'target', got "
                             f"{self.policy_net!r}")
        if not isinstance(self.target_tau, (int, float)) or not 0.0 < self.target_tau <= 1.0:
            raise ValueError(f"DQNConfig.target_tau must be in (0, 1], got {self.target_tau!r}")
        for name in ("batch_size", "target_update_period"):
            value = getattr(self, name)
            if type(value) is not int or value < 1:
                raise ValueError(f"DQNConfig.{name} must be an int >= 1, got {value!r}")
        if type(self.n_step) is not int or not 1 <= self.n_step <= MAX_N_STEP:
            raise ValueError(f"DQNConfig.n_step must be an int in [1, {MAX_N_STEP}], got "
                             f"{self.n_step!r}")
        for name, low, high in (("munchausen_tau", 0.0, 10.0), ("munchausen_alpha", 0.0, 1.0)):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not low <= value <= high:
                raise ValueError(f"DQNConfig.{name} must be in [{low}, {high}], got {value!r}")
        if not isinstance(self.munchausen_clip, (int, float)) or \
                not -1e3 <= self.munchausen_clip < 0:
            raise ValueError(f"DQNConfig.munchausen_clip must be in [-1000, 0), got "
                             f"{self.munchausen_clip!r}")
        if not isinstance(self.priority_alpha, (int, float)) or not 0 <= self.priority_alpha <= 1:
            raise ValueError(f"DQNConfig.priority_alpha must be in [0, 1], got "
                             f"{self.priority_alpha!r}")
        if self.munchausen_tau and self.al_alpha:
            raise ValueError("DQNConfig: munchausen_tau > 0 replaces advantage learning; set "
                             "al_alpha to 0 with it")
        if self.loss not in LOSSES:
            raise ValueError(f"DQNConfig.loss must be one of {LOSSES}, got {self.loss!r}")
        if self.network not in NETWORKS:
            raise ValueError(f"DQNConfig.network must be one of {NETWORKS}, got {self.network!r}")
        if not self.hidden or any(type(h) is not int or h < 1 for h in self.hidden):
            raise ValueError(f"DQNConfig.hidden must be positive ints, got {self.hidden!r}")
        if len(self.hidden) > MAX_LAYERS or max(self.hidden) > MAX_UNITS:
            raise ValueError(f"DQNConfig.hidden: at most {MAX_LAYERS} layers of at most "
                             f"{MAX_UNITS:,} units, got {self.hidden!r}")


@dataclass(frozen=True)
class LearnerConfig:
    """Replay, pacing and service settings of the learner process."""

    dqn: DQNConfig = field(default_factory=DQNConfig)
    init_from: str = ""  # checkpoint whose weights start the network ("" : random, from the seed)
    replay_capacity: int = 50_000  # [frames] (paper), shared by the games in equal shards
    games: int = 1  # games the learner serves; the run ends when all of them have ended
    learning_starts: int = 1_000  # [frames] stored before the first update
    train_period: int = 1  # [frames] an update round every this many received frames
    updates_per_train: int = 1  # [updates] per round
    credit_window: int = 2_000  # [frames] how far past the learner the game may run
    checkpoint_period: int = 0  # [frames] a weights checkpoint every this many (0: final only)
    # [frames] a full resumable state (weights, optimiser, replay, generators, counters) at the
    # end of the message that reaches each multiple (0: only when a game finishes). With one
    # update every train_period frames, that is every state_period / train_period updates.
    state_period: int = 5_000
    states_kept: int = 2  # newest state files kept (>= 2: the one before a damaged one survives)
    idle_timeout: float = 120.0  # [s] a connected game silent this long is treated as dead
    join_timeout: float = 120.0  # [s] waiting for the first game
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES  # [bytes] larger messages are rejected

    def __post_init__(self) -> None:
        for name in ("replay_capacity", "train_period", "updates_per_train", "credit_window",
                     "games"):
            value = getattr(self, name)
            if type(value) is not int or value < 1:
                raise ValueError(f"LearnerConfig.{name} must be an int >= 1, got {value!r}")
        if self.games > MAX_GAMES:
            raise ValueError(f"LearnerConfig.games must be at most {MAX_GAMES}, got {self.games!r}")
        if type(self.states_kept) is not int or self.states_kept < 2:
            raise ValueError(f"LearnerConfig.states_kept must be an int >= 2, got "
                             f"{self.states_kept!r}")
        for name in ("learning_starts", "checkpoint_period", "state_period"):
            value = getattr(self, name)
            if type(value) is not int or value < 0:
                raise ValueError(f"LearnerConfig.{name} must be an int >= 0, got {value!r}")
        if type(self.max_message_bytes) is not int or not \
                MIN_MESSAGE_BYTES <= self.max_message_bytes <= MAX_MESSAGE_BYTES:
            # 0 or -1 would refuse every message; the run's config checks that its games'
            # largest message fits (RunConfig).
            raise ValueError(f"LearnerConfig.max_message_bytes must be an int in "
                             f"[{MIN_MESSAGE_BYTES:,}, {MAX_MESSAGE_BYTES:,}], got "
                             f"{self.max_message_bytes!r}")
        for name in ("idle_timeout", "join_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LearnerConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.replay_capacity < self.dqn.batch_size + 8:
            raise ValueError(f"LearnerConfig.replay_capacity {self.replay_capacity} is too small "
                             f"for batches of {self.dqn.batch_size}")
        if self.dqn.priority_alpha and self.games != 1:
            raise ValueError(f"LearnerConfig.games: prioritised replay (dqn.priority_alpha) "
                             f"serves one game, got {self.games}")
