"""The learner's games: their streams, their connections, who may join and who is gone.

A **stream** is one game's transitions as the learner has processed them; it outlives the
game's connections and a learner restart (a learner state keeps it). A **session** is one
connection of a game, from its Welcome to its end; it queues what it has received and checked
until the serve loop processes it. Nothing here sends or receives: the server does, with what
these functions decide, so every rule can be checked with a table and no socket.

Admission (``admit``), a Hello against what the learner knows:

================================================  =============================================
the game's EnvSpec, mode or config hash differs    refused: ``mismatch``
a new game id, and ``games`` streams exist         refused: ``out_of_order`` (no place left)
a finished game says it holds other than 0 or all  refused: ``out_of_order`` (already finished)
held_from <= held <= next_seq (held: the           admitted: it goes on from ``held``
learner's count of the game's transitions)
otherwise, next_seq > 0                            refused: ``mismatch`` (transitions would be
                                                   lost or counted twice)
otherwise (next_seq 0: a new process)              admitted as a rejoin: a new episode from
                                                   ``held``
================================================  =============================================

Liveness, for the silence sweep (``due_probe``, ``silence``, ``not_back``): a session silent for
``PROBE_AFTER`` gets its last Ack again, about once a second; it is gone when that send finds no
connection, hung when silent past ``idle_timeout`` while the learner owes it nothing
(``owes``: a queued message, the credit it has used up, a weight request). A game blocked on
the learner is waiting, not dead. A stream expected back (after a resume or a drop) that no
connection claims within ``idle_timeout`` is dropped.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from learner.replay import FrameReplay
from protocol.fields import ProtocolError
from protocol.messages import Bye, EnvSpec, Hello, Message, Transitions
from protocol.schedule import WeightSchedule

PROBE_AFTER = 1.0  # [s] of silence before the learner checks that a game's connection exists


@dataclass
class Stream:
    """One game's transitions as processed: outlives its connections and a learner restart."""

    next_seq: int = 0  # [frames] transitions processed
    episode_open: bool = False  # the last one processed did not end its episode
    durable_seq: int = 0  # [frames] what Acks advertise: in the oldest state kept
    status: str = "active"  # "active" (connected or expected), "dropped" or "finished"
    since: float = field(default_factory=time.monotonic, compare=False)  # of the status


@dataclass
class Session:
    """One connection of a game: what it has been sent and received, and what waits in line."""

    identity: bytes
    game_id: str
    replay: FrameReplay
    stream: Stream
    received_seq: int = 0  # transitions received and checked (>= stream.next_seq while queued)
    credit: int = 0  # [frames] the game may send seqs below it (the last credit granted)
    episode_open: bool = False  # the last transition received did not end its episode
    queue: deque[Transitions] = field(default_factory=deque)  # received, not yet processed
    bye: bool = False  # said Bye; ends once its queue is processed
    probed: float = 0.0  # [s] monotonic time of the last repeated Ack (the silence sweep)
    last_seen: float = field(default_factory=time.monotonic)

    def receive(self, batch: Transitions, spec: EnvSpec, schedule: WeightSchedule,
                lockstep: bool) -> None:
        """Check ``batch`` as the next of this session (ProtocolError if it is not), then queue
        it for the serve loop."""
        batch.check(spec, self.received_seq)
        if self.episode_open == bool(batch.episode_start[0]) and batch.seq > 0:
            want = "continue the open episode" if self.episode_open else "start an episode"
            raise ProtocolError("bad_field", f"Transitions.episode_start: transition {batch.seq} "
                                f"must {want}", batch.kind)
        end = batch.seq + len(batch.actions)
        if end > self.credit:
            raise ProtocolError("out_of_order", f"Transitions: {batch.seq}..{end - 1} run past "
                                f"the credit {self.credit} granted", batch.kind)
        if lockstep and not schedule.within_period(batch.seq, end):
            raise ProtocolError("bad_field", f"Transitions: in deterministic mode with several "
                                f"games a message must not cross a multiple of K = "
                                f"{schedule.period} (got {batch.seq}..{end - 1})", batch.kind)
        self.received_seq = end
        self.episode_open = not bool(batch.terminated[-1] or batch.truncated[-1])
        self.queue.append(batch)

    def say_bye(self, bye: Bye) -> None:
        """The game is done: the session ends once its queue is processed (ProtocolError if the
        game counts otherwise than the learner)."""
        if bye.frames != self.received_seq:
            raise ProtocolError("mismatch", f"Bye.frames: the learner received "
                                f"{self.received_seq} transitions, the game says "
                                f"{bye.frames}", bye.kind)
        self.bye = True

    @property
    def finishing(self) -> bool:
        """It said Bye and all it sent is processed: the serve loop ends it."""
        return self.bye and not self.queue


