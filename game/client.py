"""The game process's loop: act, stream transitions to the learner, refresh the acting weights.

numpy only (never torch): the network is evaluated with ``protocol.models.q_values``.

Deterministic mode (the default)
    Frames are numbered t = 0, 1, ... At every multiple of K (``weight_period``) the game flushes
    what it has, asks for the weights of version t (they will act from frame t + lag) and, if
    t - lag > 0, waits for the version t - lag that it asked for lag frames ago. So the weights that
    act at frame t are computed from exactly the transitions before frame K·floor(t/K) - lag,
    whatever the speed of either process, and the same seed gives the same run bit for bit.
    With lag = K the learner trains on one period while the game plays the next.

Async mode
    At every multiple of K the game asks for the learner's latest weights and acts with whatever
    arrived last, without waiting: throughput over reproducibility (the Ape-X way).

Flow control: the game never sends a transition with seq >= the learner's last credit; it blocks
(with a timeout) on the learner's Acks instead. Every wait has a timeout: a silent learner is a
dead one, and the game exits with a message saying so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from game.config import ActingConfig, EnvConfig
from game.env import CollisionAvoidanceEnv, observation_shape
from game.policy import epsilon_t_greedy
from game.recording import EpisodeRecorder
from protocol.messages import (
    OUTCOME_CODE, Ack, Bye, EnvSpec, GetWeights, Hello, Message, Transitions, Weights, WeightsMsg,
    Welcome, check_weights,
)
from protocol.checkpoint import CheckpointError, load_weights
from protocol.models import ArchSpec, q_values
from protocol.progress import ProgressLine, rate
from protocol.transport import GameChannel


def env_spec(env_config: EnvConfig) -> EnvSpec:
    """The EnvSpec a game announces for ``env_config``."""
    shape = observation_shape(env_config.obs, env_config.n_rays)
    pixels = env_config.obs == "pixels"
    return EnvSpec(task=env_config.task, obs_mode=env_config.obs, obs_shape=shape,
                   frame_shape=shape[1:] if pixels else shape,
                   obs_dtype="uint8" if pixels else "float32", n_actions=7,
                   stack=shape[0] if pixels else 1)


@dataclass
class _Outbox:
    """Transitions acted but not yet sent, as lists (one message per flush)."""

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
        return Transitions(
            game_id=game_id, seq=seq, frames=np.stack(self.frames).astype(dtype, copy=False),
            actions=np.array(self.actions, np.uint8), rewards=np.array(self.rewards, np.float32),
            terminated=np.array(self.terminated, bool), truncated=np.array(self.truncated, bool),
            episode_start=np.array(self.episode_start, bool),
            first_frames=(np.stack(self.first_frames).astype(dtype, copy=False) if self.first_frames
                          else np.zeros((0, *frame_shape), dtype)),
            branch=np.array(self.branch, np.uint8), epsilon=np.array(self.epsilon, np.float32),
            outcome=np.array(self.outcome, np.uint8), blocked_seconds=blocked_seconds)


class GameClient:
    """Plays ``total_frames`` frames against a learner at ``endpoint``."""

    def __init__(self, env_config: EnvConfig, acting: ActingConfig, *, seed: int, config_hash: str,
                 endpoint: str, game_id: str = "game-0", handshake_timeout: float = 60.0,
                 reply_timeout: float = 120.0, progress: bool = True,
                 recorder: EpisodeRecorder | None = None, security=None) -> None:
        self.env_config = env_config
        self.acting = acting
        self.seed = seed
        self.config_hash = config_hash
        self.game_id = game_id
        self.handshake_timeout = handshake_timeout
        self.reply_timeout = reply_timeout
        self.spec = env_spec(env_config)
        self.env = CollisionAvoidanceEnv(env_config.task, env_config.obs, n_rays=env_config.n_rays)
        layout_seed, action_seed = np.random.SeedSequence(seed).generate_state(2)
        self._layout_seed = int(layout_seed)
        self.rng = np.random.default_rng(int(action_seed))
        self.channel = GameChannel(endpoint, game_id, security=security)
        self.progress = ProgressLine(progress)
        self.frames = 0  # transitions acted (= the next transition's seq)
        self.sent = 0  # transitions sent
        self.credit = 0
        self.blocked_seconds = 0.0  # [s] waiting for credit
        self._acked = 0  # every seq below it is processed by the learner
        self.episodes = 0
        self.goals: list[bool] = []
        self.received: dict[int, Weights] = {}
        self.acting_version = 0
        self.arch: ArchSpec | None = None
        self.params: dict[str, np.ndarray] = {}
        self._outbox = _Outbox()
        self.expert = self._load_expert() if acting.transfer.enabled else None
        self.recorder = recorder  # keeps every N-th episode for replays (game/recording.py)

    def _load_expert(self) -> tuple[ArchSpec, dict[str, np.ndarray]]:
        """The expert network followed on the transfer branch (numpy, from its checkpoint)."""
        arch, params, _ = load_weights(Path(self.acting.expert))
        if tuple(arch.in_shape) != self.spec.obs_shape or arch.n_actions != self.spec.n_actions:
            raise CheckpointError(f"expert {self.acting.expert} takes {arch.in_shape} -> "
                                  f"{arch.n_actions} actions, but this game gives "
                                  f"{self.spec.obs_shape} and has {self.spec.n_actions} actions")
        return arch, params

    # ------------------------------------------------------------------------------- main loop
    def run(self, total_frames: int) -> dict[str, float]:
        """Play, stream and refresh until ``total_frames``; returns a summary."""
        started = time.monotonic()
        try:
            self._handshake()
            obs, _ = self.env.reset(seed=self._layout_seed)
            start_frame: np.ndarray | None = self._frame(obs)  # the next transition starts here
            self._start_recording()
            episode_return = 0.0
            schedule, K = self.acting.epsilon, self.acting.weight_period
            transfer = self.acting.transfer
            expert_q = (lambda: q_values(self.expert[0], self.expert[1], obs[None])[0]) \
                if self.expert else None
            while self.frames < total_frames:
                if self.frames and self.frames % K == 0:
                    self._refresh_weights()
                epsilon = schedule(self.frames)
                action, branch = epsilon_t_greedy(
                    epsilon, transfer(self.frames),
                    lambda: q_values(self.arch, self.params, obs[None])[0], expert_q, self.rng,
                    transfer.top_k)
                obs, reward, terminated, truncated, info = self.env.step(action)
                self._record(start_frame, action, reward, terminated, truncated, branch, epsilon,
                             OUTCOME_CODE[(info["outcome"], info["collided_with"])], self._frame(obs))
                start_frame = None
                self.frames += 1
                episode_return += reward
                if self.recorder:
                    self.recorder.step(action, reward, epsilon, branch)
                if terminated or truncated:
                    if self.recorder:
                        self.recorder.end(info["outcome"], info["collided_with"], episode_return)
                    self.episodes += 1
                    self.goals.append(info["outcome"] == "goal")
                    obs, _ = self.env.reset()
                    start_frame = self._frame(obs)
                    self._start_recording()
                    episode_return = 0.0
                if len(self._outbox) >= self.acting.send_batch:
                    self._flush()
                self._show_progress(total_frames, started)
            self._flush()
            self.channel.send(Bye(game_id=self.game_id, frames=self.frames, episodes=self.episodes))
            self._wait(lambda: self._acked >= self.frames, "the final ack")
            self._show_progress(total_frames, started, force=True)
        finally:
            self.progress.close()
            self.channel.close()
            if self.recorder:
                self.recorder.close()
        elapsed = time.monotonic() - started
        return {"frames": self.frames, "episodes": self.episodes, "seconds": elapsed,
                "success_rate_last_100": float(np.mean(self.goals[-100:])) if self.goals else 0.0}

    def _start_recording(self) -> None:
        if self.recorder:
            self.recorder.start(self.episodes, self.frames, "train", self.env.layout)

    def _frame(self, obs: np.ndarray) -> np.ndarray:
        """What one transition carries: the newest pixel frame, or the whole ray vector."""
        return obs[-1] if self.spec.obs_mode == "pixels" else obs

    def _record(self, start_frame: np.ndarray | None, action: int, reward: float,
                terminated: bool, truncated: bool, branch: int, epsilon: float, outcome: int,
                frame: np.ndarray) -> None:
        box = self._outbox
        box.episode_start.append(start_frame is not None)
        if start_frame is not None:
            box.first_frames.append(start_frame)
        box.frames.append(frame)
        box.actions.append(action)
        box.rewards.append(reward)
        box.terminated.append(terminated)
        box.truncated.append(truncated)
        box.branch.append(branch)
        box.epsilon.append(epsilon)
        box.outcome.append(outcome)

    # ------------------------------------------------------------------------------- protocol
    def _handshake(self) -> None:
        self.channel.send(Hello(game_id=self.game_id, seed=self.seed, config_hash=self.config_hash,
                                mode=self.acting.mode, env=self.spec))
        welcome = self.channel.recv(self.handshake_timeout, "the learner's welcome")
        if not isinstance(welcome, Welcome):
            raise RuntimeError(f"expected a welcome from the learner, got {welcome.kind}")
        if (welcome.weight_period, welcome.weight_lag) != (self.acting.weight_period,
                                                           self.acting.weight_lag):
            raise RuntimeError(
                f"the learner refreshes weights every {welcome.weight_period} frames with lag "
                f"{welcome.weight_lag}; this game is configured for {self.acting.weight_period} "
                f"and {self.acting.weight_lag}")
        self.arch = welcome.arch
        self.credit = welcome.credit
        self._use(welcome.weights)

    def _use(self, weights: Weights) -> None:
        assert self.arch is not None
        check_weights(weights, self.arch)
        self.params = dict(weights.params)
        self.acting_version = weights.version

    def _refresh_weights(self) -> None:
        self._flush()
        t, lag = self.frames, self.acting.weight_lag
        if self.acting.mode == "async":
            self._drain()
            if self.received:
                self._use(self.received.pop(max(self.received)))
                self.received.clear()
            self.channel.send(GetWeights(version=-1))
            return
        self.channel.send(GetWeights(version=t))  # acts from frame t + lag
        if t - lag > 0:
            self._wait(lambda: t - lag in self.received, f"weights version {t - lag}")
            self._use(self.received.pop(t - lag))

    def _flush(self) -> None:
        n = len(self._outbox)
        if not n:
            return
        if self.sent + n > self.credit:
            waited = time.monotonic()
            self._wait(lambda: self.sent + n <= self.credit, f"credit for frames {self.sent}..")
            self.blocked_seconds += time.monotonic() - waited
        self.channel.send(self._outbox.message(self.game_id, self.sent, self.spec.frame_shape,
                                               np.dtype(self.spec.obs_dtype),
                                               self.blocked_seconds))
        self.sent += n
        self._outbox = _Outbox()

    def _handle(self, msg: Message) -> None:
        if isinstance(msg, Ack):
            self.credit = max(self.credit, msg.credit)
            self._acked = max(self._acked, msg.next_seq)
        elif isinstance(msg, WeightsMsg):
            self.received[msg.weights.version] = msg.weights
        else:
            raise RuntimeError(f"unexpected {msg.kind} message from the learner")

    def _drain(self) -> None:
        while self.channel.poll(0):
            self._handle(self.channel.recv(0, "a message"))

    def _wait(self, ready, what: str) -> None:  # type: ignore[no-untyped-def]
        self._drain()
        deadline = time.monotonic() + self.reply_timeout
        while not ready():
            left = deadline - time.monotonic()
            self._handle(self.channel.recv(max(left, 0.0), what))

    def _show_progress(self, total: int, started: float, force: bool = False) -> None:
        success = f"{np.mean(self.goals[-100:]):.0%}" if self.goals else "-"
        self.progress.update(
            f"game | frames {self.frames:,}/{total:,} | episodes {self.episodes:,} | "
            f"success(100) {success} | {rate(self.frames, time.monotonic() - started):,.0f} "
            f"frames/s | weights v{self.acting_version:,}", force)


__all__ = ["GameClient", "env_spec"]
