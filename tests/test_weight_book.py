"""The learner's weight book (learner/weights.py): the version rule, requests, snapshots,
pruning and the degraded fallback, table by table and without a socket."""

from __future__ import annotations

import numpy as np
import pytest

from learner.sessions import Stream
from learner.weights import WeightBook, reached
from protocol.messages import ProtocolError, Weights
from protocol.schedule import LATEST, WeightSchedule

ARCH = "dueling_mlp"


class Net:
    """Stands in for the backend: its parameters carry a number, so a test can tell which
    weights were sent; ``calls`` counts how often they were read."""

    def __init__(self) -> None:
        self.value, self.calls = 0.0, 0

    def params(self) -> dict[str, np.ndarray]:
        self.calls += 1
        return {"w": np.array([self.value], np.float32)}


def book(period: int = 100, lag: int = 100, versions: tuple[int, ...] = (0,)) -> WeightBook:
    """A book with a snapshot of each of ``versions``, its parameters the version itself."""
    return WeightBook(WeightSchedule(period, lag), ARCH, {
        v: Weights(version=v, arch_name=ARCH, params={"w": np.array([v], np.float32)})
        for v in versions})


def sent(sends: list[tuple[bytes, Weights]]) -> list[tuple[bytes, int, float]]:
    """(routing id, version, the number the weights carry) of each send."""
    return [(identity, w.version, float(w.params["w"][0])) for identity, w in sends]


@pytest.mark.parametrize(("lockstep", "positions", "want"), [
    (False, [("active", 30), ("active", 70)], 500),  # not lockstep: all frames processed
    (True, [("active", 30), ("active", 70)], 30),  # the least active position
    (True, [("active", 30), ("finished", 10)], 30),  # a finished game no longer holds it back
    (True, [("dropped", 40), ("finished", 60)], 60),  # none active: the greatest
    (True, [], 0),
])
def test_the_version_rule(lockstep: bool, positions: list[tuple[str, int]], want: int) -> None:
    streams = [Stream(next_seq=seq, status=status) for status, seq in positions]
    assert reached(500, streams, lockstep) == want


@pytest.mark.parametrize(("version", "sent_", "at", "code", "text"), [
    (50, 500, 0, "bad_field", "GetWeights.version: expected a multiple of weight_period 100 "
                             "or -1, got 50"),
    (300, 200, 0, "out_of_order", "GetWeights.version 300 is past the 200 transitions this "
                                  "game has sent"),
    (100, 500, 300, "bad_field", "GetWeights.version 100 is too old; the oldest kept is 0"),
])
def test_refused_requests_say_why_and_are_not_kept(version: int, sent_: int, at: int,
                                                   code: str, text: str) -> None:
    b = book()
    with pytest.raises(ProtocolError) as refused:
        b.request(b"g", version, sent_, 500, at, Net().params)
    assert (refused.value.code, refused.value.message) == (code, text)
    assert b.pending == []


def test_the_latest_weights_are_the_current_ones_at_once() -> None:
    net = Net()
    net.value = 7.0
    b = book()
    assert sent(b.request(b"g", LATEST, 0, 123, 0, net.params)) == [(b"g", 123, 7.0)]
    assert b.pending == []


def test_a_request_waits_for_its_snapshot_which_serves_it() -> None:
    net, b = Net(), book()
    assert b.request(b"g", 200, 250, 250, 100, net.params) == []
    assert b.pending == [(b"g", 200)] and b.asked(b"g") and not b.asked(b"h")
    net.value = 2.0
    assert b.snapshot(150, net.params) == []  # not a multiple of K: no snapshot
    assert sent(b.snapshot(200, net.params)) == [(b"g", 200, 2.0)]
    assert b.pending == [] and sorted(b.snapshots) == [0, 200]
    assert sent(b.request(b"h", 200, 300, 300, 300, net.params)) == [(b"h", 200, 2.0)]


def test_a_snapshot_is_taken_once() -> None:
    net, b = Net(), book(versions=(0, 100))
    assert b.snapshot(100, net.params) == [] and net.calls == 0
    assert b.snapshot(0, net.params) == [] and net.calls == 0  # version 0 is the initial one


@pytest.mark.parametrize(("period", "lag", "taken", "kept"), [
    (100, 100, [100, 200, 300, 400], [0, 200, 300, 400]),  # keep >= newest - lag - K
    (100, 0, [100, 200, 300], [0, 200, 300]),
    (100, 300, [100, 200, 300, 400, 500, 600], [0, 200, 300, 400, 500, 600]),
    (50, 100, [50, 100, 150, 200, 250], [0, 100, 150, 200, 250]),
])
def test_pruning_keeps_what_can_still_be_asked_for(period: int, lag: int, taken: list[int],
                                                   kept: list[int]) -> None:
    net, b = Net(), book(period, lag)
    for version in taken:
        b.snapshot(version, net.params)
    assert sorted(b.snapshots) == kept


@pytest.mark.parametrize(("versions", "asked", "at", "want"), [
    ((0, 300), 200, 250, [(b"g", 200, 300.0)]),  # reached: the nearest newer snapshot's weights
    ((0,), 200, 250, [(b"g", 200, 9.0)]),  # none newer: the current weights, as version 200
    ((0, 300), 400, 250, []),  # not reached yet: still pending
])
def test_degraded_requests_are_served_from_what_there_is(
        versions: tuple[int, ...], asked: int, at: int,
        want: list[tuple[bytes, int, float]]) -> None:
    net, b = Net(), book(versions=versions)
    net.value = 9.0
    assert b.request(b"g", asked, 1000, 1000, 100, net.params) == []  # lockstep: it waits
    assert sent(b.degrade(at, net.params)) == want
    assert b.degraded and b.pending == ([] if want else [(b"g", asked)])


def test_degraded_an_old_version_is_served_not_refused() -> None:
    net, b = Net(), book(versions=(0, 300))
    b.degraded = True
    assert sent(b.request(b"g", 100, 500, 500, 400, net.params)) == [(b"g", 100, 300.0)]


def test_forgetting_a_session_drops_only_its_requests() -> None:
    b = book()
    b.pending = [(b"g", 100), (b"h", 100), (b"g", 200)]
    b.forget(b"g")
    assert b.pending == [(b"h", 100)]


@pytest.mark.parametrize(("held", "frames", "want"), [(0, 0, 0.0), (0, 500, 0.0), (300, 500, 5.0)])
def test_the_welcome_carries_the_initial_weights_only_for_a_game_from_zero(
        held: int, frames: int, want: float) -> None:
    net, b = Net(), book()
    net.value = 5.0
    weights = b.welcome(held, frames, net.params)
    assert (weights.version, float(weights.params["w"][0])) == ((0, want) if held == 0
                                                                else (frames, want))


def test_latest_replies_are_bounded_by_the_transitions_a_session_sent() -> None:
    """A flood of GetWeights(-1) while training goes on (a new version each time) gets at most
    2 + sent // K replies, each the network's size; a game asking once per K frames gets all."""
    net, b = Net(), book(period=100)
    flood = [b.request(b"f", LATEST, 0, frames, 0, net.params) for frames in range(1, 50)]
    assert sum(len(s) for s in flood) == 2
    game = [b.request(b"g", LATEST, sent_, sent_ + 1, 0, net.params)
            for sent_ in range(0, 1000, 100)]  # asked at each K, sent just before it
    assert [len(s) for s in game] == [1] * 10
    b.forget(b"f")  # a new session starts afresh
    assert len(b.request(b"f", LATEST, 0, 99, 0, net.params)) == 1
