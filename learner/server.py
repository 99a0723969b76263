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
4. Bye → a state, then the final Ack once all of that game's transitions are processed; when all
   ``games`` games have finished, or none is connected and none comes back within
   ``join_timeout``, the final checkpoint is written.

Many games (Ape-X style): each game has its own id, seed and replay shard; their transitions
interleave in one sampled replay. In deterministic mode the interleaving is fixed: messages are
processed in rounds, one message from each game per round in game-id order, so the run does not
depend on arrival order (every game of a run sends the same sequence of message sizes, since
they flush at the same frame counts). What deterministic mode cannot keep: a game that dies
mid-run or comes back as a new process. That ends the rounds for the rest of the run (said on the
console): the others go on with their messages processed as they arrive. A learner that dies is
another matter: resumed, it gives the very same run. Async mode processes messages as they arrive.

A bad message gets an Error reply and is otherwise ignored; the learner keeps running.

Faults (PROTOCOL.md, section 11):

* Durable state. Every ``state_period`` frames (at the end of the message, or round, that reaches a
  multiple) and whenever a game has finished, the learner writes its whole state atomically
  (``learner/resume.py``, ``learner/state.py``): weights, optimiser, replay, the sampling
  generator, every counter and each game's stream position. Acks carry ``durable_seq``, the
  position in the oldest state kept: the game may forget what lies below it and keeps the rest
  to send again, so a resume from any kept state loses nothing. SIGTERM or SIGINT stops the
  learner at the next message boundary, with a state written. ``resume=True`` starts from the
  newest state of ``run_dir``.
* A game reconnecting (its Hello says it has sent [0, next_seq) and holds [held_from, next_seq))
  goes on from the learner's count for it, resume_seq in the Welcome: the game sends again what
  the learner lacks, so nothing is lost or counted twice, and in deterministic mode the run is the
  same as an uninterrupted one.
* A game that comes back as a new process (next_seq 0) for a game id the learner already holds
  goes on from resume_seq with a new episode. Its unfinished episode ends where its last stored
  transition ends: it is never sampled past it and never counted as an episode (no line in
  episodes.jsonl). A run with such a rejoin is not reproducible.
* A new Hello for a game id that is still connected replaces the old connection (the old process
  is taken to be dead). The learner repeats a silent game's last Ack about once a second: if no
  connection has its id any more, the game is dead and dropped at once. A connected game is
  dropped only when silent past ``idle_timeout`` while the learner owes it nothing. A dropped
  game may come back the same way, while the others go on.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import signal
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from learner.accounting import Accounting
from learner.backends import Backend, NonFiniteUpdate
from learner.config import LearnerConfig
from learner.metrics import EpisodeLog
from learner.replay import FrameReplay, ShardedReplay
from learner.resume import LOGS, Stream, capture, check_resumable, restore
from learner.state import (
    latest_state, list_states, refuse_new_run, refuse_unwritable, save_state,
)
from learner.tensorboard import TB_DIR, EventWriter
from protocol.checkpoint import (
    EVAL_DIR, EVAL_END, EVAL_LOG, CheckpointError, clear_evaluation, save_weights, snapshot_path,
    snapshots,
)
from protocol.fields import PRINTABLE_LIMIT, ProtocolError, printable
from protocol.messages import (
    Ack, Bye, EnvSpec, Error, GetWeights, Hello, Message, Transitions, Weights,
    WeightsMsg, Welcome,
)
from protocol.models import ArchSpec
from protocol.progress import ProgressLine
from protocol.transport import LearnerChannel


PROBE_AFTER = 1.0  # [s] of silence before the learner checks that a game's connection exists
WAIT_NOTICE = 15.0  # [s] a learner waiting for its games says so this often


@contextlib.contextmanager
def _readable_state(path: Path):  # type: ignore[no-untyped-def]
    """A state whose digest checks out but whose contents lack what this learner reads (another
    version wrote it, or it was forged): a CheckpointError naming it, not a KeyError."""
    try:
        yield
    except (KeyError, TypeError, IndexError) as exc:
        raise CheckpointError(f"learner state {path} lacks what this learner needs "
                              f"({type(exc).__name__}: {exc}): it was written by another "
                              "version of the learner, or damaged; resume from another state "
                              "or start a new run") from None


