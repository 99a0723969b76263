"""The learner process's service: handshakes, ingest at a fixed update ratio, weights out.

One loop, one thread, in a fixed order, which is what makes a run reproducible:

1. Hello → check the protocol version (the codec), the EnvSpec, the mode and the config hash
   against this learner's, and that a place is free (``games`` of them), then Welcome (run id,
   architecture, weights version 0, K, lag, credit) or Error.
2. Transitions → check (shape, dtype, actions, seq, episode boundaries across batches), then
   ingest each transition in order: store it in its game's replay shard; count the frame; every
   ``train_period`` frames of all games together (once ``learning_starts`` are stored) do
   ``updates_per_train`` updates. Then Ack with the new credit. So the number of updates per frame
   is fixed by the config, whatever the relative speed of the processes, and a game blocks when
   it is ``credit_window`` frames ahead of the learner.
3. GetWeights(v) → the weights as they were when every game had sent v frames (deferred until
   then); GetWeights(-1) → the current weights at once (async mode).
4. Bye → Ack once all of that game's transitions are processed; when ``games`` games have ended
   (Bye, or silence past ``idle_timeout``) and none is connected, the final checkpoint is written.

Many games (Ape-X style): each game has its own id, seed and replay shard; their transitions
interleave in one sampled replay. In deterministic mode the interleaving is fixed: messages are
processed in rounds, one message from each game per round in game-id order, so the run does not
depend on arrival order (every game of a run sends the same sequence of message sizes, since
they flush at the same frame counts). What deterministic mode cannot keep: a game that dies
mid-run (the others go on in rounds without it, and the result then depends on when it died).
Async mode processes messages as they arrive.

A bad message gets an Error reply and is otherwise ignored; the learner keeps running. A game that
dies mid-episode leaves its open episode unfinished: it is never sampled past its last stored
transition and never counted as an episode.
"""

from __future__ import annotations

import json
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from learner.accounting import Accounting
from learner.backends import Backend
from learner.config import LearnerConfig
from learner.metrics import EpisodeLog
from learner.replay import FrameReplay, ShardedReplay
from protocol.checkpoint import save_weights
from protocol.messages import (
    Ack, Bye, EnvSpec, Error, GetWeights, Hello, Message, ProtocolError, Transitions, Weights,
    WeightsMsg, Welcome,
)
from protocol.models import ArchSpec
from protocol.progress import ProgressLine
from protocol.transport import LearnerChannel


class LearnerStopped(RuntimeError):
    """The learner could not finish the run (a dead or incompatible game)."""


@dataclass
class _Session:
    identity: bytes
    game_id: str
    replay: FrameReplay
    next_seq: int = 0  # transitions processed
    received_seq: int = 0  # transitions received and checked (>= next_seq while queued)
    episode_open: bool = False  # the last transition received did not end its episode
    queue: deque[Transitions] = field(default_factory=deque)  # received, not yet processed
    bye: bool = False  # said Bye; ends once its queue is processed
    last_seen: float = field(default_factory=time.monotonic)


