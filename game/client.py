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

A learner that dies (PROTOCOL.md, "Reconnecting"): the game keeps every message the learner has
not yet made durable (Ack.durable_seq). When the connection breaks, it opens a new one and says
Hello again with what it has sent and what it still holds; it sends again, as the very same
messages, everything from the restarted learner's resume_seq, asks again for the weights it was
waiting for, and plays on. A game that is itself new (nothing sent) but finds the learner holding
transitions of its id goes on from there with a new episode.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from game.config import ActingConfig, EnvConfig
from game.env import CollisionAvoidanceEnv, observation_shape
from game.policy import epsilon_t_greedy
from game.recording import EpisodeRecorder
from protocol.messages import (
    OUTCOME_CODE, Ack, Bye, EnvSpec, Error, GetWeights, Hello, Message, Transitions,
    Weights, WeightsMsg, Welcome, check_weights,
)
from protocol.checkpoint import CheckpointError, load_weights
from protocol.fields import ProtocolError
from protocol.models import ArchSpec, q_values
from protocol.progress import ProgressLine, rate
from protocol.transport import GameChannel, PeerLost, PeerTimeout


def env_spec(env_config: EnvConfig) -> EnvSpec:
    """The EnvSpec a game announces for ``env_config``."""
    shape = observation_shape(env_config.obs, env_config.n_rays)
    pixels = env_config.obs == "pixels"
    return EnvSpec(task=env_config.task, obs_mode=env_config.obs, obs_shape=shape,
                   frame_shape=shape[1:] if pixels else shape,
                   obs_dtype="uint8" if pixels else "float32", n_actions=7,
                   stack=shape[0] if pixels else 1)


