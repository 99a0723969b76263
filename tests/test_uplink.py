"""The game's uplink (game/uplink.py) driven through fake channels, without a socket.

A scripted learner answers every message at once (an Ack per batch, the weights asked for, the
Bye's own Ack) and can break the connection on any send; each case is a script of the game's
calls and the wire it must produce: which channel (1 = the first connection) carried which
message, in order.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from game.config import EnvConfig, env_spec
from game.network import Network
from game.uplink import Link, Uplink
from protocol import arch_for
from protocol.messages import (
    Ack, Bye, Error, GetWeights, Hello, Message, ProtocolError, Transitions, Weights, WeightsMsg,
    Welcome,
)
from protocol.models import ArchSpec, init_params
from protocol.progress import ProgressLine
from protocol.schedule import LATEST, WeightSchedule
from protocol.transport import PeerLost, PeerTimeout

SPEC = env_spec(EnvConfig())
ARCH = arch_for(SPEC, hidden=(8,))
BATCH = 50


def weights(version: int, arch: ArchSpec = ARCH) -> Weights:
    return Weights(version=version, arch_name=arch.name,
                   params=init_params(arch, np.random.default_rng(version)))


class Learner:
    """One scripted learner behind every channel the uplink opens.

    durable_seq lags one message behind (the learner's newest state holds all but the last
    batch), and a Hello after a break is answered from that durable position (a learner that
    restarted from its state). ``fail_at``: the n-th send (counted over all channels) breaks the
    connection instead. ``window``: the credit beyond each Ack (None: never more credit).
    """

    def __init__(self, fail_at: tuple[int, ...] = (), window: int | None = 1000,
                 schedule: WeightSchedule = WeightSchedule(100, 100), **welcome: Any) -> None:
        self.fail_at, self.window, self.schedule = set(fail_at), window, schedule
        self.welcome = welcome  # Welcome fields to override
        self.wire: list[str] = []
        self.sent: list[Message] = []
        self.channels: list[FakeChannel] = []
        self.sends = 0
        self.ends: list[int] = []  # the end of every batch received since the last restart
        self.first_hello = True
        self.before_welcome: list[Message] = []  # queued ahead of the (first) Welcome
        self.after: dict[int, list[Message]] = {}  # after the n-th send: these come too

    @property
    def durable(self) -> int:
        return self.ends[-2] if len(self.ends) >= 2 else 0

    def connect(self) -> FakeChannel:
        self.channels.append(FakeChannel(self, len(self.channels) + 1))
        return self.channels[-1]

    def take(self, channel: FakeChannel, msg: Message) -> None:
        self.sends += 1
        if self.sends in self.fail_at:
            raise PeerLost("the connection to the learner at fake broke")
        self.sent.append(msg)
        self.wire.append(f"{channel.number}:{describe(msg)}")
        q = channel.inbox
        if isinstance(msg, Hello):
            resume = 0 if self.first_hello else self.durable
            self.ends = [e for e in self.ends if e <= resume]
            q.extend(self.before_welcome if self.first_hello else [])
            self.first_hello = False
            fields: dict[str, Any] = dict(run_id="r", arch=ARCH, weights=weights(0),
                                          weight_period=self.schedule.period,
                                          weight_lag=self.schedule.lag,
                                          credit=resume + (self.window or BATCH), resume_seq=resume)
            fields.update(self.welcome)
            q.append(Welcome(**fields))
        elif isinstance(msg, Transitions):
            end = msg.seq + len(msg.actions)
            self.ends.append(end)
            credit = end + self.window if self.window is not None else BATCH
            q.append(Ack(next_seq=end, credit=credit, durable_seq=self.durable))
        elif isinstance(msg, GetWeights):
            q.append(WeightsMsg(weights=weights(msg.version if msg.version >= 0 else 7 * 100)))
        elif isinstance(msg, Bye):
            q.append(Ack(next_seq=msg.frames, credit=msg.frames, durable_seq=msg.frames))
        q.extend(self.after.pop(self.sends, []))


class FakeChannel:
    """A connection to the scripted learner: replies wait in ``inbox``; an empty inbox times out
    at once (a wait that would never end), or breaks (``lost_when_empty``)."""

    def __init__(self, learner: Learner, number: int) -> None:
        self.learner, self.number = learner, number
        self.inbox: deque[Message | Exception] = deque()
        self.lost_when_empty = False
        self.closed = False

    def send(self, msg: Message) -> None:
        self.learner.take(self, msg)

    def poll(self, timeout_s: float) -> bool:
        if not self.inbox and self.lost_when_empty:
            raise PeerLost("the connection to the learner at fake broke")
        return bool(self.inbox)

    def recv(self, timeout_s: float, waiting_for: str) -> Message:
        if not self.poll(timeout_s):
            raise PeerTimeout(f"no reply from the learner within {timeout_s:g} s while waiting "
                              f"for {waiting_for}; is it running and reachable?")
        item = self.inbox.popleft()
        if isinstance(item, Exception):
            raise item
        return item

    def close(self) -> None:
        self.closed = True


def describe(msg: Message) -> str:
    if isinstance(msg, Hello):
        return f"hello {msg.next_seq} {msg.held_from}"
    if isinstance(msg, Transitions):
        return f"transitions {msg.seq}"
    if isinstance(msg, GetWeights):
        return f"get_weights {msg.version}"
    if isinstance(msg, Bye):
        return f"bye {msg.frames}"
    assert isinstance(msg, Error)
    return f"error {msg.code}"


def batch(seq: int, n: int = BATCH) -> Transitions:
    return Transitions(
        game_id="g", seq=seq, frames=np.zeros((n, *SPEC.frame_shape), np.float32),
        actions=np.zeros(n, np.uint8), rewards=np.zeros(n, np.float32),
        terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
        episode_start=np.eye(1, n, dtype=bool)[0] if seq == 0 else np.zeros(n, bool),
        first_frames=np.zeros((1 if seq == 0 else 0, *SPEC.frame_shape), np.float32),
        branch=np.zeros(n, np.uint8), epsilon=np.ones(n, np.float32),
        outcome=np.zeros(n, np.uint8), blocked_seconds=0.0)


def uplink(learner: Learner, mode: str = "deterministic", reply_timeout: float = 5.0) -> Uplink:
    return Uplink(SPEC, learner.schedule, learner.connect, game_id="g", seed=0,
                  config_hash="h", mode=mode, endpoint="fake", reply_timeout=reply_timeout,
                  progress=ProgressLine(False))


def play(link: Uplink, script: str) -> list[Any]:
    """Run ``script``: open, then "s" a batch, "aV" ask for V, "wV" wait for V, "l" latest,
    "b" the Bye, separated by spaces. Returns what each call returned."""
    out: list[Any] = [link.open(1e18)]
    seq = link.sent
    for step in script.split():
        if step == "s":
            link.send(batch(seq))
            seq += BATCH
        elif step[0] == "a":
            link.ask(int(step[1:]))
        elif step[0] == "w":
            out.append(link.weights(int(step[1:])))
        elif step == "l":
            out.append(link.latest())
        else:
            assert step == "b"
            link.finish(Bye(game_id="g", frames=seq, episodes=0))
    return out


STREAM = "s s a100 s s w100 a200 s s b"
CASES = [
    # (name, fail_at, window, wire, reconnects, resent)
    ("no faults", (), 1000,
     ["1:hello 0 0", "1:transitions 0", "1:transitions 50", "1:get_weights 100",
      "1:transitions 100", "1:transitions 150", "1:get_weights 200", "1:transitions 200",
      "1:transitions 250", "1:bye 300"], 0, 0),
    ("credit for one batch at a time: the same wire", (), BATCH + 10,
     ["1:hello 0 0", "1:transitions 0", "1:transitions 50", "1:get_weights 100",
      "1:transitions 100", "1:transitions 150", "1:get_weights 200", "1:transitions 200",
      "1:transitions 250", "1:bye 300"], 0, 0),
    # The 4th send (batch 100) breaks: Hello again with what was sent and what is held, the held
    # batches again from the learner's durable 50, the version still awaited asked again.
    ("lost sending a batch", (5,), 1000,
     ["1:hello 0 0", "1:transitions 0", "1:transitions 50", "1:get_weights 100",
      "2:hello 150 0", "2:transitions 50", "2:transitions 100", "2:get_weights 100",
      "2:transitions 150", "2:get_weights 200", "2:transitions 200", "2:transitions 250",
      "2:bye 300"], 1, 100),
    # Acks are read only while the game waits: the learner holds more than the game knows.
    ("lost asking for weights", (4,), 1000,
     ["1:hello 0 0", "1:transitions 0", "1:transitions 50", "2:hello 100 0",
      "2:transitions 50", "2:get_weights 100", "2:transitions 100", "2:transitions 150",
      "2:get_weights 200", "2:transitions 200", "2:transitions 250", "2:bye 300"], 1, 50),
    # Lost again while sending the held batches again: one loop reconnects once more and asks
    # again once (a handshake inside a send would ask twice).
    ("lost during the resend", (5, 8), 1000,
     ["1:hello 0 0", "1:transitions 0", "1:transitions 50", "1:get_weights 100",
      "2:hello 150 0", "2:transitions 50", "3:hello 150 0", "3:transitions 50",
      "3:transitions 100", "3:get_weights 100", "3:transitions 150", "3:get_weights 200",
      "3:transitions 200", "3:transitions 250", "3:bye 300"], 2, 200),
    # Lost re-asking: part of the handshake, tried again on a new connection (not a reconnect).
    ("lost asking again", (5, 9), 1000,
     ["1:hello 0 0", "1:transitions 0", "1:transitions 50", "1:get_weights 100",
      "2:hello 150 0", "2:transitions 50", "2:transitions 100", "3:hello 150 0",
      "3:transitions 100", "3:get_weights 100", "3:transitions 150", "3:get_weights 200",
      "3:transitions 200", "3:transitions 250", "3:bye 300"], 1, 150),
    # The Bye sent again after the versions still awaited (200 was asked for, never waited for).
    ("lost sending the Bye", (10,), 1000,
     ["1:hello 0 0", "1:transitions 0", "1:transitions 50", "1:get_weights 100",
      "1:transitions 100", "1:transitions 150", "1:get_weights 200", "1:transitions 200",
      "1:transitions 250", "2:hello 300 150", "2:transitions 250", "2:get_weights 200",
      "2:bye 300"], 1, 50),
    ("lost sending the Hello again", (5, 6), 1000,
     ["1:hello 0 0", "1:transitions 0", "1:transitions 50", "1:get_weights 100",
      "3:hello 150 0", "3:transitions 50", "3:transitions 100", "3:get_weights 100",
      "3:transitions 150", "3:get_weights 200", "3:transitions 200", "3:transitions 250",
      "3:bye 300"], 1, 100),
]


@pytest.mark.parametrize(("name", "fail_at", "window", "wire", "reconnects", "resent"), CASES,
                         ids=[c[0] for c in CASES])
def test_the_wire_of_a_stream_with_faults(name: str, fail_at: tuple[int, ...], window: int,
                                          wire: list[str], reconnects: int, resent: int) -> None:
    learner = Learner(fail_at, window)
    link = uplink(learner)
    out = play(link, STREAM)
    assert learner.wire == wire
    assert (link.reconnects, link.resent, link.finished, link.state) == \
        (reconnects, resent, True, Link.OPEN)
    assert isinstance(out[1], Network) and out[1].version == 100
    assert all(c.closed for c in learner.channels[:-1])


def test_a_resend_sends_the_very_same_messages() -> None:
    learner = Learner((5,))
    play(uplink(learner), STREAM)
    first = {m.seq: m for m in learner.sent[:3] if isinstance(m, Transitions)}
    again = [m for m in learner.sent[4:6] if isinstance(m, Transitions)]
    assert again[0] is first[50]


def test_reconnecting_never_reenters_itself(monkeypatch: pytest.MonkeyPatch) -> None:
    depth = {"now": 0, "most": 0}
    for name in ("_settle", "_connect", "_handshake", "_reconnect"):
        method = getattr(Uplink, name)

        def counted(self: Uplink, *args: Any, _method: Callable[..., Any] = method) -> Any:
            depth["now"] += 1
            depth["most"] = max(depth["most"], depth["now"])
            try:
                return _method(self, *args)
            finally:
                depth["now"] -= 1

        monkeypatch.setattr(Uplink, name, counted)
    link = uplink(Learner((5, 8, 12, 13)))
    play(link, STREAM)
    assert link.reconnects >= 2
    # _settle -> _reconnect -> _connect -> _handshake, and never one of them inside itself
    assert depth["most"] <= 4


def test_a_new_game_goes_on_where_the_learner_holds_it() -> None:
    learner = Learner(schedule=WeightSchedule(500, 1000), resume_seq=1500, credit=3000,
                      weights=weights(1000))
    link = uplink(learner)
    start = link.open(1e18)
    assert learner.wire == ["1:hello 0 0", "1:get_weights 500", "1:get_weights 1000"]
    assert (link.sent, link.durable, start.version) == (1500, 1500, 1000)
    assert link.requested == {500, 1000}


def test_stale_replies_before_the_welcome_are_ignored() -> None:
    learner = Learner()
    learner.before_welcome = [Ack(next_seq=9, credit=9, durable_seq=9),
                              WeightsMsg(weights=weights(100))]
    link = uplink(learner)
    link.open(1e18)
    assert (link.sent, link.credit, link.received) == (0, 1000, {})


def test_weights_not_asked_for_are_ignored_and_async_takes_the_newest() -> None:
    learner = Learner()
    learner.after[2] = [WeightsMsg(weights=weights(300))]  # never asked for
    link = uplink(learner)
    play(link, "s s a100 w100")
    assert link.received == {} and link.requested == set()
    learner = Learner()
    link = uplink(learner, mode="async")
    out = play(link, "s l a-1 s l")
    assert out[1] is None and out[2].version == 700
    assert learner.wire[-2:] == ["1:get_weights -1", "1:transitions 50"]
    assert LATEST not in link.requested


def test_a_learner_that_closes_after_the_final_ack_is_done() -> None:
    learner = Learner()
    link = uplink(learner)
    play(link, "s")
    link.channel.lost_when_empty = True  # type: ignore[attr-defined]
    link.finish(Bye(game_id="g", frames=50, episodes=0))
    assert link.finished and link.reconnects == 0 and link.state is Link.OPEN


ERRORS = [
    # (name, learner, script, exception, message, last on the wire)
    # Silent for a quarter of the reply timeout, the game reconnects once (a displaced
    # connection) and sends its batch again; silent on the new connection too, it gives up.
    ("no credit ever comes", dict(window=None), "s s", PeerTimeout, "credit for frames 50..",
     "2:transitions 0"),
    ("another weight schedule", dict(weight_period=200, weight_lag=200), "", RuntimeError,
     "the learner refreshes weights every 200 frames with lag 200; this game is configured "
     "for 100 and 100", "1:hello 0 0"),
    ("a network that does not fit", dict(arch=ArchSpec("dueling_mlp", (5,), 7, (8,)),
                                         weights=weights(0, ArchSpec("dueling_mlp", (5,), 7, (8,)))),
     "", RuntimeError, "does not fit this game's observations", "1:error mismatch"),
    ("weights that do not fit the network", dict(weights=weights(0, arch_for(SPEC))), "",
     ProtocolError, "Weights.params", "1:hello 0 0"),
]


@pytest.mark.parametrize(("name", "fields", "script", "error", "text", "last"), ERRORS,
                         ids=[e[0] for e in ERRORS])
def test_what_stops_a_game(name: str, fields: dict[str, Any], script: str, error: type,
                           text: str, last: str) -> None:
    window = fields.pop("window", 1000)
    learner = Learner(window=window, **fields)
    link = uplink(learner, reply_timeout=0.2)
    with pytest.raises(error, match=text):
        play(link, script)
    assert learner.wire[-1] == last


@pytest.mark.parametrize(("reply", "text"), [
    (Ack(next_seq=500, credit=600, durable_seq=0),
     "the learner acknowledged transitions up to 500, but this game has sent only 100"),
    (Welcome(run_id="r", arch=ARCH, weights=weights(0), weight_period=100, weight_lag=100,
             credit=10), "unexpected welcome message from the learner"),
])
def test_a_broken_learner_stops_the_game(reply: Message, text: str) -> None:
    learner = Learner()
    learner.after[2] = [reply]
    link = uplink(learner)
    with pytest.raises(RuntimeError, match=text):
        play(link, "s s a100 w100")


def test_a_bad_message_is_answered_then_stops_the_game() -> None:
    learner = Learner()
    link = uplink(learner)
    play(link, "s")
    link.channel.inbox.append(ProtocolError("bad_field", "Ack.credit: too big"))  # type: ignore[attr-defined]
    with pytest.raises(RuntimeError, match=r"the learner sent a bad message while the game "
                                           r"waited for a message: \[bad_field\] Ack.credit"):
        link.latest()
    assert learner.wire[-1] == "1:error bad_field"


def test_a_learner_must_go_on_from_a_message_the_game_holds() -> None:
    learner = Learner(fail_at=(3,))
    link = uplink(learner)
    link.open(1e18)
    link.send(batch(0))
    learner.welcome["resume_seq"] = 10  # no held message starts there
    with pytest.raises(RuntimeError, match=r"the learner goes on from transition 10, but this "
                                           r"game can send only \[0, 100\) again"):
        link.send(batch(50))
    assert learner.wire[-1] == "2:hello 100 0"