def check_sender(identity: bytes, game_id: str, msg: Message) -> None:
    """A game speaks only for itself: game_id must be its socket's routing id."""
    if game_id.encode() != identity:
        raise ProtocolError("mismatch", f"{type(msg).__name__}.game_id {game_id!r} is not "
                            f"the sender's routing id {identity[:64]!r}", msg.kind)


# ----------------------------------------------------------------------------------- admission
@dataclass(frozen=True)
class Terms:
    """What this learner admits: a game must run the same environment, mode and config."""

    spec: EnvSpec
    mode: str  # "deterministic" or "async"
    config_hash: str
    config_path: Path  # the run's config.json, named in a config-hash refusal
    games: int  # places: the run's number of games


@dataclass(frozen=True)
class Admission:
    """A Hello admitted: the game goes on from ``held``; ``rejoin``: as a new process."""

    game_id: str
    held: int  # [frames] the learner's count of this game's transitions: the Welcome's resume_seq
    rejoin: bool  # a new process for a game that was here: a new episode from ``held``


def admit(terms: Terms, hello: Hello, streams: Mapping[str, Stream]) -> Admission:
    """The module docstring's admission table: an Admission, or ProtocolError (the refusal the
    game is sent)."""
    game = hello.game_id
    if hello.env != terms.spec:
        raise ProtocolError("mismatch", f"environment differs: the game runs {hello.env}, "
                            f"the learner expects {terms.spec}", hello.kind)
    if hello.mode != terms.mode:
        raise ProtocolError("mismatch", f"mode differs: the game runs {hello.mode}, the "
                            f"learner {terms.mode}", hello.kind)
    if hello.config_hash != terms.config_hash:
        raise ProtocolError("mismatch", f"config hash differs: game {hello.config_hash}, "
                            f"learner {terms.config_hash}; start both from the same config "
                            f"(the fields that differ: launch.py config-diff "
                            f"{terms.config_path} THE_GAMES_CONFIG)", hello.kind)
    stream = streams.get(game)
    if stream is None and len(streams) >= terms.games:
        raise ProtocolError("out_of_order", f"this learner serves {terms.games} "
                            f"game(s) and has no place left for {game}", hello.kind)
    held = stream.next_seq if stream else 0
    if stream is not None and stream.status == "finished" and hello.next_seq not in (0, held):
        raise ProtocolError("out_of_order", f"game {game} has already finished this run "
                            f"with {held} transitions", hello.kind)
    if hello.held_from <= held <= hello.next_seq:
        return Admission(game, held, rejoin=False)
    if hello.next_seq:
        raise ProtocolError("mismatch", f"the learner holds transitions [0, {held}) of "
                            f"{game}, but the game can send only [{hello.held_from}, "
                            f"{hello.next_seq}) again, so transitions would be lost or "
                            "counted twice", hello.kind)
    return Admission(game, held, rejoin=True)


# ----------------------------------------------------------------------------------- rounds
def round_ready(sessions: Iterable[Session], streams: Mapping[str, Stream], games: int) -> bool:
    """Lockstep: every game the run expects has joined, and each active one has a message."""
    sessions = list(sessions)
    if len(streams) < games or not sessions:
        return False
    queued = {s.game_id for s in sessions if s.queue}
    return all(game in queued for game, stream in streams.items() if stream.status == "active")


def all_finished(streams: Mapping[str, Stream], games: int) -> bool:
    """Every game the run has places for has come and finished: the run is done."""
    return len(streams) >= games and all(s.status == "finished" for s in streams.values())


# ----------------------------------------------------------------------------------- liveness
def owes(session: Session, asked: bool) -> bool:
    """The learner has yet to answer ``session`` (``asked``: it waits for weights): it may wait
    as long as it needs."""
    return bool(session.queue) or session.received_seq >= session.credit or asked


def due_probe(session: Session, now: float) -> bool:
    """Silent long enough, and not probed lately: repeat its last Ack."""
    return now - session.last_seen >= PROBE_AFTER and now - session.probed >= PROBE_AFTER


def silence(session: Session, now: float, limit: float, gone: bool, owed: bool) -> str | None:
    """Why a probed session is dead (its connection ``gone``, or hung: silent past ``limit``
    seconds while not ``owed`` an answer), or None while it is alive or waiting."""
    silent = now - session.last_seen
    if gone:
        return "its connection is gone"
    if silent > limit and not owed:
        return f"silent for {silent:.0f} s (limit {limit:g} s)"
    return None


def not_back(streams: Mapping[str, Stream], connected: set[str], now: float,
             limit: float) -> list[str]:
    """The games expected (active) that no connection has claimed for ``limit`` seconds."""
    return [game for game, stream in streams.items()
            if stream.status == "active" and game not in connected and now - stream.since > limit]
