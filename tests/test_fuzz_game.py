"""Fuzzing the game end of the protocol with hypothesis (PROTOCOL.md sections 3, 4, 8 and 9;
the strategies are ``tests/fuzz_strategies.py``'s).

Game (`test_game_survives_fuzzing_or_stops_with_a_clear_error`). A scripted learner (a ROUTER
socket here) welcomes real GameClients and serves them (Acks, weights); between two of a game's
batches it sends one generated message (random bytes, msgpack junk, truncated, flipped or mutated
learner messages, kinds a game must not get, Acks with absurd or inconsistent counts, weights with
wrong shapes, names, dtypes, NaN or huge values, for the version the game will act with or
another, Errors, multi-part frames; sometimes in place of the Welcome), then an Ack that lets the
game go on. The game must take each message in and either go on or stop with ProtocolError,
RemoteError, PeerTimeout or RuntimeError and a message; it must never hang and never act with
non-finite weights. A game that stopped is replaced by a new one. At least 2,000 messages are
taken in by games.

The run is reproducible (hypothesis derandomized, no example database, generation only) and
bounded in count and wall-clock time. After it come the bugs that fuzzing found, each pinned by
a test.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from typing import Any, Callable

import numpy as np
import pytest
import zmq
from hypothesis import given, settings
from hypothesis import strategies as st

from experiment.runs.run import free_endpoint
from fuzz_strategies import (
    FUZZ_BUDGET_S, GAME_ALLOWED, GAME_ARCH, GAME_CONFIG, GAME_FUZZ, GAME_K, GAME_MESSAGES,
    GAME_PER_EXAMPLE, GAME_STEP, HANG_S, SETTINGS, SPEC, STOP, Fuzz, SetupError, pack, require,
    weights_of,
)
from game.client import GameClient
from game.config import ActingConfig
from game.policy import EpsilonSchedule
from protocol.codec import decode, encode
from protocol.fields import ProtocolError
from protocol.messages import (
    Ack, Bye, Error, GetWeights, Hello, Message, Transitions, WeightsMsg, Welcome,
)
from protocol.models import ArchSpec
from protocol.transport import LearnerChannel

class Hang(Exception):
    """A game neither went on nor stopped."""


class FakeLearner:
    """A scripted learner: one ROUTER that welcomes real GameClients, one at a time, serves them
    (an Ack per batch raising the credit by GAME_STEP, the weights asked for) and feeds them
    fuzz."""

    def __init__(self, acting: ActingConfig = GAME_CONFIG.acting) -> None:
        self.channel = LearnerChannel(free_endpoint())
        self.endpoint = self.channel.endpoint
        self.acting = acting
        self.started = 0

    def close(self) -> None:
        self.channel.close()

    def game(self, frames: int = 10**9, seed: int | None = None,
             epsilon: EpsilonSchedule | None = None) -> "FuzzedGame":
        self.started += 1
        acting = self.acting if epsilon is None else \
            ActingConfig(epsilon=epsilon, weight_period=self.acting.weight_period,
                         weight_lag=self.acting.weight_lag, send_batch=self.acting.send_batch)
        return FuzzedGame(self, f"g{self.started}", frames, acting,
                          self.started if seed is None else seed)


class FuzzedGame:
    """A real GameClient in a thread, and the scripted learner's side of its session."""

    def __init__(self, learner: FakeLearner, game_id: str, frames: int, acting: ActingConfig,
                 seed: int) -> None:
        self.learner, self.game_id, self.identity = learner, game_id, game_id.encode()
        self.result: dict[str, Any] = {}
        self.client: GameClient | None = None
        self.sent_bytes = 0  # [bytes] every frame sent to this game (its channel counts them in)
        self.messages = 0  # from the game
        self.acked = self.credit = self.requested = 0
        self.arch = GAME_ARCH
        self.errors: list[Error] = []  # the game answering a message with an Error
        ready = threading.Event()

        def play() -> None:
            try:
                self.client = GameClient(GAME_CONFIG.env, acting, seed=seed, config_hash="fuzz",
                                         endpoint=learner.endpoint, game_id=game_id,
                                         handshake_timeout=3.0, reply_timeout=3.0,
                                         progress=False)
                ready.set()
                self.client.run(frames)
                self.result["finished"] = True
            except BaseException as exc:  # reported to the test thread
                self.result["error"] = exc
            finally:
                self.ended_at = time.monotonic()
                ready.set()

        self.ended_at: float | None = None
        self.thread = threading.Thread(target=play, daemon=True, name=game_id)
        self.thread.start()
        ready.wait(10)
        self.hello = self._next(10.0)
        require(isinstance(self.hello, Hello), f"game {game_id} said no Hello: {self.result}")

    @property
    def alive(self) -> bool:
        return self.thread.is_alive()

    def _ended_since(self) -> float:
        """Seconds since the game's thread ended (0 while it runs)."""
        return 0.0 if self.ended_at is None else time.monotonic() - self.ended_at

    def drain(self, until: Callable[[], bool], limit: float = 30.0) -> None:
        """Serve what an ended game sent last until ``until()``: a game that stops right after
        its last message may end before that message has arrived, and on a loaded machine its
        socket's I/O thread may take seconds to send it (its linger allows that), so this waits
        for the message expected, up to ``limit`` seconds, not for a fixed grace."""
        deadline = time.monotonic() + limit
        while not until() and time.monotonic() < deadline:
            msg = self._next(0.05, after_end=limit)
            if msg is not None:
                self.serve(msg, acks=False)

    @property
    def taken_in(self) -> int:
        return self.client.uplink.channel.bytes_in if self.client else 0

    def send(self, parts: tuple[bytes, ...]) -> None:
        try:
            self.learner.channel.sock.send_multipart([self.identity, *parts])
        except zmq.ZMQError:
            return
        self.sent_bytes += sum(len(p) for p in parts)

    def welcome(self, arch: ArchSpec = GAME_ARCH, credit: int = GAME_STEP) -> None:
        self.arch, self.credit = arch, credit
        self.send((encode(Welcome(run_id="fuzz", arch=arch, weights=weights_of(arch, 0),
                                  weight_period=GAME_K, weight_lag=GAME_K, credit=credit)),))

    def _next(self, timeout: float, after_end: float = 0.0) -> Message | None:
        """The next message from this game (others' leftovers are dropped), or None once the
        game has stopped (``after_end`` seconds ago: what it sent last may still be on its
        way) or ``timeout`` has passed."""
        deadline = time.monotonic() + max(timeout, after_end)
        sock = self.learner.channel.sock
        while True:
            if sock.poll(0):
                identity, msg = self.learner.channel.recv()
                if identity != self.identity:
                    continue
                if isinstance(msg, ProtocolError):
                    raise AssertionError(f"game {self.game_id} sent a bad message: {msg}")
                self.messages += 1
                return msg
            if time.monotonic() >= deadline or (not self.alive and
                                                 self._ended_since() >= after_end):
                return None
            sock.poll(1)  # [ms]

    def serve(self, msg: Message, acks: bool = True) -> None:
        if isinstance(msg, Transitions) and acks:
            end = msg.seq + len(msg.actions)
            self.acked = max(self.acked, end)
            self.credit = max(self.credit, end + GAME_STEP)
            self.send((encode(Ack(next_seq=end, credit=self.credit, durable_seq=end)),))
        elif isinstance(msg, GetWeights):
            self.requested = version = max(msg.version, 0)
            self.send((encode(WeightsMsg(weights=weights_of(self.arch, version, version))),))
        elif isinstance(msg, Bye) and acks:
            self.send((encode(Ack(next_seq=msg.frames, credit=msg.frames,
                                  durable_seq=msg.frames)),))
        elif isinstance(msg, Error):
            self.errors.append(msg)
        elif not isinstance(msg, (Transitions, Bye)):
            raise AssertionError(f"game {self.game_id} sent a {msg.kind}")

    def pump(self, until: Callable[[], bool], what: str, acks: bool = True,
             limit: float = 30.0) -> None:
        """Serve the game until ``until()`` or its end; a game that neither goes on nor stops
        within HANG_S hangs, and one still going after ``limit`` seconds is an error too."""
        deadline, end = time.monotonic() + HANG_S, time.monotonic() + limit
        while not until():
            if time.monotonic() > end:
                raise Hang(f"game {self.game_id} still going {limit} s after {what}")
            msg = self._next(0.001)
            if msg is not None:
                self.serve(msg, acks)
                deadline = time.monotonic() + HANG_S
            elif not self.alive:
                return
            elif time.monotonic() > deadline:
                raise Hang(f"game {self.game_id} neither went on nor stopped within {HANG_S} s "
                           f"after {what}")

    def deliver(self, item: Fuzz) -> str:
        """Send one generated message and an Ack that lets the game go on; 'unread' if the game
        stopped before taking it in, 'went on' or 'stopped' after."""
        parts = item.parts
        if item.tree is not None:
            tree = item.tree
            if item.version is not None:
                tree["body"]["weights"]["version"] = {"requested": self.requested,
                                                      "next": self.requested + GAME_K}.get(
                    item.version, item.version)  # type: ignore[arg-type]
            if item.durable_within_sent:
                tree["body"]["durable_seq"] = min(tree["body"]["durable_seq"], self.acked)
            parts = (pack(tree),)
        mark = self.sent_bytes + len(parts[0])  # a game reads a multi-part message frame by frame
        self.send(parts)
        self.credit += GAME_STEP
        self.send((encode(Ack(next_seq=self.acked, credit=self.credit, durable_seq=self.acked)),))
        nudged = self.sent_bytes
        self.pump(lambda: self.taken_in >= nudged, item.what)
        if self.taken_in < mark:
            return "unread"
        before = self.messages
        self.pump(lambda: self.messages > before, item.what)
        return "went on" if self.alive else "stopped"

    def deliver_before_welcome(self, item: Fuzz) -> str:
        """Send one generated message where the game waits for its Welcome, then the Welcome:
        'went on' (it ignored the message and started playing) or 'stopped'."""
        self.send(item.parts)
        self.welcome()
        welcomed = self.sent_bytes
        self.pump(lambda: self.taken_in >= welcomed, f"{item.what} before the welcome")
        before = self.messages
        self.pump(lambda: self.messages > before, f"{item.what} before the welcome")
        return "went on" if self.alive else "stopped"

    def stop(self) -> None:
        if self.alive:
            self.send((encode(STOP),))
            self.pump(lambda: False, "the stop message")
        self.thread.join(5)

    def check_weights_finite(self) -> None:
        if self.client is None:
            return
        held = [*(self.client.network.params.values() if self.client.network else ()),
                *(a for w in self.client.uplink.received.values() for a in w.params.values())]
        assert all(np.isfinite(a).all() for a in held), \
            f"game {self.game_id} holds non-finite weights"