class LearnerStopped(RuntimeError):
    """The learner could not finish the run (a dead or incompatible game)."""


@dataclass
class _Session:
    identity: bytes
    game_id: str
    replay: FrameReplay
    stream: Stream
    received_seq: int = 0  # transitions received and checked (>= stream.next_seq while queued)
    credit: int = 0  # [frames] the game may send seqs below it (the last credit granted)
    episode_open: bool = False  # the last transition received did not end its episode
    queue: deque[Transitions] = field(default_factory=deque)  # received, not yet processed
    bye: bool = False  # said Bye; ends once its queue is processed
    probed: float = 0.0  # [s] monotonic time of the last repeated Ack (_drop_silent)
    last_seen: float = field(default_factory=time.monotonic)


class LearnerServer:
    """Serves ``config.games`` games; see the module docstring."""

    def __init__(self, config: LearnerConfig, spec: EnvSpec, arch: ArchSpec, backend: Backend, *,
                 seed: int, config_hash: str, run_dir: Path, endpoint: str, weight_period: int,
                 weight_lag: int, mode: str = "deterministic", total_frames: int | None = None,
                 progress: bool = True, backend_name: str = "", resume: bool = False,
                 security=None, eval_period: int = 0) -> None:
        self.config, self.spec, self.arch, self.backend = config, spec, arch, backend
        self.config_hash, self.run_dir, self.mode = config_hash, run_dir, mode
        self.weight_period, self.weight_lag = weight_period, weight_lag
        self.total_frames = total_frames
        self.backend_name = backend_name
        self.eval_period = eval_period  # [frames] an evaluation snapshot every this many
        self.run_id = f"{run_dir.name}-{uuid.uuid4().hex[:8]}"
        self.replay = ShardedReplay(config.replay_capacity, config.games, spec.frame_shape,
                                    np.dtype(spec.obs_dtype), spec.stack)
        # Sampling randomness is separate from the network's initialisation stream.
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        refuse_unwritable(run_dir)  # before the socket: a read-only directory starts nothing
        self._refused = ""  # the last refused handshake, for the join timeout's message
        self.channel = LearnerChannel(endpoint, config.max_message_bytes, security=security)
        self.endpoint = self.channel.endpoint
        self.security = security
        run_dir.mkdir(parents=True, exist_ok=True)
        restored = latest_state(run_dir) if resume else None
        if restored:  # before the logs are opened: they are cut back to the state's point
            with _readable_state(restored[0]):
                check_resumable(self, restored[0], restored[2])
        else:  # a new learner: logs of one that died before its first state go
            refuse_new_run(run_dir, "launch.py learner --resume")
            for name in LOGS:
                (run_dir / name).unlink(missing_ok=True)
            shutil.rmtree(run_dir / TB_DIR, ignore_errors=True)  # an earlier start's curves
        # This learner has not finished; a new one's weights were never evaluated.
        clear_evaluation(run_dir, fresh=not restored)
        self._eval_seen: tuple[float, dict | None] = (0.0, None)  # eval.jsonl's mtime, last point
        self.episodes = EpisodeLog(run_dir / "episodes.jsonl")
        self.frames = 0  # transitions processed, all games together
        self.sessions: dict[bytes, _Session] = {}
        self.streams: dict[str, Stream] = {}  # game id -> its stream, in order of arrival
        self.snapshots: dict[int, Weights] = {0: self._weights(0)}
        self.pending: list[tuple[bytes, int]] = []
        self.done = False
        self.degraded = False  # lockstep rounds given up (a game died or came back new)
        self.errors_sent = 0
        self.progress = ProgressLine(progress)
        self.accounting = Accounting(backend.batch_size)
        # A line of counters about once a second: rates over any window can be read off later.
        self.metrics_file = (run_dir / "learner_metrics.jsonl").open("a", encoding="utf-8")
        # TensorBoard (tensorboard --logdir runs): each training episode, and the learner's
        # counters, loss and Q-values with every metrics row; steps are frames.
        self.tb = EventWriter(run_dir, "learner")
        self.episodes.on_episode = self._tb_episode
        self.last_update: dict[str, float] = {}
        self.metrics_file_at = 0.0
        self._state_frames = 0  # frames at the last state written
        # Each kept state's stream positions, oldest first: Acks advertise the oldest, so that
        # the games still hold what a resume from any kept state needs.
        self._kept: deque[dict[str, int]] = deque(maxlen=config.states_kept)
        self._stop_signal: int | None = None
        self.state_path: Path | None = None
        if restored:
            with _readable_state(restored[0]):
                self._restore(*restored)

    # ------------------------------------------------------------------------------- loop
    def serve(self) -> None:
        """Run until every game has ended; LearnerStopped on a dead or incompatible run, or on
        SIGTERM/SIGINT (after writing a state to resume from)."""
        last_message, said_waiting = time.monotonic(), 0.0
        restore_signals = self._catch_signals()
        try:
            while not self.done and self._stop_signal is None:
                if not self.channel.poll(0.2):
                    self._drop_silent()
                    waited = time.monotonic() - last_message
                    if not self.sessions and waited >= said_waiting + WAIT_NOTICE and \
                            waited < self.config.join_timeout:
                        said_waiting += WAIT_NOTICE  # rather than wait in silence
                        self.progress.close()
                        print(f"learner: waiting for {'a game' if not self.streams else 'the games'}"
                              f" on {self.endpoint} ({said_waiting:.0f} of "
                              f"{self.config.join_timeout:g} s)", file=sys.stderr, flush=True)
                    if not self.sessions and time.monotonic() - last_message > \
                            self.config.join_timeout:
                        if not self.streams:
                            refused = (f" (a handshake was refused: {self._refused})"
                                       if self._refused else "")
                            raise LearnerStopped(
                                f"no game connected for {self.config.join_timeout:g} s on "
                                f"{self.endpoint}{refused}; stopping")
                        # Some games came and went; the others never came (back): finish.
                        finished = sum(s.status == "finished" for s in self.streams.values())
                        print(f"learner: {finished} of {self.config.games} games finished; no "
                              f"other (re)joined within {self.config.join_timeout:g} s; "
                              "finishing", flush=True)
                        self.done = True
                        continue
                    self._show_progress()
                    continue
                last_message, said_waiting = time.monotonic(), 0.0
                identity, msg = self.channel.recv()
                try:
                    if isinstance(msg, ProtocolError):
                        raise msg
                    self._dispatch(identity, msg)
                except ProtocolError as exc:
                    self._reply_error(identity, exc)
                    if isinstance(msg, Hello):
                        # Answered, and the learner goes on: a stranger's Hello must not end
                        # the run; a game with the wrong config ends on its side, and the
                        # join timeout below names the last refusal.
                        self._refused = f"{exc.code}: {exc.message}"
                self._show_progress()
            if self._stop_signal is not None:
                path = self._save_state()
                raise LearnerStopped(
                    f"stopped by signal {signal.Signals(self._stop_signal).name} after "
                    f"{self.frames:,} frames; state written to {path}; go on with "
                    f"{self.resume_command()}")
            self._finish()
        finally:
            restore_signals()
            self.progress.close()
            self.episodes.close()
            self.metrics_file.close()
            self.tb.close()
            self.channel.close()

    def _catch_signals(self):  # type: ignore[no-untyped-def]
        """SIGTERM and SIGINT stop the loop between messages (main thread only); returns the
        function that puts the previous handlers back."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def stop(signum, frame):  # type: ignore[no-untyped-def]
            self._stop_signal = signum

        old = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT)}
        return lambda: [signal.signal(sig, handler) for sig, handler in old.items()]

    def _dispatch(self, identity: bytes, msg: Message) -> None:
        if isinstance(msg, Error):  # never answered (PROTOCOL.md): logged, and that is all
            self._say(f"a peer sent an error: {msg.code}: {msg.message}")
            return
        if isinstance(msg, Hello):
            self._check_sender(identity, msg.game_id, msg)
            self._hello(identity, msg)
            return
        session = self.sessions.get(identity)
        if session is None:
            raise ProtocolError("out_of_order", f"{msg.kind} before a successful hello", msg.kind)
        if isinstance(msg, (Transitions, Bye)):
            self._check_sender(identity, msg.game_id, msg)
        session.last_seen = time.monotonic()
        if isinstance(msg, Transitions):
            self._receive(session, msg)
        elif isinstance(msg, GetWeights):
            self._get_weights(session, msg.version)
        elif isinstance(msg, Bye):
            if msg.frames != session.received_seq:
                raise ProtocolError("mismatch", f"Bye.frames: the learner received "
                                    f"{session.received_seq} transitions, the game says "
                                    f"{msg.frames}", msg.kind)
            session.bye = True
        else:
            raise ProtocolError("unknown_kind", f"a learner does not accept {msg.kind!r}", msg.kind)
        self._process()

    @staticmethod
    def _check_sender(identity: bytes, game_id: str, msg: Message) -> None:
        """A game speaks only for itself: game_id must be its socket's routing id."""
        if game_id.encode() != identity:
            raise ProtocolError("mismatch", f"{type(msg).__name__}.game_id {game_id!r} is not "
                                f"the sender's routing id {identity[:64]!r}", msg.kind)

    # ------------------------------------------------------------------------------- handshake
    def _hello(self, identity: bytes, hello: Hello) -> None:
        game = hello.game_id
        if hello.env != self.spec:
            raise ProtocolError("mismatch", f"environment differs: the game runs {hello.env}, "
                                f"the learner expects {self.spec}", hello.kind)
        if hello.mode != self.mode:
            raise ProtocolError("mismatch", f"mode differs: the game runs {hello.mode}, the "
                                f"learner {self.mode}", hello.kind)
        if hello.config_hash != self.config_hash:
            raise ProtocolError("mismatch", f"config hash differs: game {hello.config_hash}, "
                                f"learner {self.config_hash}; start both from the same config "
                                f"(the fields that differ: launch.py config-diff "
                                f"{self.run_dir / 'config.json'} THE_GAMES_CONFIG)", hello.kind)
        stream = self.streams.get(game)
        if stream is None and len(self.streams) >= self.config.games:
            raise ProtocolError("out_of_order", f"this learner serves {self.config.games} "
                                f"game(s) and has no place left for {game}", hello.kind)
        held = stream.next_seq if stream else 0  # what the learner holds of this game
        if stream is not None and stream.status == "finished" and hello.next_seq not in (0, held):
            raise ProtocolError("out_of_order", f"game {game} has already finished this run "
                                f"with {held} transitions", hello.kind)
        rejoin = False
        if not hello.held_from <= held <= hello.next_seq:
            if hello.next_seq:
                raise ProtocolError("mismatch", f"the learner holds transitions [0, {held}) of "
                                    f"{game}, but the game can send only [{hello.held_from}, "
                                    f"{hello.next_seq}) again, so transitions would be lost or "
                                    "counted twice", hello.kind)
            rejoin = True  # a new process for a game that was here: a new episode from `held`
        for old in [s for s in self.sessions.values() if s.game_id == game]:
            self._say(f"game {game} connected again: its previous connection is dropped")
            # Its stream stays active, so no round moves on without it and a deterministic run
            # stays the same; its received but unprocessed messages go with the old session
            # (the Welcome's resume_seq asks for them again).
            del self.sessions[old.identity]
            self.pending = [(i, v) for i, v in self.pending if i != old.identity]
        shard = self.replay.shard(game)
        stream = self.streams.setdefault(game, Stream())
        if rejoin:
            self._say(f"game {game} came back as a new process: it goes on from transition "
                      f"{held:,}" + (" and its unfinished episode is dropped"
                                     if stream.episode_open else ""))
            stream.episode_open = False  # its next batch starts an episode (ends the open one)
            self._degrade(f"game {game} came back as a new process")
        # A finished game may come back too (its last Ack was lost): it says Bye again.
        stream.status, stream.since = "active", time.monotonic()
        self.sessions[identity] = _Session(identity, game, shard, stream, received_seq=held,
                                           episode_open=stream.episode_open and not rejoin,
                                           credit=held + self.config.credit_window)
        self.accounting.game(game).frames = held
        weights = self.snapshots.get(0) if held == 0 else None
        self.channel.send(identity, Welcome(
            run_id=self.run_id, arch=self.arch, weights=weights or self._weights(self.frames),
            weight_period=self.weight_period, weight_lag=self.weight_lag,
            credit=held + self.config.credit_window, resume_seq=held))
        if rejoin and self.config.state_period:
            # The new process holds nothing below `held`: a state there keeps it resumable.
            self._save_state()

    # ------------------------------------------------------------------------------- ingest
    def _receive(self, session: _Session, batch: Transitions) -> None:
        batch.check(self.spec, session.received_seq)
        if session.episode_open == bool(batch.episode_start[0]) and batch.seq > 0:
            want = "continue the open episode" if session.episode_open else "start an episode"
            raise ProtocolError("bad_field", f"Transitions.episode_start: transition {batch.seq} "
                                f"must {want}", batch.kind)
        end = batch.seq + len(batch.actions)
        if end > session.credit:
            raise ProtocolError("out_of_order", f"Transitions: {batch.seq}..{end - 1} run past "
                                f"the credit {session.credit} granted", batch.kind)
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
        return self.mode == "deterministic" and self.config.games > 1 and not self.degraded

    def _degrade(self, why: str) -> None:
        """Lockstep rounds end for good: a game is gone or came back as a new process, so the
        run is no longer reproducible, and the others go on with messages taken as they come."""
        if self._lockstep:
            self.degraded = True
            self._say(f"{why}: the deterministic rounds end here; the other games go on, their "
                      "messages processed as they arrive (this run is no longer reproducible)")
            self._serve_pending()  # versions the rounds would have made: from what there is

    def _round_ready(self) -> bool:
        """Lockstep: every game the run expects has joined, and each active one has a message."""
        if len(self.streams) < self.config.games or not self.sessions:
            return False
        queued = {s.game_id for s in self.sessions.values() if s.queue}
        return all(game in queued for game, stream in self.streams.items()
                   if stream.status == "active")

    def _process(self) -> None:
        """Ingest what may be ingested now, in the mode's order; Ack, serve, end sessions."""
        if not self._lockstep:
            for session in list(self.sessions.values()):
                while session.queue:
                    self._ingest(session, session.queue.popleft())
                    self._save_state_if_due()
        else:
            # Rounds: one message per game in game-id order, once every game has one waiting
            # and all the games the run expects have joined.
            while self._round_ready():
                for session in sorted(self.sessions.values(), key=lambda s: s.game_id):
                    self._ingest(session, session.queue.popleft())
                self._snapshot_if_due()
                self._save_state_if_due()
        for identity, session in list(self.sessions.items()):
            if identity not in self.sessions:  # ended meanwhile, by a nested _process
                continue
            if session.bye and not session.queue:
                session.stream.status = "finished"
                self._save_state()  # a clean stop for this game: all it sent is durable
                # In the newest state, not the oldest kept: the game may exit now.
                done = session.stream.next_seq
                self.channel.send(identity, Ack(next_seq=done, credit=done, durable_seq=done))
                self._end(identity, finished=True)

    def _ack(self, stream: Stream, credit: int) -> Ack:
        # Without periodic states (state_period 0) the learner cannot be resumed mid-run, so the
        # game need not hold what it has sent: processed counts as durable.
        durable = stream.durable_seq if self.config.state_period else stream.next_seq
        return Ack(next_seq=stream.next_seq, credit=stream.next_seq + credit, durable_seq=durable)

    def _ingest(self, session: _Session, batch: Transitions) -> None:
        cfg, game, stream = self.config, session.game_id, session.stream
        first = iter(batch.first_frames)
        for i in range(len(batch.actions)):
            if batch.episode_start[i]:
                session.replay.add_first(next(first))
                self.episodes.start(game)
            session.replay.add_step(int(batch.actions[i]), float(batch.rewards[i]),
                                    bool(batch.terminated[i]), bool(batch.truncated[i]),
                                    batch.frames[i])
            self.frames += 1
            stream.next_seq += 1
            self.episodes.step(float(batch.rewards[i]), int(batch.branch[i]),
                               float(batch.epsilon[i]), int(batch.outcome[i]), self.frames, game)
            if self.frames >= cfg.learning_starts and self.frames % cfg.train_period == 0:
                for _ in range(cfg.updates_per_train):
                    self._update()
            if not self._lockstep:
                self._snapshot_if_due()
            if cfg.checkpoint_period and self.frames % cfg.checkpoint_period == 0:
                self._save(f"frames_{self.frames:09d}")
            if self.eval_period and self.frames % self.eval_period == 0:
                # The weights after exactly this many frames' updates, for the evaluator
                # (experiment/evaluator.py); nothing of the run reads them back.
                self._save_to(snapshot_path(self.run_dir, self.frames))
        stream.episode_open = not bool(batch.terminated[-1] or batch.truncated[-1])
        session.credit = stream.next_seq + cfg.credit_window
        self.channel.send(session.identity, self._ack(stream, cfg.credit_window))

    def _tb_episode(self, record: dict) -> None:  # type: ignore[type-arg]
        length = max(int(record["length"]), 1)
        shares = {f"train/branch_{name}": count / length
                  for name, count in record["branches"].items()}
        self.tb.scalars(int(record["frames"]), {
            "train/return": record["return"], "train/success": float(record["outcome"] == "goal"),
            "train/length": record["length"], "train/epsilon": record["epsilon"], **shares})

    def _update(self) -> None:
        try:
            self.last_update = self.backend.update(
                self.replay.sample(self.backend.batch_size, self.rng))
        except NonFiniteUpdate as exc:
            # Our own numbers, not the peer's: the run stops with the last good weights, which
            # are never published or saved as final; the states on disk are untouched.
            states = list_states(self.run_dir)
            kept = f"its newest state, {states[-1]}, is intact" if states else "it has no state"
            raise LearnerStopped(f"at frame {self.frames:,}, {exc}. The run stops: no weights "
                                 f"were published or saved from it, and {kept}. Typical causes: "
                                 f"a learning rate too large for the rewards' scale, or absurd "
                                 f"values from a game") from None

    def _version(self) -> int:
        """Frames per game that every game in the run has reached (lockstep), else all frames."""
        if not self._lockstep:
            return self.frames
        # Not only the connected games: after a restart the others are expected back.
        active = [s.next_seq for s in self.streams.values() if s.status == "active"]
        return min(active) if active else max((s.next_seq for s in self.streams.values()),
                                                default=0)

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

    def _end(self, identity: bytes, finished: bool) -> None:
        """Close a session: the game finished, or it is gone (dropped; it may come back)."""
        session = self.sessions.pop(identity)
        if not finished and session.stream.status == "active":
            session.stream.status, session.stream.since = "dropped", time.monotonic()
            self._degrade(f"game {session.game_id} is gone")
        self.pending = [(i, v) for i, v in self.pending if i != identity]
        if len(self.streams) >= self.config.games and all(
                s.status == "finished" for s in self.streams.values()):
            self.done = True
        elif self._lockstep:
            self._process()  # the others may now have full rounds

    def _drop_silent(self) -> None:
        """End the sessions of dead games: gone (their connection closed, which a repeated Ack
        reveals at once) or hung (silent past idle_timeout while owed nothing: a game blocked on
        the learner, on its credit, its weights or a round, is waiting, not dead)."""
        now, limit = time.monotonic(), self.config.idle_timeout
        for identity, session in list(self.sessions.items()):
            silent = now - session.last_seen
            if identity not in self.sessions or silent < PROBE_AFTER or \
                    now - session.probed < PROBE_AFTER:
                continue
            session.probed = now
            # An Ack it already has: harmless, and ROUTER_MANDATORY says if the id is gone.
            self.channel.send(identity, self._ack(session.stream, session.credit
                                                  - session.stream.next_seq))
            if self.channel.gone:
                reason = "its connection is gone"
            elif silent > limit and not self._owes(session):
                reason = f"silent for {silent:.0f} s (limit {limit:g} s)"
            else:
                continue
            self._say(f"game {session.game_id}: {reason}: treated as dead; it may come back to "
                      f"go on from transition {session.stream.next_seq:,}")
            self._end(identity, finished=False)
        connected = {s.game_id for s in self.sessions.values()}
        for game, stream in self.streams.items():  # expected back after a resume, not come
            if stream.status == "active" and game not in connected and now - stream.since > limit:
                stream.status, stream.since = "dropped", now
                self._say(f"game {game} has not come back within {limit:g} s; the others go on")
                self._degrade(f"game {game} did not come back")
                self._process()

    def _owes(self, session: _Session) -> bool:
        """The learner has yet to answer ``session``: it may wait as long as it needs."""
        return bool(session.queue) or session.received_seq >= session.credit or any(
            identity == session.identity for identity, _ in self.pending)

    # ------------------------------------------------------------------------------- weights
    def _get_weights(self, session: _Session, version: int) -> None:
        identity = session.identity
        if version == -1:
            self._send_weights(identity, self._weights(self.frames))
            return
        if version % self.weight_period:
            raise ProtocolError("bad_field", f"GetWeights.version: expected a multiple of "
                                f"weight_period {self.weight_period} or -1, got {version}",
                                "get_weights")
        if version > session.received_seq:  # it could never be served: refused, not kept
            raise ProtocolError("out_of_order", f"GetWeights.version {version} is past the "
                                f"{session.received_seq} transitions this game has sent",
                                "get_weights")
        if version <= self._version() and version not in self.snapshots and not self.degraded:
            raise ProtocolError("bad_field", f"GetWeights.version {version} is too old; the "
                                f"oldest kept is {min(self.snapshots)}", "get_weights")
        self.pending.append((identity, version))
        self._serve_pending()

    def _serve_pending(self) -> None:
        still = []
        for identity, version in self.pending:
            if version in self.snapshots:
                self._send_weights(identity, self.snapshots[version])
            elif self.degraded and version <= self._version():
                # Not reproducible any more: the nearest newer snapshot, or the current weights.
                newer = [v for v in self.snapshots if v >= version]
                params = (self.snapshots[min(newer)] if newer else self._weights(version)).params
                self._send_weights(identity, Weights(version=version, arch_name=self.arch.name,
                                                     params=params))
            else:
                still.append((identity, version))
        self.pending = still

    def _send_weights(self, identity: bytes, weights: Weights) -> None:
        session = self.sessions.get(identity)
        if session:
            self.accounting.game(session.game_id).served_version = weights.version
        self.channel.send(identity, WeightsMsg(weights=weights))

    # ------------------------------------------------------------------------------- output
    def _say(self, text: str) -> None:
        self.progress.close()
        # Peer text (an Error's message, a game id quoted in a refusal) reaches this line.
        print(f"learner: {printable(text, 2 * PRINTABLE_LIMIT)}", flush=True)

    def _reply_error(self, identity: bytes, exc: ProtocolError) -> None:
        self.errors_sent += 1
        self._say(f"rejected a message: {exc.code}: {exc.message}")
        self.channel.send(identity, Error.about(exc))

    def resume_command(self) -> str:
        """The command that goes on from this learner's state, with every option the games need
        to find it again (its endpoint; the key options, if it had any)."""
        keys = (" and the same --keys/--allow-keys options" if self.security and self.security.keys
                else " --insecure" if self.security and self.security.insecure else "")
        return (f"launch.py learner --resume {self.run_dir} --endpoint {self.endpoint}"
                f"{keys}")

    def _show_progress(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.metrics_file_at < 0.5:
            return
        self.metrics_file_at = now
        record = self.accounting.record(self.frames, self.backend.n_updates,
                                        self.episodes.episodes, self.channel.bytes_in,
                                        self.channel.bytes_out)
        self.accounting.write(self.metrics_file, record)
        self.tb.scalars(self.frames, {
            **{f"learner/{key}": record[key] for key in (
                "updates_per_s", "transitions_per_s", "bytes_in_per_s", "bytes_out_per_s",
                "samples_per_insert") if key in record},
            **{f"learner/{key}": value for key, value in self.last_update.items()}})
        self.progress.update(self.accounting.line(record, self.total_frames,
                                                  self.episodes.success_rate)
                             + self._eval_progress(), force)

    def _eval_progress(self) -> str:
        """The evaluator's latest point, for the progress line ("" when there is none)."""
        path = self.run_dir / EVAL_LOG
        try:
            mtime = path.stat().st_mtime
        except FileNotFoundError:
            return ""
        if mtime != self._eval_seen[0]:
            lines = path.read_bytes()[-4096:].splitlines()
            try:
                self._eval_seen = (mtime, json.loads(lines[-1]) if lines else None)
            except ValueError:  # a line being written: read it next time
                pass
        point = self._eval_seen[1]
        return "" if point is None else \
            f" | eval {point['success_rate']:.0%} at {point['frame']:,}"

    def _save(self, name: str) -> Path:
        return self._save_to(self.run_dir / "checkpoints" / f"{name}.safetensors")

    def _save_to(self, path: Path) -> Path:
        return save_weights(path, self.arch, self.backend.params(),
                            {"version": self.frames, "updates": self.backend.n_updates,
                             "config_hash": self.config_hash,
                             "task": self.spec.task, "obs_mode": self.spec.obs_mode,
                             "run_id": self.run_id})

    # ------------------------------------------------------------------------------- state
    def _save_state_if_due(self) -> None:
        period = self.config.state_period
        if period and self.frames // period > self._state_frames // period:
            self._save_state()

    def _save_state(self) -> Path:
        """Write the whole learner state (``learner/resume.py``); what it holds becomes durable."""
        arrays, state = capture(self)
        self.state_path = save_state(self.run_dir, self.frames, arrays, state,
                                     keep=self.config.states_kept)
        if self._kept and self.frames == self._state_frames:
            self._kept.pop()  # the same file, written again
        self._kept.append(self._positions())
        for game, stream in self.streams.items():
            stream.durable_seq = self._kept[0].get(game, 0)
        self._state_frames = self.frames
        return self.state_path

    def _positions(self) -> dict[str, int]:
        """Each game's stream position now: what a state written now holds of it."""
        return {game: stream.next_seq for game, stream in self.streams.items()}

    def _restore(self, path: Path, arrays: dict, state: dict) -> None:  # type: ignore[type-arg]
        restore(self, arrays, state)
        # Snapshots past the state are the dead learner's: this one writes its own (the same
        # weights if its games are the same processes; the evaluator tells).
        for frame, snapshot in snapshots(self.run_dir):
            if frame > self.frames:
                snapshot.unlink(missing_ok=True)
        self._state_frames = self.frames
        self._kept.append(self._positions())
        self.state_path = path
        self._say(f"resumed from {path}: {self.frames:,} frames, {self.backend.n_updates:,} "
                  f"updates, {self.episodes.episodes:,} episodes; waiting for the game(s) at "
                  f"{self.endpoint}")

    def _finish(self) -> None:
        self._show_progress(force=True)
        if self.frames != self._state_frames:
            self._save_state()
        path = self._save("final")
        if self.eval_period:
            if self.frames % self.eval_period:  # the run's end is a point too
                self._save_to(snapshot_path(self.run_dir, self.frames))
            # After the last snapshot: the evaluator may finish.
            end = self.run_dir / EVAL_DIR / EVAL_END
            end.parent.mkdir(exist_ok=True)
            end.write_text(json.dumps({"frames": self.frames}) + "\n")
        elapsed = time.monotonic() - self.accounting.started
        summary = {"frames": self.frames, "updates": self.backend.n_updates,
                   "episodes": self.episodes.episodes, "seconds": round(elapsed, 3),
                   "success_rate_last_100": self.episodes.success_rate,
                   "replay_bytes": self.replay.nbytes, "errors_sent": self.errors_sent,
                   "bytes_in": self.channel.bytes_in, "bytes_out": self.channel.bytes_out,
                   "games": len(self.streams),
                   "games_finished": sum(s.status == "finished" for s in self.streams.values()),
                   "final_checkpoint": str(path.relative_to(self.run_dir)),
                   "state": str(self.state_path.relative_to(self.run_dir))
                   if self.state_path else None}
        (self.run_dir / "learner_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
