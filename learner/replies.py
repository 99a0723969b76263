"""What the learner sends a game that carries weights: the Welcome of a handshake, WeightsMsg.

Part of ``LearnerServer`` (``learner/server.py``), which mixes this class in: it works on the
server's ``sessions``, ``streams``, ``book`` (``learner/weights.py``), ``channel``, ``trainer``,
``backend`` and ``config``, and answers what needs no training, never ingesting or updating.

1. Hello → ``learner/sessions.py``'s admission table, then Welcome (run id, architecture,
   weights, K, lag, credit, resume_seq) or the refusal raised. A new Hello for a game id that is
   still connected replaces the old connection. A connection is welcomed at most
   ``WELCOMES_PER_CONNECTION`` times (each Welcome carries the network).
2. GetWeights(v) → ``learner/weights.py``'s book: the sends it makes due, now or when a snapshot
   is taken (``_snapshot_if_due``, after each transition or round).
3. Lockstep: deterministic mode with several games, until a game is gone or comes back as a new
   process (``_degrade``): then the rounds end for good and pending requests are served from
   what there is.
"""

from __future__ import annotations

import time

from learner.sessions import Session, Stream, admit
from learner.weights import Send, reached
from protocol.fields import ProtocolError
from protocol.gate import WELCOMES_PER_CONNECTION
from protocol.messages import Hello, Weights, WeightsMsg, Welcome


class Replies:
    """The handshake and the weights replies of ``LearnerServer``; see the module docstring."""

    def _hello(self, identity: bytes, hello: Hello) -> None:
        """Admit the game (``learner/sessions.py``'s table) or raise the refusal; replace a
        connection it had; Welcome it."""
        if self.channel.welcomes() >= WELCOMES_PER_CONNECTION:
            # Each Welcome carries the network: a Hello flood on one connection must not queue
            # one for each (a game says Hello once per connection; PROTOCOL.md section 9).
            raise ProtocolError("out_of_order", f"this connection has been welcomed "
                                f"{WELCOMES_PER_CONNECTION} times; connect again", hello.kind)
        admission = admit(self.terms, hello, self.streams)
        game, held = admission.game_id, admission.held
        for old in [s for s in self.sessions.values() if s.game_id == game]:
            self._say(f"game {game} connected again: its previous connection is dropped")
            # Its stream stays active, so no round moves on without it and a deterministic run
            # stays the same; its received but unprocessed messages go with the old session
            # (the Welcome's resume_seq asks for them again).
            del self.sessions[old.identity]
            self.book.forget(old.identity)
        shard = self.replay.shard(game)
        stream = self.streams.setdefault(game, Stream())
        if admission.rejoin:
            self._say(f"game {game} came back as a new process: it goes on from transition "
                      f"{held:,}" + (" and its unfinished episode is dropped"
                                     if stream.episode_open else ""))
            stream.episode_open = False  # its next batch starts an episode (ends the open one)
            self._degrade(f"game {game} came back as a new process")
        # A finished game may come back too (its last Ack was lost): it says Bye again.
        stream.status, stream.since = "active", time.monotonic()
        credit = held + self.config.credit_window
        self.sessions[identity] = Session(identity, game, shard, stream, received_seq=held,
                                          episode_open=stream.episode_open
                                          and not admission.rejoin, credit=credit)
        self.accounting.game(game).frames = held
        self.channel.send(identity, Welcome(
            run_id=self.trainer.run_id, arch=self.arch,
            weights=self.book.welcome(held, self.frames, self.backend.params),
            weight_period=self.schedule.period, weight_lag=self.schedule.lag, credit=credit,
            resume_seq=held))
        self.channel.admit(identity)  # its connection is a game's now (protocol/gate.py)
        if admission.rejoin and self.config.state_period:
            # The new process holds nothing below `held`: a state there keeps it resumable
            # (the work writes it first).
            self._state_wanted = True

    @property
    def _lockstep(self) -> bool:
        return self.mode == "deterministic" and self.config.games > 1 and not self.book.degraded

    def _degrade(self, why: str) -> None:
        """Lockstep rounds end for good: a game is gone or came back as a new process, so the
        run is no longer reproducible, and the others go on with messages taken as they come."""
        if self._lockstep:
            self._say(f"{why}: the deterministic rounds end here; the other games go on, their "
                      "messages processed as they arrive (this run is no longer reproducible)")
            # Versions the rounds would have made: from what there is. Without rounds the run
            # has reached all the frames processed.
            self._send_all(self.book.degrade(self.frames, self.backend.params))

    def _version(self) -> int:
        """The version the run has reached (``learner/weights.py``'s version rule)."""
        return reached(self.frames, self.streams.values(), self._lockstep)

    def _snapshot_if_due(self) -> None:
        self._send_all(self.book.snapshot(self._version(), self.backend.params))

    def _get_weights(self, session: Session, version: int) -> None:
        self._send_all(self.book.request(session.identity, version, session.received_seq,
                                         self.frames, self._version(), self.backend.params))

    def _send_all(self, sends: list[Send]) -> None:
        for identity, weights in sends:
            self._send_weights(identity, weights)

    def _send_weights(self, identity: bytes, weights: Weights) -> None:
        session = self.sessions.get(identity)
        if session:
            self.accounting.game(session.game_id).served_version = weights.version
        self.channel.send(identity, WeightsMsg(weights=weights))
