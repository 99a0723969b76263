"""The game process's loop: act, record, send; refresh the acting weights when they are due.

numpy only (never torch): the network is evaluated with ``protocol.models.forward``, checked
once when its weights arrive (``game/network.py``). The connection to the learner (Hello and
Welcome, credits, held messages, resend and reconnect) is the uplink's (``game/uplink.py``);
this loop never sees a socket.

Deterministic mode (the default)
    Frames are numbered t = 0, 1, ... At every multiple of K (``weight_period``) the game flushes
    what it has, asks for the weights of version t (they will act from frame t + lag) and, if
    t - lag > 0, waits for the version t - lag that it asked for lag frames ago
    (``protocol.schedule.WeightSchedule``, PROTOCOL.md section 6). So the weights that act at
    frame t are computed from exactly the transitions before frame K·floor(t/K) - lag, whatever
    the speed of either process, and the same seed gives the same run bit for bit. With lag = K
    the learner trains on one period while the game plays the next.

Async mode
    At every multiple of K the game asks for the learner's latest weights and acts with whatever
    arrived last, without waiting: throughput over reproducibility (the Ape-X way).

A learner that dies (PROTOCOL.md section 11) is the uplink's business: it holds every message
the learner has not yet made durable, reconnects, sends them again and asks again for the
weights awaited; the loop goes on where it was. A game that is itself new (nothing sent) but
finds the learner holding transitions of its id goes on from there with a new episode.
"""

from __future__ import annotations

import time

import numpy as np

from game.config import ActingConfig, EnvConfig, env_spec
from game.env import CollisionAvoidanceEnv
from game.network import Expert, Network
from game.outbox import Outbox
from game.policy import epsilon_t_greedy
from game.recording import EpisodeRecorder
from game.uplink import Uplink
from protocol.messages import OUTCOME_CODE, Bye
from protocol.progress import ProgressLine, rate
from protocol.schedule import LATEST, WeightSchedule
from protocol.security import Security
from protocol.transport import GameChannel


# [s] a game waits this long for its learner's Welcome. Generous: on a loaded machine a learner
# can take minutes to import its framework and bind, and a game that gives up fails its run.
# A real failure does not wait this long under ``train``, which stops the games as soon as the
# learner exits; a hand-started game with no learner says every WAIT_NOTICE s how long it waits.
HANDSHAKE_WAIT = 300.0


