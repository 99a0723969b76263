"""A game's reliable uplink to its learner (PROTOCOL.md sections 5, 6 and 11).

The acting loop (``game/client.py``) hands it finished messages and takes the weights it asked
for; everything about the connection lives here:

==================  ==========================================================================
``open``            Hello and Welcome (again on a new connection whenever the learner is lost
                    before its Welcome), until a deadline; the weights to start with
``send``            a Transitions message: held, and sent once its credit has come
``ask``             GetWeights(version) (``LATEST``: the learner's latest weights, async mode)
``weights``         waits for a version asked for (taking in Acks meanwhile); its ``Network``
``latest``          the newest weights that came (async mode), without waiting
``finish``          the Bye, and the wait for its own Ack
==================  ==========================================================================

Credits: a transition with seq >= credit is never sent; the uplink waits for the Acks that raise
it (``blocked_seconds`` counts that time). Every wait has a timeout (``reply_timeout``, from the
start of each wait; the first Welcome: ``open``'s deadline; a Welcome after a loss:
``reply_timeout`` from the loss): a silent learner is a dead one, and the wait raises PeerTimeout.

Held messages: every message sent whose transitions are not yet all below the learner's
``durable_seq`` is held, exactly as it was sent. A game that has neither sent nor held anything
is new: it goes on from the Welcome's resume_seq (0, or what the learner holds of its id) with
the Welcome's weights and, in deterministic mode, asks for the versions a game that had played
up to there would be waiting for (``WeightSchedule.asked_before``).

A connection lost during a handshake (before its Welcome, or while asking again at the end of
RESUMING) is tried again on a new connection until that handshake's deadline; a connection lost
at any other time is a reconnect (``reconnects``).

The link's states, and the one loop (``_settle``) that moves between them:

============  ==============================  =============================================
state         when                            what ``_settle`` does
============  ==============================  =============================================
CONNECTING    a new channel, no Welcome yet   Hello, Welcome (``_connect``); a new game ->
                                              OPEN, a game going on -> RESUMING
OPEN          streaming                       sends the held messages due, as credit allows
LOST          a send, poll or recv raised     says so, opens a new channel -> CONNECTING
              PeerLost
RESUMING      welcomed after a loss           sends the held messages again from the
                                              Welcome's resume_seq, the very same messages,
                                              then GetWeights again for every version still
                                              awaited and the Bye again if it was sent -> OPEN
============  ==============================  =============================================

Easy to miss: no primitive that touches the channel reconnects. A send, poll or recv that finds
the connection broken marks the link LOST and returns; only ``_settle`` reconnects, and nothing
it calls calls it, so sending cannot re-enter the handshake. A learner that closes after the
Bye's own Ack is done, not lost. A Welcome that comes back after a loss asks nothing of the
acting loop: it goes on as if the connection had never broken.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Callable
from enum import Enum
from typing import Protocol

from game.network import Network
from protocol.fields import ProtocolError
from protocol.messages import (
    Ack, Bye, EnvSpec, Error, GetWeights, Hello, Message, Transitions, Weights, WeightsMsg, Welcome,
)
from protocol.models import ArchSpec
from protocol.progress import ProgressLine
from protocol.schedule import LATEST, WeightSchedule
from protocol.transport import PeerLost, PeerTimeout

WAIT_NOTICE = 15.0  # [s] a game waiting for its learner says so this often
LIVENESS = 30.0  # [s] silence (not even a repeated Ack) that makes a waiting game reconnect


class Channel(Protocol):
    """What the uplink needs of a connection (``protocol.transport.GameChannel``, or a fake)."""

    def send(self, msg: Message) -> None: ...
    def poll(self, timeout_s: float) -> bool: ...
    def recv(self, timeout_s: float, waiting_for: str) -> Message: ...
    def close(self) -> None: ...


class Link(Enum):
    """Where the uplink's connection stands (module docstring)."""

    CONNECTING = "connecting"
    OPEN = "open"
    LOST = "lost"
    RESUMING = "resuming"