def test_game_survives_fuzzing_or_stops_with_a_clear_error():
    learner = FakeLearner()
    tally: Counter[tuple[str, str]] = Counter()
    problems: list[str] = []
    state: dict[str, Any] = {"game": None, "taken": 0}
    started = time.monotonic()

    def fresh_game() -> FuzzedGame:
        game = learner.game()
        game.welcome()
        game.pump(lambda: game.messages >= 2, "the welcome")  # the Hello and a first batch
        return game

    def judge(game: FuzzedGame, what: str, result: str) -> None:
        if not game.alive:  # "unread": stopped by an earlier message (weights used later)
            exc = game.result.get("error")
            if not isinstance(exc, GAME_ALLOWED) or not str(exc):
                problems.append(f"{what} (or one before it): the game crashed with "
                                f"{type(exc).__name__}: {exc!r}")
            if result == "stopped":
                result = type(exc).__name__
        where = " [before the welcome]" if what.endswith("[before the welcome]") else ""
        tally[((what.split(" (")[0] if not what.startswith("weights") else what)
               .replace(" [before the welcome]", "") + where, result)] += 1
        if result != "unread":
            state["taken"] += 1

    @settings(SETTINGS, max_examples=GAME_MESSAGES // GAME_PER_EXAMPLE + 60)
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        for _ in range(GAME_PER_EXAMPLE):
            # Draws do not depend on how far the run is (hypothesis checks that); sends do.
            item = data.draw(GAME_FUZZ, label="message")
            before_welcome = data.draw(st.integers(0, 9), label="before welcome") == 0
            if problems or state["taken"] >= GAME_MESSAGES or \
                    time.monotonic() - started > FUZZ_BUDGET_S:
                continue
            try:
                game = state["game"]
                if before_welcome and item.tree is None and not _is_welcome(item.parts):
                    if game is not None:
                        game.stop()
                        game.check_weights_finite()
                    game = state["game"] = learner.game()
                    judge(game, f"{item.what} [before the welcome]",
                          game.deliver_before_welcome(item))
                    continue
                if game is None or not game.alive:
                    if game is not None:
                        game.check_weights_finite()
                    game = state["game"] = fresh_game()
                judge(game, item.what, game.deliver(item))
            except (AssertionError, Hang, SetupError) as exc:
                problems.append(f"{item.what}: {exc}")

    try:
        fuzz()
        if state["game"] is not None:
            state["game"].stop()
            state["game"].check_weights_finite()
    finally:
        learner.close()
    elapsed = time.monotonic() - started
    print(f"\ngame fuzz: {state['taken']:,} messages taken in by {learner.started} games in "
          f"{elapsed:.1f} s")
    for (what, result), count in sorted(tally.items()):
        print(f"  {what:60s} {result:15s} {count}")
    assert not problems, "\n".join(problems[:20])
    assert state["taken"] >= GAME_MESSAGES, \
        f"only {state['taken']} messages within the {FUZZ_BUDGET_S} s budget"
    results = {result for (_, result) in tally}
    assert "went on" in results and "RuntimeError" in results and "RemoteError" in results
    # Weights with NaN or infinity never get past the decoder (held weights are checked above).
    assert all(result != "went on" for (what, result) in tally if "non-finite" in what)


def _is_welcome(parts: tuple[bytes, ...]) -> bool:
    """Whether a game could take any of these frames for its Welcome (it would then play on)."""
    for part in parts:
        try:
            if isinstance(decode(part), Welcome):
                return True
        except ProtocolError:
            pass
    return False




@pytest.mark.parametrize("arch", [ArchSpec("dueling_mlp", (26,), 7, (16,)),
                                  ArchSpec("dueling_mlp", SPEC.obs_shape, 9, (16,))],
                         ids=["in_shape", "n_actions"])
def test_game_refuses_a_welcome_whose_network_does_not_fit_its_observations(arch):
    learner = FakeLearner()
    try:
        game = learner.game(frames=200, epsilon=EpsilonSchedule(0.0, 0.0, 1))  # always greedy
        game.welcome(arch=arch, credit=1_000)
        game.pump(lambda: False, "a welcome for another network")
        game.drain(lambda: bool(game.errors))  # the Error it sent just before it stopped
        exc = game.result.get("error")
        assert isinstance(exc, (RuntimeError, ProtocolError)), \
            f"the game ended with {type(exc).__name__}: {exc}"
        assert [e.code for e in game.errors] == ["mismatch"]
    finally:
        learner.close()


def test_a_bad_frame_from_the_learner_is_answered_or_stops_the_game_cleanly():
    learner = FakeLearner()
    try:
        game = learner.game()
        game.welcome()
        game.pump(lambda: game.messages >= 2, "the welcome")
        game.deliver(Fuzz("random bytes", (b"\xc1",)))
        game.stop()
        exc = game.result.get("error")
        assert exc is None or isinstance(exc, (RuntimeError, ValueError)), \
            f"the game stopped with {type(exc).__name__}: {exc}"
    finally:
        learner.close()


def test_game_refuses_an_ack_for_transitions_it_never_sent():
    learner = FakeLearner()
    try:
        game = learner.game(frames=30)
        game.welcome()
        first = game._next(5.0)
        require(isinstance(first, Transitions), f"no transitions: {first}")
        game.send((encode(Ack(next_seq=10**6, credit=10**6 + GAME_STEP, durable_seq=10**6)),))
        game.pump(lambda: False, "an Ack for a million transitions", acks=False)
        assert "finished" not in game.result, \
            "the game ended its run although the learner acknowledged none of its transitions"
        exc = game.result.get("error")
        assert isinstance(exc, GAME_ALLOWED) and str(exc), \
            f"the game crashed with {type(exc).__name__}: {exc!r}"
    finally:
        learner.close()