class LearnerServer:
    """Serves ``config.games`` games; see the module docstring."""

    def __init__(self, config: LearnerConfig, spec: EnvSpec, arch: ArchSpec, backend: Backend, *,
                 seed: int, config_hash: str, run_dir: Path, endpoint: str, weight_period: int,
                 weight_lag: int, mode: str = "deterministic", total_frames: int | None = None,
                 progress: bool = True, security=None) -> None:
        self.config, self.spec, self.arch, self.backend = config, spec, arch, backend
        self.config_hash, self.run_dir, self.mode = config_hash, run_dir, mode
        self.weight_period, self.weight_lag = weight_period, weight_lag
        self.total_frames = total_frames
        self.run_id = f"{run_dir.name}-{uuid.uuid4().hex[:8]}"
        self.replay = ShardedReplay(config.replay_capacity, config.games, spec.frame_shape,
                                    np.dtype(spec.obs_dtype), spec.stack)
        # Sampling randomness is separate from the network's initialisation stream.
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        self.channel = LearnerChannel(endpoint, config.max_message_bytes, security=security)
        self.endpoint = self.channel.endpoint
        run_dir.mkdir(parents=True, exist_ok=True)
        self.episodes = EpisodeLog(run_dir / "episodes.jsonl")
        self.frames = 0  # transitions processed, all games together
        self.sessions: dict[bytes, _Session] = {}
        self.ended = 0  # sessions that said Bye or went silent
        self.snapshots: dict[int, Weights] = {0: self._weights(0)}
        self.pending: list[tuple[bytes, int]] = []
        self.done = False
        self.errors_sent = 0
        self.progress = ProgressLine(progress)
        self.accounting = Accounting(backend.batch_size)
        # A line of counters about once a second: rates over any window can be read off later.
        self._metrics = (run_dir / "learner_metrics.jsonl").open("a", encoding="utf-8")
        self._metrics_at = 0.0

    # ------------------------------------------------------------------------------- loop
    def serve(self) -> None:
        """Run until every game has ended; LearnerStopped on a dead or incompatible run."""
        last_message = time.monotonic()
        try:
            while not self.done:
                if not self.channel.poll(0.2):
                    self._drop_silent()
                    if not self.sessions and time.monotonic() - last_message > \
                            self.config.join_timeout:
                        if not self.ended:
                            raise LearnerStopped(
                                f"no game connected for {self.config.join_timeout:g} s on "
                                f"{self.endpoint}; stopping")
                        # Some games came and went; the others never came: finish with theirs.
                        print(f"learner: {self.ended} of {self.config.games} games came; no "
                              f"other joined within {self.config.join_timeout:g} s; finishing",
                              flush=True)
                        self.done = True
                        continue
                    self._show_progress()
                    continue
                last_message = time.monotonic()
                identity, msg = self.channel.recv()
                try:
                    if isinstance(msg, ProtocolError):
                        raise msg
                    self._dispatch(identity, msg)
                except ProtocolError as exc:
                    self._reply_error(identity, exc)
                    if isinstance(msg, Hello) and not self.sessions and not self.ended:
                        # A refused first handshake is a configuration error: it ends the run
                        # on both sides with the same message, not a wait for a game that fits.
                        raise LearnerStopped(f"handshake refused: {exc.message}") from None
                self._show_progress()
            self._finish()
        finally:
            self.progress.close()
            self.episodes.close()
            self._metrics.close()
            self.channel.close()

    def _dispatch(self, identity: bytes, msg: Message) -> None:
        if isinstance(msg, Hello):
            self._hello(identity, msg)
            return
        session = self.sessions.get(identity)
        if session is None:
            raise ProtocolError("out_of_order", f"{msg.kind} before a successful hello", msg.kind)
        session.last_seen = time.monotonic()
        if isinstance(msg, Transitions):
            self._receive(session, msg)
        elif isinstance(msg, GetWeights):
            self._get_weights(identity, msg.version)
        elif isinstance(msg, Bye):
            if msg.frames != session.received_seq:
                raise ProtocolError("mismatch", f"Bye.frames: the learner received "
                                    f"{session.received_seq} transitions, the game says "
                                    f"{msg.frames}", msg.kind)
            session.bye = True
        else:
            raise ProtocolError("unknown_kind", f"a learner does not accept {msg.kind!r}", msg.kind)
        self._process()

    # ------------------------------------------------------------------------------- handshake
    def _hello(self, identity: bytes, hello: Hello) -> None:
        if identity in self.sessions or any(s.game_id == hello.game_id
                                            for s in self.sessions.values()):
            raise ProtocolError("out_of_order", f"game {hello.game_id} is already connected",
                                hello.kind)
        if len(self.sessions) + self.ended >= self.config.games:
            raise ProtocolError("out_of_order", f"this learner serves {self.config.games} "
                                f"game(s) and has no place left for {hello.game_id}", hello.kind)
        if hello.env != self.spec:
            raise ProtocolError("mismatch", f"environment differs: the game runs {hello.env}, "
                                f"the learner expects {self.spec}", hello.kind)
        if hello.mode != self.mode:
            raise ProtocolError("mismatch", f"mode differs: the game runs {hello.mode}, the "
                                f"learner {self.mode}", hello.kind)
        if hello.config_hash != self.config_hash:
            raise ProtocolError("mismatch", f"config hash differs: game {hello.config_hash}, "
                                f"learner {self.config_hash}; start both from the same config",
                                hello.kind)
        try:
            shard = self.replay.shard(hello.game_id)
        except ValueError as exc:
            raise ProtocolError("out_of_order", str(exc), hello.kind) from None
        self.sessions[identity] = _Session(identity, hello.game_id, shard)
        self.accounting.game(hello.game_id)
        self.channel.send(identity, Welcome(
            run_id=self.run_id, arch=self.arch, weights=self.snapshots[0],
            weight_period=self.weight_period, weight_lag=self.weight_lag,
            credit=self.config.credit_window))

    # ------------------------------------------------------------------------------- ingest
    def _receive(self, session: _Session, batch: Transitions) -> None:
        batch.check(self.spec, session.received_seq)
        if session.episode_open == bool(batch.episode_start[0]) and batch.seq > 0:
            want = "continue the open episode" if session.episode_open else "start an episode"
            raise ProtocolError("bad_field", f"Transitions.episode_start: transition {batch.seq} "
                                f"must {want}", batch.kind)
        end = batch.seq + len(batch.actions)
        if self._lockstep and (batch.seq // self.weight_period !=
                               (end - 1) // self.weight_period):
            raise ProtocolError("bad_field", f"Transitions: in deterministic mode with several "
                                f"games a message must not cross a multiple of K = "
                                f"{self.weight_period} (got {batch.seq}..{end - 1})", batch.kind)
        session.received_seq = end
        session.episode_open = not bool(batch.terminated[-1] or batch.truncated[-1])
        session.queue.append(batch)
        counters = self.accounting.game(session.game_id)
        counters.frames, counters.blocked_seconds = end, batch.blocked_seconds

    @property
    def _lockstep(self) -> bool:
        return self.mode == "deterministic" and self.config.games > 1

    def _process(self) -> None:
        """Ingest what may be ingested now, in the mode's order; Ack, serve, end sessions."""
        if not self._lockstep:
            for session in list(self.sessions.values()):
                while session.queue:
                    self._ingest(session, session.queue.popleft())
        else:
            # Rounds: one message per game in game-id order, once every game has one waiting
            # and all the games the run expects have joined.
            while (len(self.sessions) + self.ended == self.config.games and self.sessions
                   and all(s.queue for s in self.sessions.values())):
                for session in sorted(self.sessions.values(), key=lambda s: s.game_id):
                    self._ingest(session, session.queue.popleft())
                self._snapshot_if_due()
        for identity, session in list(self.sessions.items()):
            if identity not in self.sessions:  # ended meanwhile, by a nested _process
                continue
            if session.bye and not session.queue:
                self.channel.send(identity, Ack(next_seq=session.next_seq,
                                                credit=session.next_seq))
                self._end(identity)

    def _ingest(self, session: _Session, batch: Transitions) -> None:
        cfg, game = self.config, session.game_id
        first = iter(batch.first_frames)
        for i in range(len(batch.actions)):
            if batch.episode_start[i]:
                session.replay.add_first(next(first))
                self.episodes.start(game)
            session.replay.add_step(int(batch.actions[i]), float(batch.rewards[i]),
                                    bool(batch.terminated[i]), bool(batch.truncated[i]),
                                    batch.frames[i])
            self.frames += 1
            session.next_seq += 1
            self.episodes.step(float(batch.rewards[i]), int(batch.branch[i]),
                               float(batch.epsilon[i]), int(batch.outcome[i]), self.frames, game)
            if self.frames >= cfg.learning_starts and self.frames % cfg.train_period == 0:
                for _ in range(cfg.updates_per_train):
                    self.backend.update(self.replay.sample(self.backend.batch_size, self.rng))
            if not self._lockstep:
                self._snapshot_if_due()
            if cfg.checkpoint_period and self.frames % cfg.checkpoint_period == 0:
                self._save(f"frames_{self.frames:09d}")
        self.channel.send(session.identity, Ack(next_seq=session.next_seq,
                                                credit=session.next_seq + cfg.credit_window))

    def _version(self) -> int:
        """Frames per game that every game has reached (= all frames with one game)."""
        if self.mode == "async" or len(self.sessions) <= 1:
            return self.frames
        return min(s.next_seq for s in self.sessions.values())

    def _snapshot_if_due(self) -> None:
        version = self._version()
        if version % self.weight_period or version in self.snapshots or version == 0:
            return
        self.snapshots[version] = self._weights(version)
        # Keep what a GetWeights can still ask for: versions >= (newest - lag - K).
        oldest = version - self.weight_lag - self.weight_period
        for old in [v for v in self.snapshots if 0 < v < oldest]:
            del self.snapshots[old]
        self._serve_pending()

    def _weights(self, version: int) -> Weights:
        return Weights(version=version, arch_name=self.arch.name, params=self.backend.params())

    def _end(self, identity: bytes) -> None:
        del self.sessions[identity]
        self.ended += 1
        self.pending = [(i, v) for i, v in self.pending if i != identity]
        if self.ended >= self.config.games and not self.sessions:
            self.done = True
        elif self._lockstep:
            self._process()  # the others may now have full rounds

    def _drop_silent(self) -> None:
        now = time.monotonic()
        for identity, session in list(self.sessions.items()):
            if identity in self.sessions and now - session.last_seen > self.config.idle_timeout:
                self.progress.close()
                print(f"learner: game {session.game_id} silent for {now - session.last_seen:.0f} s"
                      f" (limit {self.config.idle_timeout:g} s): treated as dead; its unfinished "
                      "episode is dropped and the other games go on", flush=True)
                self._end(identity)

    # ------------------------------------------------------------------------------- weights
    def _get_weights(self, identity: bytes, version: int) -> None:
        if version == -1:
            self._send_weights(identity, self._weights(self.frames))
            return
        if version % self.weight_period:
            raise ProtocolError("bad_field", f"GetWeights.version: expected a multiple of "
                                f"weight_period {self.weight_period} or -1, got {version}",
                                "get_weights")
        if version <= self._version() and version not in self.snapshots:
            raise ProtocolError("bad_field", f"GetWeights.version {version} is too old; the "
                                f"oldest kept is {min(self.snapshots)}", "get_weights")
        self.pending.append((identity, version))
        self._serve_pending()

    def _serve_pending(self) -> None:
        still = []
        for identity, version in self.pending:
            if version in self.snapshots:
                self._send_weights(identity, self.snapshots[version])
            else:
                still.append((identity, version))
        self.pending = still

    def _send_weights(self, identity: bytes, weights: Weights) -> None:
        session = self.sessions.get(identity)
        if session:
            self.accounting.game(session.game_id).served_version = weights.version
        self.channel.send(identity, WeightsMsg(weights=weights))

    # ------------------------------------------------------------------------------- output
    def _reply_error(self, identity: bytes, exc: ProtocolError) -> None:
        self.errors_sent += 1
        self.progress.close()
        print(f"learner: rejected a message: {exc.code}: {exc.message}", flush=True)
        self.channel.send(identity, Error.about(exc))

    def _show_progress(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._metrics_at < 0.5:
            return
        self._metrics_at = now
        record = self.accounting.record(self.frames, self.backend.n_updates,
                                        self.episodes.episodes, self.channel.bytes_in,
                                        self.channel.bytes_out)
        self.accounting.write(self._metrics, record)
        self.progress.update(self.accounting.line(record, self.total_frames,
                                                  self.episodes.success_rate), force)

    def _save(self, name: str) -> Path:
        return save_weights(self.run_dir / "checkpoints" / f"{name}.safetensors",
                            self.arch, self.backend.params(),
                            {"version": self.frames, "config_hash": self.config_hash,
                             "task": self.spec.task, "obs_mode": self.spec.obs_mode,
                             "run_id": self.run_id})

    def _finish(self) -> None:
        self._show_progress(force=True)
        path = self._save("final")
        elapsed = time.monotonic() - self.accounting.started
        summary = {"frames": self.frames, "updates": self.backend.n_updates,
                   "episodes": self.episodes.episodes, "seconds": round(elapsed, 3),
                   "success_rate_last_100": self.episodes.success_rate,
                   "replay_bytes": self.replay.nbytes, "errors_sent": self.errors_sent,
                   "bytes_in": self.channel.bytes_in, "bytes_out": self.channel.bytes_out,
                   "games": self.ended, "final_checkpoint": str(path.relative_to(self.run_dir))}
        (self.run_dir / "learner_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
