"""The learner process's service: handshakes, ingest at a fixed update ratio, weights out.

One loop, one thread, in a fixed order, which is what makes a run reproducible. Each turn of
the serve loop receives one message (or, when none comes, sweeps for silent games), which never
ingests or updates: it admits a game, answers what needs no training (a Welcome, an Error, the
weights a request can have now, a probe Ack) or marks state (a batch queued, a Bye noted, a
session ended); then it calls the work once, in one place (``_work``): ingest what may be ingested in the mode's order, update,
snapshot, write states, finish the sessions that said Bye. Nothing calls the work but the loop.
The pieces it decides with are pure: who may join and who is gone (``learner/sessions.py``),
which weights a game is sent (``learner/weights.py``), what a state holds
(``learner/resume.py``).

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

import signal
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from pathlib import Path

from learner.accounting import Accounting
from learner.backends import Backend
from learner.config import LearnerConfig
from learner.lock import LOCK_FILE, RunLock
from learner.metrics import EpisodeLog
from learner.output import Output
from learner.persist import Persistence
from learner.replies import Replies
from learner.resume import Durability, open_run, readable_state
from learner.sessions import (
    Session, Stream, Terms, all_finished, check_sender, due_probe, not_back, owes, round_ready,
    silence,
)
from learner.sharded import ShardedReplay
from learner.state import refuse_start, refuse_unwritable
from learner.trainer import LearnerStopped, Trainer
from learner.weights import WeightBook
from protocol.fields import ProtocolError
from protocol.messages import (
    Ack, Bye, EnvSpec, Error, GetWeights, Hello, Message, Transitions,
)
from protocol.models import ArchSpec
from protocol.schedule import WeightSchedule
from protocol.transport import LearnerChannel


WAIT_NOTICE = 15.0  # [s] a learner waiting for its games says so this often


class LearnerServer(Replies, Persistence):
    """Serves ``config.games`` games; see the module docstring. The handshake and the weights
    replies are ``learner/replies.py``'s, states and the run's end ``learner/persist.py``'s."""

    def __init__(self, config: LearnerConfig, spec: EnvSpec, arch: ArchSpec, backend: Backend, *,
                 seed: int, config_hash: str, run_dir: Path, endpoint: str, weight_period: int,
                 weight_lag: int, mode: str = "deterministic", total_frames: int | None = None,
                 progress: bool = True, backend_name: str = "", resume: bool = False,
                 security=None, eval_period: int = 0, lock: RunLock | None = None) -> None:
        self.config, self.spec, self.arch, self.backend = config, spec, arch, backend
        self.config_hash, self.run_dir, self.mode = config_hash, run_dir, mode
        self.schedule = WeightSchedule(weight_period, weight_lag)
        self.backend_name = backend_name
        run_id = f"{run_dir.name}-{uuid.uuid4().hex[:8]}"
        refuse_unwritable(run_dir)  # before the socket: a read-only directory starts nothing
        if lock is None and (resume or not (run_dir / LOCK_FILE).exists()):
            # Before the lock file: a directory where no learner may start gets none.
            refuse_start(run_dir, resume)
        self._refused = ""  # the last refused handshake, for the join timeout's message
        self.channel = LearnerChannel(endpoint, config.max_message_bytes, security=security)
        try:  # one process per run directory (learner/lock.py), before anything changes
            self.lock = lock or RunLock.take(run_dir)
        except BaseException:
            self.channel.close()
            raise
        self.total_frames = total_frames
        self.endpoint = self.channel.endpoint
        self.security = security
        self.terms = Terms(spec, mode, config_hash, run_dir / "config.json", config.games)
        run_dir.mkdir(parents=True, exist_ok=True)
        restored = open_run(run_dir, resume, config_hash, backend_name)
        self.episodes = EpisodeLog(run_dir / "episodes.jsonl")
        self.trainer = Trainer(config, spec, arch, backend, self.episodes, seed=seed,
                               run_dir=run_dir, config_hash=config_hash, run_id=run_id,
                               eval_period=eval_period)
        self.sessions: dict[bytes, Session] = {}
        self.streams: dict[str, Stream] = {}  # game id -> its stream, in order of arrival
        self.book = WeightBook(self.schedule, arch.name)
        self.book.snapshots[0] = self.book.weights(0, backend.params)
        self.done = False
        self.errors_sent = 0
        self.accounting = Accounting(backend.batch_size)
        self.output = Output(run_dir, progress, total_frames)
        self.episodes.on_episode = self.output.episode
        self.durable = Durability(deque(maxlen=config.states_kept))
        self._stop_signal: int | None = None
        self._state_wanted = False  # a state to write before anything else is processed
        if restored:
            with readable_state(restored[0]):
                self._restore(*restored)

    @property
    def state_path(self) -> Path | None:
        """The newest state written (or resumed from)."""
        return self.durable.path

    @property
    def frames(self) -> int:
        """Transitions processed, all games together."""
        return self.trainer.frames

    @property
    def replay(self) -> ShardedReplay:
        return self.trainer.replay

    # ------------------------------------------------------------------------------- loop
    def serve(self) -> None:
        """Run until every game has ended; LearnerStopped on a dead or incompatible run, or on
        SIGTERM/SIGINT (after writing a state to resume from). Each turn: receive a message
        and admit or queue it, or sweep for silent games; then the work, once."""
        last_message, said_waiting = time.monotonic(), 0.0
        restore_signals = self._catch_signals()
        try:
            while not self.done and self._stop_signal is None:
                if self.channel.poll(0.2):
                    last_message, said_waiting = time.monotonic(), 0.0
                    self._take(*self.channel.recv())
                else:
                    self._sweep()
                    said_waiting = self._wait_for_games(time.monotonic() - last_message,
                                                        said_waiting)
                    if self.done:
                        continue
                self._work()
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
            self.output.close()
            self.episodes.close()
            self.channel.close()
            self.lock.release()

    def _wait_for_games(self, waited: float, said_waiting: float) -> float:
        """No game connected: say so every WAIT_NOTICE s; past join_timeout stop (no game ever
        came) or finish (some came and went). Returns the seconds said so far."""
        if self.sessions:
            return said_waiting
        limit = self.config.join_timeout
        if waited >= said_waiting + WAIT_NOTICE and waited < limit:
            said_waiting += WAIT_NOTICE  # rather than wait in silence
            self.output.progress.close()
            print(f"learner: waiting for {'a game' if not self.streams else 'the games'}"
                  f" on {self.endpoint} ({said_waiting:.0f} of {limit:g} s)", file=sys.stderr,
                  flush=True)
        if waited > limit:
            if not self.streams:
                refused = f" (a handshake was refused: {self._refused})" if self._refused else ""
                raise LearnerStopped(f"no game connected for {limit:g} s on "
                                     f"{self.endpoint}{refused}; stopping")
            # Some games came and went; the others never came (back): finish.
            finished = sum(s.status == "finished" for s in self.streams.values())
            print(f"learner: {finished} of {self.config.games} games finished; no "
                  f"other (re)joined within {limit:g} s; finishing", flush=True)
            self.done = True
        return said_waiting

    def _catch_signals(self) -> Callable[[], object]:
        """SIGTERM and SIGINT stop the loop between messages (main thread only); returns the
        function that puts the previous handlers back."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def stop(signum, frame):  # type: ignore[no-untyped-def]
            self._stop_signal = signum

        old = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT)}
        return lambda: [signal.signal(sig, handler) for sig, handler in old.items()]

    def _take(self, identity: bytes, msg: Message | ProtocolError) -> None:
        """One message received: admit the game, queue a batch, note a Bye or a weight
        request; a bad one gets an Error and is otherwise ignored."""
        try:
            if isinstance(msg, ProtocolError):
                raise msg
            self._dispatch(identity, msg)
        except ProtocolError as exc:
            self._reply_error(identity, exc)
            if isinstance(msg, Hello):
                # Answered, and the learner goes on: a stranger's Hello must not end the run;
                # a game with the wrong config ends on its side, and the join timeout names
                # the last refusal.
                self._refused = f"{exc.code}: {exc.message}"

    def _dispatch(self, identity: bytes, msg: Message) -> None:
        if isinstance(msg, Error):  # never answered (PROTOCOL.md): logged, and that is all
            self._say(f"a peer sent an error: {msg.code}: {msg.message}")
            return
        if isinstance(msg, Hello):
            check_sender(identity, msg.game_id, msg)
            self._hello(identity, msg)
            return
        session = self.sessions.get(identity)
        if session is None:
            raise ProtocolError("out_of_order", f"{msg.kind} before a successful hello", msg.kind)
        if isinstance(msg, (Transitions, Bye)):
            check_sender(identity, msg.game_id, msg)
        session.last_seen = time.monotonic()
        if isinstance(msg, Transitions):
            session.receive(msg, self.spec, self.schedule, self._lockstep)
            counters = self.accounting.game(session.game_id)
            counters.frames = session.received_seq
            counters.report(msg)
        elif isinstance(msg, GetWeights):
            self._get_weights(session, msg.version)
        elif isinstance(msg, Bye):
            session.say_bye(msg)
        else:
            raise ProtocolError("unknown_kind", f"a learner does not accept {msg.kind!r}", msg.kind)

    # ------------------------------------------------------------------------------- the work
    def _work(self) -> None:
        """The one place the learner ingests and updates: what may be ingested now, in the
        mode's order; then end the sessions that said Bye and are processed, which may let
        the rounds of the others go on."""
        if self._state_wanted:
            self._state_wanted = False
            self._save_state()
        while True:
            if not self._lockstep:
                for session in list(self.sessions.values()):
                    while session.queue:
                        self.ingest(session, session.queue.popleft())
                        self._save_state_if_due()
            else:
                # Rounds: one message per game in game-id order, once every game has one
                # waiting and all the games the run expects have joined.
                while round_ready(self.sessions.values(), self.streams, self.config.games):
                    for session in sorted(self.sessions.values(), key=lambda s: s.game_id):
                        self.ingest(session, session.queue.popleft())
                    self._snapshot_if_due()
                    self._save_state_if_due()
            finishing = [s for s in self.sessions.values() if s.finishing]
            for session in finishing:
                session.stream.status = "finished"
                self._save_state()  # a clean stop for this game: all it sent is durable
                # In the newest state, not the oldest kept: the game may exit now.
                done = session.stream.next_seq
                self.channel.send(session.identity,
                                  Ack(next_seq=done, credit=done, durable_seq=done))
                self._end(session.identity, finished=True)
            if not finishing or self.done:
                return

    def ingest(self, session: Session, batch: Transitions) -> None:
        """Process one checked batch of ``session`` (``learner/trainer.py``), then Ack it with
        the new credit. (Only ``_work`` calls it in a run; a benchmark may time it alone.)"""
        stream = session.stream

        def each() -> None:  # after a transition's updates
            stream.next_seq += 1
            if not self._lockstep:
                self._snapshot_if_due()

        self.trainer.ingest(session.replay, session.game_id, batch, each)
        stream.episode_open = not bool(batch.terminated[-1] or batch.truncated[-1])
        session.credit = stream.next_seq + self.config.credit_window
        self.channel.send(session.identity, self._ack(stream, self.config.credit_window))

    def _ack(self, stream: Stream, credit: int) -> Ack:
        # Without periodic states (state_period 0) the learner cannot be resumed mid-run, so the
        # game need not hold what it has sent: processed counts as durable.
        durable = stream.durable_seq if self.config.state_period else stream.next_seq
        return Ack(next_seq=stream.next_seq, credit=stream.next_seq + credit, durable_seq=durable)

    # ------------------------------------------------------------------------------- endings
    def _end(self, identity: bytes, finished: bool) -> None:
        """Close a session: the game finished, or it is gone (dropped; it may come back). Never
        ingests or updates: the serve loop's work goes on with the others."""
        session = self.sessions.pop(identity)
        if not finished and session.stream.status == "active":
            session.stream.status, session.stream.since = "dropped", time.monotonic()
            self._degrade(f"game {session.game_id} is gone")
        self.book.forget(identity)
        self.channel.release(identity)  # its connection, if still open, is a stranger's now
        if all_finished(self.streams, self.config.games):
            self.done = True

    def _sweep(self) -> None:
        """End the sessions of dead games (``learner/sessions.py``'s liveness): gone, which a
        repeated Ack reveals at once, or hung. Drop the games expected back that have not come.
        Never ingests or updates: the serve loop processes what this lets go on."""
        now, limit = time.monotonic(), self.config.idle_timeout
        for identity, session in list(self.sessions.items()):
            if not due_probe(session, now):
                continue
            session.probed = now
            # An Ack it already has: harmless, and ROUTER_MANDATORY says if the id is gone.
            self.channel.send(identity, self._ack(session.stream, session.credit
                                                  - session.stream.next_seq))
            reason = silence(session, now, limit, self.channel.gone,
                             owes(session, self.book.asked(identity)))
            if reason is None:
                continue
            self._say(f"game {session.game_id}: {reason}: treated as dead; it may come back to "
                      f"go on from transition {session.stream.next_seq:,}")
            self._end(identity, finished=False)
        connected = {s.game_id for s in self.sessions.values()}
        for game in not_back(self.streams, connected, now, limit):
            self.streams[game].status, self.streams[game].since = "dropped", now
            self._say(f"game {game} has not come back within {limit:g} s; the others go on")
            self._degrade(f"game {game} did not come back")

    # ------------------------------------------------------------------------------- output
    def _say(self, text: str) -> None:
        self.output.say(text)

    def _reply_error(self, identity: bytes, exc: ProtocolError) -> None:
        self.errors_sent += 1
        self._say(f"rejected a message: {exc.code}: {exc.message}")
        self.channel.send(identity, Error.about(exc))

    def _show_progress(self, force: bool = False) -> None:
        self.output.show(self.accounting, self.frames, self.backend.n_updates, self.episodes,
                         self.channel.bytes_in, self.channel.bytes_out,
                         self.trainer.last_update, force)
