"""A protocol that grows additively (PROTOCOL.md section 10): an optional field carries the
revision that added it and a default; a peer of the previous revision, which never sends it, is
understood byte for byte as before, and the version does not change."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import msgpack
import numpy as np
import pytest

import protocol.codec as codec
from protocol.codec import PROTOCOL_REVISION, decode, encode, on_wire, wire_structs
from protocol.fields import PROTOCOL_VERSION, ProtocolError, optional, rule
from protocol.messages import Ack, Message, Transitions
from protocol.vectors import valid_messages

NEXT = (PROTOCOL_VERSION, PROTOCOL_REVISION + 1)  # the revision a new optional field would get


@dataclass(frozen=True, eq=False)
class AckWithRate(Message):
    """Ack as it would be with one optional field more: the next revision's."""

    kind: ClassVar[str] = "ack"
    next_seq: int = rule(min=0)
    credit: int = rule(min=0)
    durable_seq: int = rule(default=0, min=0)
    rate: float = rule(default=0.0, since=NEXT, min=0.0)  # [transitions/s], say


@pytest.fixture
def next_revision(monkeypatch: pytest.MonkeyPatch) -> None:
    """The codec of the next revision: "ack" is AckWithRate."""
    monkeypatch.setitem(codec.MESSAGE_TYPES, "ack", AckWithRate)


def test_the_fields_of_version_2_are_required_and_the_revision_is_the_newest_optional() -> None:
    # Every field that version 2 began with is on the wire: a body without one is refused
    # (invalid.json's "a missing field" leaves out Ack.durable_seq). Optional ones came later.
    required = {"Hello": {"next_seq", "held_from"}, "Welcome": {"resume_seq"},
                "Ack": {"durable_seq"}}
    for cls in wire_structs():
        assert not required.get(cls.__name__, set()) & set(optional(cls)), cls.__name__
    revisions = [r.since[1] for cls in wire_structs() for *_, r in codec.schema(cls) if r.since]
    assert PROTOCOL_REVISION == max(revisions, default=0)


def test_a_peer_of_the_previous_revision_is_understood(monkeypatch: pytest.MonkeyPatch) -> None:
    old = encode(Ack(next_seq=3, credit=2003, durable_seq=0))  # today's peer, no rate
    monkeypatch.setitem(codec.MESSAGE_TYPES, "ack", AckWithRate)  # the next revision's codec
    got = decode(old)
    assert type(got) is AckWithRate and (got.next_seq, got.rate) == (3, 0.0)
    # At its default the new field stays off the wire: the bytes are today's, so today's golden
    # vectors hold for the next revision too.
    assert encode(AckWithRate(next_seq=3, credit=2003)) == old
    assert on_wire(AckWithRate(next_seq=3, credit=2003)) == ["next_seq", "credit", "durable_seq"]
    newer = encode(AckWithRate(next_seq=3, credit=2003, rate=12.5))
    assert msgpack.unpackb(newer)["v"] == PROTOCOL_VERSION  # no new version
    assert decode(newer).rate == 12.5


def test_only_optional_fields_may_be_missing(next_revision: None) -> None:
    body = {"next_seq": 3, "credit": 5}  # durable_seq is version 2's own: required
    frame = msgpack.packb({"v": PROTOCOL_VERSION, "kind": "ack", "body": body})
    with pytest.raises(ProtocolError, match=r"missing field\(s\) \['durable_seq'\]") as caught:
        decode(frame)
    assert caught.value.code == "bad_field"
    with pytest.raises(ProtocolError, match="AckWithRate.rate"):  # present, it is checked
        decode(msgpack.packb({"v": PROTOCOL_VERSION, "kind": "ack",
                              "body": {**body, "durable_seq": 0, "rate": -1.0}}))


def test_a_peer_of_the_previous_revision_names_a_field_it_does_not_know() -> None:
    # Without the fixture: the codec of today receives the next revision's field.
    frame = msgpack.packb({"v": PROTOCOL_VERSION, "kind": "ack",
                           "body": {"next_seq": 3, "credit": 5, "durable_seq": 0, "rate": 1.0}})
    with pytest.raises(ProtocolError, match="unknown field.*'rate'") as caught:
        decode(frame)
    assert caught.value.code == "bad_field"


@pytest.mark.parametrize("since, default, why", [
    (NEXT, rule, "needs an int, float or str default"),
    (NEXT, np.zeros(2), "needs an int, float or str default"),
    ((PROTOCOL_VERSION + 1, 1), 0, "since must be"),
    ((PROTOCOL_VERSION, 0), 0, "since must be"),
    ([PROTOCOL_VERSION, 1], 0, "since must be"),
])
def test_an_optional_field_says_when_it_came_and_what_it_defaults_to(since, default, why) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(TypeError, match=why):
        rule(since=since) if default is rule else rule(default=default, since=since)


def test_the_golden_messages_put_every_required_field_on_the_wire() -> None:
    for msg in valid_messages():
        required = [name for name, *_ in codec.schema(type(msg)) if name not in optional(type(msg))]
        assert [name for name in on_wire(msg) if name in required] == required, type(msg).kind


def test_the_derived_lists_of_transitions() -> None:
    # What they must hold, not a copy of them: a field added to Transitions joins them.
    schema = codec.schema(Transitions)
    arrays = [name for name, kind, *_ in schema if kind == "array"]
    assert Transitions.per_transition() == tuple(a for a in arrays if a != "first_frames")
    assert {"frames", "actions", "rewards", "terminated", "truncated", "episode_start",
            "branch", "epsilon", "outcome"} <= set(Transitions.per_transition())
    assert "blocked_seconds" in Transitions.reports()
    assert not {"game_id", "seq", *arrays} & set(Transitions.reports())