WAIT_NOTICE = 15.0  # [s] a game waiting for its learner says so this often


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
        self.endpoint, self.security = endpoint, security
        self.channel = GameChannel(endpoint, game_id, security=security)
        self.progress = ProgressLine(progress)
        self.frames = 0  # transitions acted (= the next transition's seq)
        self.sent = 0  # transitions sent
        self.credit = 0
        self.blocked_seconds = 0.0  # [s] waiting for credit
        self._durable = 0  # every seq below it is in a durable learner state
        self._held: deque[Transitions] = deque()  # sent, not yet durable: sent again if need be
        self._requested: set[int] = set()  # weight versions asked for and not yet received
        self._bye: Bye | None = None
        self._finished = False  # the learner acknowledged the Bye
        self.reconnects = 0
        self.resent = 0  # [frames] transitions sent again after reconnecting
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
            self._handshake_until(started + self.handshake_timeout)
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
            self._bye = Bye(game_id=self.game_id, frames=self.frames, episodes=self.episodes)
            self._send(self._bye)
            # The Bye's own Ack (no credit left, all durable), not just any: only then is the Bye
            # surely in, and the game may forget its transitions.
            self._wait(lambda: self._finished, "the final ack")
            self._show_progress(total_frames, started, force=True)
        finally:
            self.progress.close()
            self.channel.close()
            if self.recorder:
                self.recorder.close()
        elapsed = time.monotonic() - started
        return {"frames": self.frames, "episodes": self.episodes, "seconds": elapsed,
                "reconnects": self.reconnects, "resent": self.resent,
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
    def _handshake(self, timeout: float) -> int:
        """Hello, Welcome; returns the seq the stream goes on from (Welcome.resume_seq)."""
        held_from = self._held[0].seq if self._held else self.sent
        self.channel.send(Hello(game_id=self.game_id, seed=self.seed, config_hash=self.config_hash,
                                mode=self.acting.mode, env=self.spec, next_seq=self.sent,
                                held_from=held_from))
        deadline = time.monotonic() + timeout
        waited = 0.0
        while True:
            left = max(deadline - time.monotonic(), 0.0)
            if left > WAIT_NOTICE:  # say so every WAIT_NOTICE s, rather than wait in silence
                try:
                    welcome = self._recv(WAIT_NOTICE, "the learner's welcome")
                except PeerTimeout:
                    waited += WAIT_NOTICE
                    self.progress.close()
                    print(f"game {self.game_id}: waiting for the learner at {self.endpoint} "
                          f"({waited:.0f} of {round(timeout, 1):g} s)", file=sys.stderr, flush=True)
                    continue
            else:
                welcome = self._recv(left, "the learner's welcome")
            if isinstance(welcome, Welcome):
                break
            if not isinstance(welcome, (Ack, WeightsMsg)):
                raise RuntimeError(f"expected a welcome from the learner, got {welcome.kind}")
            # Easy to miss: a game that takes over its routing id from a dead process can get
            # the replies to that process's last messages before its own Welcome: not ours.
        if (welcome.weight_period, welcome.weight_lag) != (self.acting.weight_period,
                                                           self.acting.weight_lag):
            raise RuntimeError(
                f"the learner refreshes weights every {welcome.weight_period} frames with lag "
                f"{welcome.weight_lag}; this game is configured for {self.acting.weight_period} "
                f"and {self.acting.weight_lag}")
        start = welcome.resume_seq
        if self.arch is not None and welcome.arch != self.arch:
            raise RuntimeError(f"the learner came back with another network ({welcome.arch})")
        if tuple(welcome.arch.in_shape) != self.spec.obs_shape or \
                welcome.arch.n_actions != self.spec.n_actions:
            problem = (f"the learner's network {welcome.arch} does not fit this game's "
                       f"observations {self.spec.obs_shape} and {self.spec.n_actions} actions")
            self.channel.send(Error(code="mismatch", message=problem, in_reply_to="welcome"))
            raise RuntimeError(problem)
        self.arch = welcome.arch
        self.credit = welcome.credit
        if self.sent == 0:  # a new game: from 0, or where the learner holds this game up to
            self.frames = self.sent = self._durable = start
            self._use(welcome.weights)
            if start and self.acting.mode == "deterministic":
                # Going on at `start`, it will wait for the versions that a game playing from 0
                # would have asked for in the last lag frames: ask for them now.
                K = self.acting.weight_period
                for version in range(-(-(start - self.acting.weight_lag) // K) * K, start, K):
                    if version > 0:
                        self._requested.add(version)
                        self.channel.send(GetWeights(version=version))
            return start
        if not held_from <= start <= self.sent or (
                start < self.sent and not any(m.seq == start for m in self._held)):
            raise RuntimeError(f"the learner goes on from transition {start}, but this game can "
                               f"send only [{held_from}, {self.sent}) again")
        self.resent += self.sent - start
        self.sent = start  # _send_held sends the rest again, the very same messages
        self._send_held()
        for version in sorted(self._requested):
            self.channel.send(GetWeights(version=version))
        if self._bye is not None:
            self.channel.send(self._bye)
        return start

    def _reconnect(self, lost: PeerLost) -> None:
        """The learner is gone: wait for it to come back (a restart with --resume)."""
        self.progress.close()
        self.reconnects += 1
        print(f"game {self.game_id}: {lost}; waiting up to {self.reply_timeout:g} s for the learner "
              f"to come back (launch.py learner --resume RUN_DIR), holding transitions "
              f"{self._held[0].seq if self._held else self.sent:,}..{self.sent:,}", flush=True)
        self.channel.close()
        self.channel = GameChannel(self.endpoint, self.game_id, security=self.security)
        start = self._handshake_until(time.monotonic() + self.reply_timeout)
        print(f"game {self.game_id}: the learner is back; going on from transition {start:,}",
              flush=True)

    def _handshake_until(self, deadline: float) -> int:
        """Hello and Welcome, again on a new connection whenever the learner is lost before
        its Welcome (it died, or restarted, during the handshake), until ``deadline``: the
        first handshake and every later one alike. Returns the seq the stream goes on from."""
        while True:
            try:
                return self._handshake(max(deadline - time.monotonic(), 0.0))
            except PeerLost as lost:
                if time.monotonic() >= deadline:
                    raise
                self.progress.close()
                print(f"game {self.game_id}: {lost} before its welcome; trying again",
                      file=sys.stderr, flush=True)
                time.sleep(0.1)  # never a tight loop, whatever the peer does
                self.channel.close()
                self.channel = GameChannel(self.endpoint, self.game_id, security=self.security)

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
            self._send(GetWeights(version=-1))
            return
        self._requested.add(t)
        self._send(GetWeights(version=t))  # acts from frame t + lag
        if t - lag > 0:
            self._wait(lambda: t - lag in self.received, f"weights version {t - lag}")
            self._use(self.received.pop(t - lag))

    def _flush(self) -> None:
        if not len(self._outbox):
            return
        self._held.append(self._outbox.message(self.game_id, self.frames - len(self._outbox),
                                               self.spec.frame_shape,
                                               np.dtype(self.spec.obs_dtype),
                                               self.blocked_seconds))
        self._outbox = _Outbox()
        self._send_held()

    def _send_held(self) -> None:
        """Send the held messages from seq ``sent`` on, each once its credit has come."""
        while self._held and self.sent < self._held[-1].seq + len(self._held[-1].actions):
            msg = next(m for m in self._held if m.seq == self.sent)
            n, at = len(msg.actions), self.sent
            if at + n > self.credit:
                waited = time.monotonic()
                # Re-checked after the wait: a reconnection inside it may have sent msg already.
                self._wait(lambda: self.sent != at or at + n <= self.credit,
                           f"credit for frames {at}..")
                self.blocked_seconds += time.monotonic() - waited
                continue
            self.sent += n
            self._send(msg)

    def _send(self, msg: Message) -> None:
        try:
            self.channel.send(msg)
        except PeerLost as lost:
            self._reconnect(lost)

    def _handle(self, msg: Message) -> None:
        if isinstance(msg, Ack):
            if msg.next_seq > self.sent:
                raise RuntimeError(f"the learner acknowledged transitions up to {msg.next_seq}, "
                                   f"but this game has sent only {self.sent}")
            self.credit = max(self.credit, msg.credit)
            self._durable = max(self._durable, msg.durable_seq)
            # PROTOCOL.md: the answer to Bye is the one Ack with no credit beyond next_seq.
            self._finished |= self._bye is not None and \
                msg.next_seq == msg.credit == msg.durable_seq == self.frames
            while self._held and self._held[0].seq + len(self._held[0].actions) <= self._durable:
                self._held.popleft()
        elif isinstance(msg, WeightsMsg):
            version = msg.weights.version
            if self.acting.mode == "async" or version in self._requested:  # else: not asked for
                self.received[version] = msg.weights
                self._requested.discard(version)
        else:
            raise RuntimeError(f"unexpected {msg.kind} message from the learner")

    def _recv(self, timeout: float, what: str) -> Message:
        try:
            return self.channel.recv(timeout, what)
        except ProtocolError as exc:  # answered, then the game stops: its learner is broken
            self.channel.send(Error.about(exc))
            raise RuntimeError(f"the learner sent a bad message while the game waited for "
                               f"{what}: {exc}") from None

    def _drain(self) -> None:
        try:
            while self.channel.poll(0):
                self._handle(self._recv(0, "a message"))
        except PeerLost as lost:
            if not self._finished:  # after the Bye's own Ack, a learner that closes is done
                self._reconnect(lost)

    def _wait(self, ready, what: str) -> None:  # type: ignore[no-untyped-def]
        self._drain()
        deadline = time.monotonic() + self.reply_timeout
        while not ready():
            left = deadline - time.monotonic()
            try:
                self._handle(self._recv(max(left, 0.0), what))
            except PeerLost as lost:
                self._reconnect(lost)
                deadline = time.monotonic() + self.reply_timeout

    def _show_progress(self, total: int, started: float, force: bool = False) -> None:
        success = f"{np.mean(self.goals[-100:]):.0%}" if self.goals else "-"
        self.progress.update(
            f"game | frames {self.frames:,}/{total:,} | episodes {self.episodes:,} | "
            f"success(100) {success} | {rate(self.frames, time.monotonic() - started):,.0f} "
            f"frames/s | weights v{self.acting_version:,}", force)


__all__ = ["GameClient", "env_spec"]