class Uplink:
    """The reliable stream of one game (``game_id``) to the learner at ``endpoint``."""

    def __init__(self, spec: EnvSpec, schedule: WeightSchedule, connect: Callable[[], Channel], *,
                 game_id: str, seed: int, config_hash: str, mode: str, endpoint: str,
                 reply_timeout: float, progress: ProgressLine) -> None:
        self.spec, self.schedule, self._new_channel = spec, schedule, connect
        self.game_id, self.seed, self.config_hash, self.mode = game_id, seed, config_hash, mode
        self.endpoint, self.reply_timeout, self.progress = endpoint, reply_timeout, progress
        self.channel = connect()
        self.state = Link.CONNECTING
        self.sent = 0  # transitions sent (= the seq of the next one to send)
        self.credit = 0
        self.durable = 0  # every seq below it is in a durable learner state
        self.held: deque[Transitions] = deque()  # sent, not yet durable: sent again if need be
        self.requested: set[int] = set()  # weight versions asked for and not yet received
        self.received: dict[int, Weights] = {}
        self.bye: Bye | None = None
        self.finished = False  # the learner acknowledged the Bye
        self.arch: ArchSpec | None = None
        self.blocked_seconds = 0.0  # [s] waiting for credit
        self._silence_tried = False  # a silent connection was given up since the learner spoke
        self.reconnects = 0
        self.resent = 0  # [frames] transitions sent again after reconnecting
        self._lost: PeerLost | None = None  # what broke the connection (state LOST)
        self._deadline = 0.0  # [monotonic s] of the handshake going on
        self._began = 0.0  # [monotonic s] when the handshake going on began
        self._resumed_from = 0  # the last Welcome's resume_seq
        self._announce = False  # say that the learner is back once RESUMING is done
        self._start: Network | None = None  # the weights of the Welcome that started this game

    # ------------------------------------------------------------------------------ the game's
    def open(self, deadline: float) -> Network:
        """The first handshake, until ``deadline``; the weights to start with. The stream goes on
        from ``sent`` (0, or where the learner holds this game up to)."""
        self._connect(deadline)
        self._settle()  # a first handshake tried again on a new connection goes on from there
        assert self._start is not None
        return self._start

    def send(self, msg: Transitions) -> None:
        """Hold ``msg`` and send it (and whatever is due before it) once its credit has come."""
        self.held.append(msg)
        self._settle()

    def ask(self, version: int) -> None:
        """GetWeights(version); a version (not ``LATEST``) is awaited until it comes."""
        if version != LATEST:
            self.requested.add(version)
        self._send(GetWeights(version=version))
        self._settle()

    def weights(self, version: int) -> Network:
        """The weights of ``version`` (asked for before), checked; waits for them."""
        self._wait(lambda: version in self.received, f"weights version {version}")
        assert self.arch is not None
        return Network.arrived(self.received.pop(version), self.arch)

    def latest(self) -> Network | None:
        """The newest weights that have come (async mode), checked; None if none came."""
        self._drain()
        self._settle()
        if not self.received:
            return None
        assert self.arch is not None
        network = Network.arrived(self.received.pop(max(self.received)), self.arch)
        self.received.clear()
        return network

    def finish(self, bye: Bye) -> None:
        """Send ``bye`` and wait for its own Ack (no credit left, all durable): only then is
        the Bye surely in, and the game may forget its transitions."""
        self.bye = bye
        self._send(bye)
        self._wait(lambda: self.finished, "the final ack")

    def close(self) -> None:
        self.channel.close()

    # ------------------------------------------------------------------------------ the loop
    def _settle(self) -> None:
        """The one loop that reconnects: until the link is OPEN and every held message sent."""
        while True:
            if self.state is Link.LOST:
                self._reconnect()
            elif self.held and self.sent < self.held[-1].seq + len(self.held[-1].actions):
                self._send_held(next(m for m in self.held if m.seq == self.sent))
            elif self.state is Link.RESUMING:
                self._ask_again()
            else:
                return

    def _send_held(self, msg: Transitions) -> None:
        """Send ``msg`` if its credit has come, else wait for the credit (or a loss)."""
        n, at = len(msg.actions), self.sent
        if at + n > self.credit:
            waited = time.monotonic()
            self._await(lambda: at + n <= self.credit, f"credit for frames {at}..")
            self.blocked_seconds += time.monotonic() - waited
            return
        self.sent += n
        self._send(msg)

    def _ask_again(self) -> None:
        """The end of RESUMING: the versions still awaited asked again, the Bye sent again."""
        try:
            for version in sorted(self.requested):
                self.channel.send(GetWeights(version=version))
            if self.bye is not None:
                self.channel.send(self.bye)
        except PeerLost as lost:  # part of the handshake: tried again on a new connection
            self._retry(lost)
            self._connect(self._deadline)
            return
        self.state = Link.OPEN
        if self._announce:
            self._announce = False
            print(f"game {self.game_id}: the learner is back; going on from transition "
                  f"{self._resumed_from:,}", flush=True)

    def _wait(self, ready: Callable[[], bool], what: str) -> None:
        """Until ``ready()``: reconnect and resend when lost, take in replies meanwhile."""
        while True:
            self._settle()
            self._await(ready, what)
            if self.state is not Link.LOST:
                return

    def _await(self, ready: Callable[[], bool], what: str) -> None:
        """Take in replies until ``ready()`` or the link is lost, for up to ``reply_timeout``.
        A learner repeats its last Ack to a waiting game about once a second, so silence for
        ``liveness`` seconds means the connection is dead or was taken over by another with
        this game's id (ROUTER_HANDOVER): the link is lost, and the game reconnects."""
        self._drain()
        deadline = time.monotonic() + self.reply_timeout
        liveness = min(LIVENESS, self.reply_timeout / 4)
        while self.state is not Link.LOST and not ready():
            left = deadline - time.monotonic()
            try:
                self._handle(self._recv(max(min(left, liveness), 0.0), what))
                self._silence_tried = False  # the learner talks on this connection
            except PeerLost as lost:
                self._lose(lost)
            except PeerTimeout:
                if left <= liveness or self._silence_tried:
                    raise  # the whole reply_timeout has passed, or a new connection is silent too
                # Once, until the learner talks again: a connection that is silent as well after
                # the reconnect is a learner that hangs, and the wait ends at reply_timeout.
                self._silence_tried = True
                self._lose(PeerLost(f"the learner has been silent for {liveness:g} s (its "
                                    f"connection died or was taken over)"))

    # ------------------------------------------------------------------------------ connecting
    def _reconnect(self) -> None:
        """LOST -> CONNECTING -> RESUMING: wait for the learner to come back (a restart with
        --resume), for up to ``reply_timeout``."""
        self.progress.close()
        self.reconnects += 1
        print(f"game {self.game_id}: {self._lost}; waiting up to {self.reply_timeout:g} s for the "
              f"learner to come back (launch.py learner --resume RUN_DIR), holding transitions "
              f"{self.held[0].seq if self.held else self.sent:,}..{self.sent:,}", flush=True)
        self.channel.close()
        self.channel = self._new_channel()
        self.state, self._announce = Link.CONNECTING, True
        self._connect(time.monotonic() + self.reply_timeout)

    def _connect(self, deadline: float) -> None:
        """Hello and Welcome, again on a new connection whenever the learner is lost before its
        Welcome (it died, or restarted, during the handshake), until ``deadline``."""
        self._deadline = deadline
        self._began = time.monotonic()  # the waits it prints count from here, to the deadline
        while True:
            try:
                self._handshake(max(deadline - time.monotonic(), 0.0))
                return
            except PeerLost as lost:
                self._retry(lost)

    def _retry(self, lost: PeerLost) -> None:
        """A handshake lost: a new connection to try again on, or ``lost`` past the deadline."""
        if time.monotonic() >= self._deadline:
            raise lost
        self.progress.close()
        print(f"game {self.game_id}: {lost} before its welcome; trying again",
              file=sys.stderr, flush=True)
        time.sleep(0.1)  # never a tight loop, whatever the peer does
        self.channel.close()
        self.channel = self._new_channel()
        self.state = Link.CONNECTING

    def _handshake(self, timeout: float) -> None:
        """Hello, Welcome: CONNECTING -> OPEN (a new game) or RESUMING (a game going on)."""
        held_from = self.held[0].seq if self.held else self.sent
        self.channel.send(Hello(game_id=self.game_id, seed=self.seed, config_hash=self.config_hash,
                                mode=self.mode, env=self.spec, next_seq=self.sent,
                                held_from=held_from))
        welcome = self._welcome(timeout)
        if (welcome.weight_period, welcome.weight_lag) != (self.schedule.period,
                                                           self.schedule.lag):
            raise RuntimeError(
                f"the learner refreshes weights every {welcome.weight_period} frames with lag "
                f"{welcome.weight_lag}; this game is configured for {self.schedule.period} "
                f"and {self.schedule.lag}")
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
        self._resumed_from = start
        if self.sent == 0 and not self.held:  # a new game: from 0, or where the learner holds it
            self.sent = self.durable = start
            self._start = Network.arrived(welcome.weights, self.arch)
            if start and self.mode == "deterministic":
                # Going on at `start`, it will wait for the versions that a game playing from 0
                # would have asked for in the last lag frames: ask for them now.
                for version in self.schedule.asked_before(start):
                    self.requested.add(version)
                    self.channel.send(GetWeights(version=version))
            self.state = Link.OPEN
            return
        if not held_from <= start <= self.sent or (
                start < self.sent and not any(m.seq == start for m in self.held)):
            raise RuntimeError(f"the learner goes on from transition {start}, but this game can "
                               f"send only [{held_from}, {self.sent}) again")
        self.resent += self.sent - start
        self.sent = start  # _settle sends the rest again, the very same messages
        self.state = Link.RESUMING

    def _welcome(self, timeout: float) -> Welcome:
        """The Welcome, within ``timeout``, saying every WAIT_NOTICE s that the game waits."""
        deadline = time.monotonic() + timeout
        began = self._began
        while True:
            left = max(deadline - time.monotonic(), 0.0)
            if left > WAIT_NOTICE:  # say so every WAIT_NOTICE s, rather than wait in silence
                try:
                    welcome = self._recv(WAIT_NOTICE, "the learner's welcome")
                except PeerTimeout:
                    # The whole wait to the handshake's deadline: the same total however many
                    # handshakes it took (a retried one does not start the count again).
                    self.progress.close()
                    print(f"game {self.game_id}: waiting for the learner at {self.endpoint} "
                          f"({time.monotonic() - began:.0f} of "
                          f"{round(self._deadline - began, 1):g} s)", file=sys.stderr, flush=True)
                    continue
            else:
                welcome = self._recv(left, "the learner's welcome")
            if isinstance(welcome, Welcome):
                return welcome
            if not isinstance(welcome, (Ack, WeightsMsg)):
                raise RuntimeError(f"expected a welcome from the learner, got {welcome.kind}")
            # Easy to miss: a game that takes over its routing id from a dead process can get
            # the replies to that process's last messages before its own Welcome: not ours.

    # ------------------------------------------------------------------------------ the channel
    def _lose(self, lost: PeerLost) -> None:
        self._lost, self.state = lost, Link.LOST

    def _send(self, msg: Message) -> None:
        try:
            self.channel.send(msg)
        except PeerLost as lost:
            self._lose(lost)

    def _drain(self) -> None:
        try:
            while self.channel.poll(0):
                self._handle(self._recv(0, "a message"))
        except PeerLost as lost:
            if not self.finished:  # after the Bye's own Ack, a learner that closes is done
                self._lose(lost)

    def _recv(self, timeout: float, what: str) -> Message:
        try:
            return self.channel.recv(timeout, what)
        except ProtocolError as exc:  # answered, then the game stops: its learner is broken
            self.channel.send(Error.about(exc))
            raise RuntimeError(f"the learner sent a bad message while the game waited for "
                               f"{what}: {exc}") from None

    def _handle(self, msg: Message) -> None:
        if isinstance(msg, Ack):
            if msg.next_seq > self.sent:
                raise RuntimeError(f"the learner acknowledged transitions up to {msg.next_seq}, "
                                   f"but this game has sent only {self.sent}")
            self.credit = max(self.credit, msg.credit)
            self.durable = max(self.durable, msg.durable_seq)
            # PROTOCOL.md: the answer to Bye is the one Ack with no credit beyond next_seq.
            self.finished |= self.bye is not None and \
                msg.next_seq == msg.credit == msg.durable_seq == self.bye.frames
            while self.held and self.held[0].seq + len(self.held[0].actions) <= self.durable:
                self.held.popleft()
        elif isinstance(msg, WeightsMsg):
            version = msg.weights.version
            if self.mode == "async" or version in self.requested:  # else: not asked for
                self.received[version] = msg.weights
                self.requested.discard(version)
        else:
            raise RuntimeError(f"unexpected {msg.kind} message from the learner")