class GameClient:
    """Plays ``total_frames`` frames against a learner at ``endpoint``."""

    def __init__(self, env_config: EnvConfig, acting: ActingConfig, *, seed: int, config_hash: str,
                 endpoint: str, game_id: str = "game-0", handshake_timeout: float = HANDSHAKE_WAIT,
                 reply_timeout: float = 120.0, progress: bool = True,
                 recorder: EpisodeRecorder | None = None, security: Security | None = None) -> None:
        self.acting = acting
        self.game_id = game_id
        self.handshake_timeout = handshake_timeout
        self.spec = env_spec(env_config)
        self.schedule = WeightSchedule(acting.weight_period, acting.weight_lag)
        self.env = CollisionAvoidanceEnv(env_config.task, env_config.obs, n_rays=env_config.n_rays)
        layout_seed, action_seed = np.random.SeedSequence(seed).generate_state(2)
        self._layout_seed = int(layout_seed)
        self.rng = np.random.default_rng(int(action_seed))
        self.progress = ProgressLine(progress)
        self.uplink = Uplink(self.spec, self.schedule,
                             lambda: GameChannel(endpoint, game_id, security=security),
                             game_id=game_id, seed=seed, config_hash=config_hash, mode=acting.mode,
                             endpoint=endpoint, reply_timeout=reply_timeout, progress=self.progress)
        self.outbox = Outbox(self.spec, game_id)
        self.frames = 0  # transitions acted (= the next transition's seq)
        self.episodes = 0
        self.goals: list[bool] = []
        self.network: Network | None = None  # the student's weights acting now
        try:
            self.expert = Expert.load(acting.expert, self.spec) if acting.transfer.enabled else None
        except BaseException:
            self.uplink.close()  # the socket is open already: a refused expert leaks none
            raise
        self.recorder = recorder  # keeps every N-th episode for videos (game/recording.py)

    def run(self, total_frames: int) -> dict[str, float]:
        """Play, stream and refresh until ``total_frames``; returns a summary."""
        started = time.monotonic()
        acting, uplink = self.acting, self.uplink
        try:
            self.network = uplink.open(started + self.handshake_timeout)
            self.frames = uplink.sent  # 0, or where the learner holds this game up to
            obs, _ = self.env.reset(seed=self._layout_seed)
            self.outbox.start_episode(obs)
            self._start_recording()
            episode_return = 0.0

            def student_q() -> np.ndarray:  # Q-values are computed only on the branch using them
                assert self.network is not None  # open() gave the first weights
                return self.network.q_values(obs)

            expert = self.expert
            expert_q = (lambda: expert.q_values(obs)) if expert else None
            while self.frames < total_frames:
                t = self.frames
                if self.schedule.refreshes_at(t):
                    self._refresh_weights(t)
                epsilon = acting.explore_rate(t)
                action, branch = epsilon_t_greedy(epsilon, acting.transfer(t), student_q,
                                                  expert_q, self.rng, acting.transfer.top_k)
                obs, reward, terminated, truncated, info = self.env.step(action)
                self.outbox.record(obs, actions=action, rewards=reward, terminated=terminated,
                                   truncated=truncated, branch=branch, epsilon=epsilon,
                                   outcome=OUTCOME_CODE[(info["outcome"],
                                                         info["collided_with"])])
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
                    self.outbox.start_episode(obs)
                    self._start_recording()
                    episode_return = 0.0
                if len(self.outbox) >= acting.send_batch:
                    self._flush()
                self._show_progress(total_frames, started)
            self._flush()
            uplink.finish(Bye(game_id=self.game_id, frames=self.frames, episodes=self.episodes))
            self._show_progress(total_frames, started, force=True)
        finally:
            self.progress.close()
            uplink.close()
            if self.recorder:
                self.recorder.close()
        elapsed = time.monotonic() - started
        return {"frames": self.frames, "episodes": self.episodes, "seconds": elapsed,
                "reconnects": uplink.reconnects, "resent": uplink.resent,
                "success_rate_last_100": float(np.mean(self.goals[-100:])) if self.goals else 0.0}

    def _refresh_weights(self, t: int) -> None:
        """At refresh frame ``t``: everything before it sent, then the weights of PROTOCOL.md
        section 6 asked for (and, when due, waited for)."""
        self._flush()
        if self.acting.mode == "async":
            self.network = self.uplink.latest() or self.network
            self.uplink.ask(LATEST)
            return
        self.uplink.ask(t)  # acts from frame t + lag
        version = self.schedule.acting_version(t)
        if version is not None:
            self.network = self.uplink.weights(version)

    def _flush(self) -> None:
        if len(self.outbox):
            seq = self.frames - len(self.outbox)
            self.uplink.send(self.outbox.take(seq, blocked_seconds=self.uplink.blocked_seconds))

    def _start_recording(self) -> None:
        if self.recorder:
            self.recorder.start(self.episodes, self.frames, "train", self.env.layout)

    def _show_progress(self, total: int, started: float, force: bool = False) -> None:
        success = f"{np.mean(self.goals[-100:]):.0%}" if self.goals else "-"
        version = self.network.version if self.network else 0
        self.progress.update(
            f"game | frames {self.frames:,}/{total:,} | episodes {self.episodes:,} | "
            f"success(100) {success} | {rate(self.frames, time.monotonic() - started):,.0f} "
            f"frames/s | weights v{version:,}", force)


__all__ = ["GameClient"]
