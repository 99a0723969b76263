"""protocol.codec and protocol.messages: round trips, and the rejection of every kind of bad message."""

from __future__ import annotations

import pickle
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import (
    MESSAGE_TYPES,
    OUTCOME_CODE,
    OUTCOME_CODES,
    PROTOCOL_VERSION,
    Ack,
    ArchSpec,
    Bye,
    EnvSpec,
    Error,
    GetWeights,
    Hello,
    Message,
    ProtocolError,
    Transitions,
    Weights,
    WeightsMsg,
    Welcome,
    arch_for,
    check_weights,
    decode,
    encode,
    init_params,
)
from protocol.fields import Rule, check_field

REPO = Path(__file__).resolve().parents[1]
PIXELS = EnvSpec("lane_keep", "pixels", (4, 84, 84), (84, 84), "uint8", 5, 4)
RAYS = EnvSpec("lane_keep", "rays", (6,), (6,), "float32", 3, 1)
TINY_ARCH = ArchSpec("dueling_mlp", (6,), 3, (4, 5))


def transitions(env: EnvSpec = RAYS, seq: int = 0, n: int = 5, starts: tuple[int, ...] = (0, 3),
                **overrides: Any) -> Transitions:
    """A consistent batch: episodes start at the indices in `starts`, the step before each ends."""
    rng = np.random.default_rng(seq)
    frame_shape = env.frame_shape

    def frames(count: int) -> np.ndarray:
        if env.obs_dtype == "uint8":
            return rng.integers(0, 256, (count, *frame_shape), dtype=np.uint8)
        return rng.uniform(-1, 1, (count, *frame_shape)).astype(np.float32)  # rays' range

    start = np.zeros(n, bool)
    start[list(starts)] = True
    terminated = np.zeros(n, bool)
    truncated = np.zeros(n, bool)
    for i in starts:
        if i > 0:
            (terminated if i % 2 else truncated)[i - 1] = True
    outcome = np.where(terminated, OUTCOME_CODE[("collision", "wall")],
                       np.where(truncated, OUTCOME_CODE[("timeout", None)], 0)).astype(np.uint8)
    fields: dict[str, Any] = dict(
        game_id="game-0", seq=seq, frames=frames(n),
        actions=rng.integers(0, env.n_actions, n, dtype=np.uint8),
        rewards=rng.standard_normal(n).astype(np.float32),
        terminated=terminated, truncated=truncated, episode_start=start,
        first_frames=frames(len(starts)), branch=rng.integers(0, 3, n, dtype=np.uint8),
        epsilon=rng.uniform(0, 1, n).astype(np.float32), outcome=outcome, blocked_seconds=0.25)
    fields.update(overrides)
    return Transitions(**fields)


def tiny_weights(version: int = 0, arch: ArchSpec = TINY_ARCH) -> Weights:
    return Weights(version, arch.name, init_params(arch, np.random.default_rng(version)))


def samples() -> list[Message]:
    """At least one valid message of every kind (small enough for hypothesis)."""
    return [
        Hello("game-0", 7, "cfg-abc123", "deterministic", PIXELS),
        Hello("g.1_x", 0, "h", "async", RAYS),
        Welcome("run-1", TINY_ARCH, tiny_weights(), 1000, 2000, 5000),
        transitions(RAYS),
        transitions(EnvSpec("t", "pixels", (4, 10, 12), (10, 12), "uint8", 5, 4), seq=40, starts=(2,)),
        Ack(100, 600),
        GetWeights(3000),
        GetWeights(-1),
        WeightsMsg(tiny_weights(3000)),
        Bye("game-0", 123_456, 78),
        Error("mismatch", "config hash differs: expected a, got b", "hello"),
        Error("bad_encoding", "garbage", ""),
    ]


def tree(msg: Message) -> dict[str, Any]:
    return msgpack.unpackb(encode(msg), raw=False)


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def test_samples_cover_every_kind() -> None:
    assert {m.kind for m in samples()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg: Message) -> None:
    back = decode(encode(msg))
    assert type(back) is type(msg) and back == msg
    for name in vars(back):
        value = getattr(back, name)
        if isinstance(value, np.ndarray):
            assert value.dtype == getattr(msg, name).dtype and not value.flags.writeable


def test_round_trip_full_cnn_welcome() -> None:
    arch = arch_for(PIXELS)
    weights = Weights(0, arch.name, init_params(arch, np.random.default_rng(0)))
    msg = Welcome("run-1", arch, weights, 1000, 0, 64)
    back = decode(encode(msg))
    assert back == msg
    assert list(back.weights.params)[:2] == ["conv1.weight", "conv1.bias"]  # order survives the wire


def test_equality_sees_array_contents() -> None:
    a = transitions()
    assert a == transitions()
    assert a != transitions(rewards=a.rewards + np.float32(1))


def array(a: Any, dtype: str) -> dict[str, Any]:
    a = np.asarray(a, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def body(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """A change that sets body[path] (dotted for nested maps) to `value`."""
    def change(t: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node = t["body"]
        for key in parents:
            node = node[key]
        node[last] = value(node[last]) if callable(value) else value
    return change


def drop(path: str) -> Callable[[dict[str, Any]], None]:
    return lambda t: t["body"].pop(path)


HELLO = Hello("game-0", 7, "cfg", "deterministic", PIXELS)
TR = transitions()
N = len(TR.actions)
WELCOME = Welcome("run-1", TINY_ARCH, tiny_weights(), 1000, 0, 5000)
WEIGHTS = WeightsMsg(tiny_weights())
VALID = encode(HELLO)
PER_STEP = ("frames", "actions", "rewards", "terminated", "truncated", "episode_start",
            "first_frames", "branch", "epsilon", "outcome")


def bad(msg: Message, *changes: Callable[[dict[str, Any]], None]) -> Callable[[], bytes]:
    """Bytes of `msg` with the changes applied to its wire tree, made when the test runs."""
    def make() -> bytes:
        t = tree(msg)
        for change in changes:
            change(t)
        return pack(t)
    return make


def envelope(**fields: Any) -> Callable[[], bytes]:
    return lambda: pack(fields)


def zero_length(t: dict[str, Any]) -> None:
    for name in PER_STEP:
        a = getattr(TR, name)
        t["body"][name] = array(np.zeros((0, *a.shape[1:])), a.dtype.str)


def flags(*bits: int) -> dict[str, Any]:
    return array(bits, "|b1")


V = PROTOCOL_VERSION  # every version below derives from it
BAD: list[tuple[str, Callable[[], bytes], str, str]] = [
    # (case, bytes, code, text the message must contain)
    ("empty", lambda: b"", "bad_encoding", "msgpack"),
    ("reserved byte", lambda: b"\xc1", "bad_encoding", "msgpack"),
    ("random bytes", lambda: np.random.default_rng(1).bytes(64), "bad_encoding", ""),
    ("truncated", lambda: VALID[:-3], "bad_encoding", "msgpack"),
    ("trailing bytes", lambda: VALID + b"\x00", "bad_encoding", "msgpack"),
    ("ext type", envelope(v=PROTOCOL_VERSION, kind="ack", body=msgpack.ExtType(5, b"x")), "bad_encoding", "ext"),
    ("timestamp ext", envelope(v=PROTOCOL_VERSION, kind="ack", body={"next_seq": msgpack.Timestamp(1, 0), "credit": 1}),
     "bad_encoding", "timestamp"),
    ("envelope is a list", lambda: pack([V, "hello", {}]), "bad_encoding", "expected a map"),
    ("envelope lacks v", envelope(kind="ack", body={}), "bad_encoding", "'v'"),
    ("extra top-level key", bad(HELLO, lambda t: t.update(extra=1)), "bad_encoding", "'extra'"),
    ("body is a list", envelope(v=PROTOCOL_VERSION, kind="ack", body=[1, 2]), "bad_encoding", "body"),
    ("the next version", bad(HELLO, lambda t: t.update(v=V + 1)), "bad_version", f"got {V + 1}"),
    ("the previous version", bad(HELLO, lambda t: t.update(v=V - 1)), "bad_version", f"got {V - 1}"),
    ("version as str", bad(HELLO, lambda t: t.update(v=str(V))), "bad_version", f"'{V}'"),
    ("version as bool", bad(HELLO, lambda t: t.update(v=True)), "bad_version", "True"),
    ("unknown kind", bad(HELLO, lambda t: t.update(kind="hullo")), "unknown_kind", "'hullo'"),
    ("kind not a str", bad(HELLO, lambda t: t.update(kind=3)), "unknown_kind", "3"),
    ("missing field", bad(HELLO, drop("seed")), "bad_field", "missing field(s) ['seed']"),
    ("unknown field", bad(HELLO, body("colour", "red")), "bad_field", "'colour'"),
    ("int as str", bad(HELLO, body("seed", "7")), "bad_field", "Hello.seed: expected int, got str"),
    ("bool is not an int", bad(HELLO, body("seed", True)), "bad_field", "Hello.seed: expected int, got bool"),
    ("float is not an int", bad(HELLO, body("seed", 7.0)), "bad_field", "got float"),
    ("negative int", bad(Ack(1, 2), body("next_seq", -1)), "bad_field", "Ack.next_seq"),
    ("bad choice", bad(HELLO, body("mode", "fast")), "bad_field", "Hello.mode"),
    ("bad game id", bad(HELLO, body("game_id", "")), "bad_field", "Hello.game_id"),
    ("nested missing", bad(HELLO, lambda t: t["body"]["env"].pop("stack")), "bad_field", "Hello.env"),
    ("nested not a map", bad(HELLO, body("env", 5)), "bad_field", "Hello.env: expected a map"),
    ("shape not a list", bad(HELLO, body("env.obs_shape", 4)), "bad_field", "obs_shape"),
    ("shape of bools", bad(HELLO, body("env.frame_shape", [True, 84])), "bad_field",
     "Hello.env: EnvSpec.frame_shape[0]"),
    ("inconsistent env", bad(HELLO, body("env.obs_shape", [3, 84, 84])), "bad_field", "EnvSpec"),
    ("array not a map", bad(TR, body("actions", [1, 2])), "bad_field", "Transitions.actions"),
    ("array lacks a key", bad(TR, lambda t: t["body"]["actions"].pop("shape")), "bad_field", "array map"),
    ("wrong dtype", bad(TR, body("actions", array(np.zeros(N), "<f4"))), "bad_field",
     "Transitions.actions: expected dtype uint8"),
    ("dtype not on the wire", bad(TR, body("rewards", array(np.zeros(N), "<f8"))), "bad_field", "<f8"),
    ("big-endian", bad(TR, body("rewards", array(np.zeros(N), ">f4"))), "bad_field", ">f4"),
    ("data length", bad(TR, body("rewards.data", lambda d: d[:-1])), "bad_field", f"expected {4 * N} bytes"),
    ("negative shape", bad(TR, body("rewards.shape", [-N])), "bad_field", "non-negative"),
    ("wrong ndim", bad(TR, body("actions.shape", [N, 1])), "bad_field", "1 dimension"),
    ("bool byte 2", bad(TR, body("terminated.data", b"\x02" + bytes(N - 1))), "bad_field", "0 or 1"),
    ("nan reward", bad(TR, body("rewards", array([np.nan] + [0] * (N - 1), "<f4"))), "bad_field",
     "non-finite"),
    ("inf frame", bad(TR, body("frames.data", lambda d: np.float32(np.inf).tobytes() + d[4:])),
     "bad_field", "Transitions.frames: non-finite"),
    ("epsilon above 1", bad(TR, body("epsilon", array([1.5] * N, "<f4"))), "bad_field",
     "Transitions.epsilon: expected values <= 1"),
    ("branch 3", bad(TR, body("branch", array([3] * N, "|u1"))), "bad_field", "Transitions.branch"),
    ("short array", bad(TR, body("rewards", array([0] * (N - 1), "<f4"))), "bad_field",
     f"Transitions.rewards: expected length {N}"),
    ("empty batch", bad(TR, zero_length), "bad_field", "at least one"),
    ("first_frames count", bad(TR, body("episode_start", flags(1, 0, 0, 1, 1))), "bad_field", "first_frames"),
    ("first_frames dtype", bad(TR, body("first_frames", array(np.zeros((2, 6)), "|u1"))), "bad_field",
     "first_frames"),
    ("terminated and truncated", bad(TR, body("terminated", flags(0, 0, 1, 0, 0)),
                                     body("truncated", flags(0, 0, 1, 0, 0))),
     "bad_field", "both terminated and truncated"),
    ("start without an end", bad(TR, body("terminated", flags(0, 0, 0, 0, 0)),
                                 body("outcome", array([0] * N, "|u1"))), "bad_field",
     "Transitions.episode_start"),
    ("outcome while running", bad(TR, body("outcome", array([1, 0, 3, 0, 0], "|u1"))), "bad_field",
     "Transitions.outcome: transition 0"),
    ("no outcome at the end", bad(TR, body("outcome", array([0] * N, "|u1"))), "bad_field",
     "Transitions.outcome: transition 2"),
    ("timeout that terminates", bad(TR, body("outcome", array([0, 0, 4, 0, 0], "|u1"))), "bad_field",
     "Transitions.outcome"),
    ("unknown outcome", bad(TR, body("outcome", array([0, 0, 9, 0, 0], "|u1"))), "bad_field",
     "Transitions.outcome: expected values <= 4"),
    ("seq 0 must start", bad(transitions(starts=(3,), seq=5), body("seq", 0)), "bad_field", "episode_start"),
    ("float32 params only", bad(WEIGHTS, body("weights.params", lambda p: [
        [p[0][0], array(np.zeros((4, 6)), "<i8")], *p[1:]])), "bad_field", "float32"),
    ("params not pairs", bad(WEIGHTS, body("weights.params", {"a": 1})), "bad_field", "pairs"),
    ("duplicate param", bad(WEIGHTS, body("weights.params", lambda p: p + p[:1])), "bad_field", "duplicate"),
    ("weights vs arch", bad(WELCOME, body("weights.params", lambda p: p[:-1])), "mismatch", "advantage.bias"),
    ("bad arch", bad(WELCOME, body("arch.name", "resnet")), "bad_field", "ArchSpec.name"),
    ("lag not a multiple of K", bad(WELCOME, body("weight_lag", 10)), "bad_field", "Welcome.weight_lag"),
    ("credit below next_seq", bad(Ack(5, 10), body("credit", 4)), "bad_field", "Ack.credit"),
    ("version below -1", bad(GetWeights(0), body("version", -2)), "bad_field", "GetWeights.version"),
    ("unknown error code", bad(Error("internal", "x", ""), body("code", "oops")), "bad_field", "Error.code"),
    ("error about an unknown kind", bad(Error("internal", "x", ""), body("in_reply_to", "zz")),
     "bad_field", "Error.in_reply_to"),
]


@pytest.mark.parametrize("case, make, code, text", BAD, ids=[case for case, *_ in BAD])
def test_rejects(case: str, make: Callable[[], bytes], code: str, text: str) -> None:
    with pytest.raises(ProtocolError) as info:
        decode(make())
    assert info.value.code == code, info.value
    assert text in info.value.message


def test_too_large_is_rejected_before_unpacking() -> None:
    with pytest.raises(ProtocolError) as info:
        decode(b"\xc1" * 100, max_bytes=99)  # garbage, so only a size check can say too_large
    assert info.value.code == "too_large" and "100 bytes" in info.value.message
    assert decode(VALID, max_bytes=len(VALID)) == HELLO


def test_protocol_error_survives_pickling() -> None:
    exc = pickle.loads(pickle.dumps(ProtocolError("mismatch", "config differs", "hello")))
    assert (exc.code, exc.message, exc.in_reply_to) == ("mismatch", "config differs", "hello")


def test_rejects_non_bytes() -> None:
    with pytest.raises(ProtocolError, match="bad_encoding"):
        decode("hello")  # type: ignore[arg-type]


def test_error_reply_names_the_offending_kind() -> None:
    with pytest.raises(ProtocolError) as info:
        decode(bad(HELLO, body("seed", -1))())
    reply = Error.about(info.value)
    assert reply == Error("bad_field", info.value.message, "hello")
    assert decode(encode(reply)) == reply


def test_construction_is_checked_too() -> None:
    with pytest.raises(ProtocolError, match=r"Hello\.seed: expected int, got bool"):
        Hello("game-0", True, "cfg", "async", RAYS)  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="Transitions.rewards"):
        transitions(rewards=np.zeros(5, np.float64))


def test_int_is_a_fine_float_but_bool_is_not() -> None:
    check_field("x", "float", float, Rule(), 3)
    check_field("x", "float", float, Rule(), 2.5)
    for bad in (True, float("nan"), "1"):
        with pytest.raises(ProtocolError):
            check_field("x", "float", float, Rule(), bad)


def test_transitions_check_against_spec() -> None:
    batch = transitions(RAYS, seq=10, starts=(1,))
    batch.check(RAYS, next_seq=10)
    cases = [
        (EnvSpec("t", "rays", (7,), (7,), "float32", 3, 1), 10, "mismatch", "frames"),
        (EnvSpec("t", "pixels", (1, 6, 1), (6, 1), "uint8", 3, 1), 10, "mismatch", "uint8"),
        (EnvSpec("t", "rays", (6,), (6,), "float32", 1, 1), 10, "mismatch", "n_actions"),
        (RAYS, 11, "out_of_order", "expected 11, got 10"),
    ]
    for spec, next_seq, code, text in cases:
        with pytest.raises(ProtocolError) as info:
            batch.check(spec, next_seq)
        assert info.value.code == code and text in info.value.message
        assert info.value.in_reply_to == "transitions"


def test_outcome_codes_cover_the_env_outcomes_both_ways() -> None:
    assert OUTCOME_CODE[(None, None)] == 0
    assert {OUTCOME_CODE[ended] for ended in OUTCOME_CODES.values()} == set(OUTCOME_CODES) == {1, 2, 3, 4}
    assert {name for name, _ in OUTCOME_CODES.values()} == {"goal", "collision", "timeout"}


def test_check_weights() -> None:
    w = tiny_weights()
    check_weights(w, TINY_ARCH)
    reordered = Weights(0, w.arch_name, dict(reversed(list(w.params.items()))))
    other = ArchSpec("dueling_mlp", (6,), 4, (4, 5))
    for weights, arch, text in [(reordered, TINY_ARCH, "#0"), (w, other, "advantage.weight"),
                                (w, arch_for(PIXELS), "arch_name")]:
        with pytest.raises(ProtocolError) as info:
            check_weights(weights, arch)
        assert info.value.code == "mismatch" and text in info.value.message


ENCODED = [encode(m) for m in samples()]
wire_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=10)


def paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    found = [prefix]
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else []
    for key, child in items:
        found += paths(child, (*prefix, key))
    return found


def decode_only_fails_with_protocol_error(data: bytes) -> None:
    try:
        assert isinstance(decode(data), Message)
    except ProtocolError as exc:
        assert exc.code and exc.message


FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.binary(max_size=200))
def test_fuzz_random_bytes(data: bytes) -> None:
    decode_only_fails_with_protocol_error(data)


@FUZZ
@given(st.sampled_from(ENCODED), st.data())
def test_fuzz_mutated_bytes(valid: bytes, data: st.DataObject) -> None:
    raw = bytearray(valid)
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(raw) - 1))
        action = data.draw(st.sampled_from(["flip", "cut", "insert", "truncate"]))
        if action == "flip":
            raw[at] = data.draw(st.integers(0, 255))
        elif action == "cut":
            del raw[at]
        elif action == "insert":
            raw.insert(at, data.draw(st.integers(0, 255)))
        else:
            del raw[at:]
        if not raw:
            break
    decode_only_fails_with_protocol_error(bytes(raw))


@FUZZ
@given(st.sampled_from(ENCODED), st.data())
def test_fuzz_mutated_trees(valid: bytes, data: st.DataObject) -> None:
    t = msgpack.unpackb(valid, raw=False)
    path = data.draw(st.sampled_from(paths(t)[1:]))
    node = t
    for key in path[:-1]:
        node = node[key]
    if data.draw(st.booleans()) and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = data.draw(wire_values)
    decode_only_fails_with_protocol_error(pack(t))


def test_import_pulls_in_neither_torch_nor_pygame() -> None:
    code = "import sys, protocol; print(sorted(m for m in ('torch', 'pygame') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------- bounded decoding
def _amplifiers() -> dict[str, bytes]:
    n = 60 * 2**20
    return {
        # issue 17's: one array32 of 60M empty maps (5 GB once built)
        "one array of empty maps": b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n,
        # the same bytes as fixarrays of 15 empty maps each, so no single header is large
        "many small arrays": b"\xdd" + (n // 16).to_bytes(4, "big") + (b"\x9f" + b"\x80" * 15) * (n // 16),
        # one-byte strings (a str object is ~50 bytes) in a map: the other costly small object
        "a map of tiny strings": b"\xdf" + (n // 4).to_bytes(4, "big") + b"\xa1a\xa1b" * (n // 4),
    }


@pytest.mark.parametrize("name", list(_amplifiers()))
def test_decoding_builds_no_more_objects_than_the_budget(name: str) -> None:
    import tracemalloc

    from protocol.codec import MAX_OBJECTS

    data = _amplifiers()[name]
    assert len(data) // 16 > MAX_OBJECTS  # the cap, not the per-byte share, binds here
    tracemalloc.start()
    try:
        with pytest.raises(ProtocolError, match=f"more than {MAX_OBJECTS}") as caught:
            decode(data, max_bytes=len(data))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert caught.value.code == "bad_encoding"
    assert peak < 1_000_000, f"{peak:,} bytes allocated to refuse a {len(data):,}-byte message"


@pytest.mark.parametrize("item, size", [(b"\x80", 1), (b"\xa2ab", 3), (b"\xcb" + bytes(8), 9)],
                         ids=["empty maps", "two-char strings", "floats"])
@pytest.mark.parametrize("padding", [0, 200_000, 2_000_000])
def test_what_a_message_decodes_into_is_a_small_multiple_of_its_bytes(item: bytes, size: int,
                                                                       padding: int) -> None:
    import tracemalloc

    from protocol.codec import object_budget, scan

    # As many costly small objects as the budget allows, the rest of the bytes in one bin: the
    # worst memory per byte that any accepted message can reach.
    def message(count: int) -> bytes:
        return (b"\x92\xdd" + count.to_bytes(4, "big") + item * count
                + b"\xc6" + padding.to_bytes(4, "big") + bytes(padding))

    def fits(count: int) -> bool:  # the budget grows with the size, which grows with the count
        return count + 3 <= object_budget(10 + count * size + 1 + padding)

    low, high = 0, 70_000  # the largest count that fits, by bisection
    while low < high:
        middle = (low + high + 1) // 2
        low, high = (middle, high) if fits(middle) else (low, middle - 1)
    data = message(low)
    assert scan(data) == object_budget(len(data))  # all it may hold
    with pytest.raises(ProtocolError, match="more than"):
        decode(message(low + 1))
    tracemalloc.start()
    try:
        with pytest.raises(ProtocolError, match="envelope"):
            decode(data)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * len(data) + 200_000, f"{peak:,} bytes from a {len(data):,}-byte message"


def test_nesting_deeper_than_the_limit_is_refused() -> None:
    from protocol.codec import MAX_DEPTH, scan

    assert scan(b"\x91" * MAX_DEPTH + b"\xc0") == MAX_DEPTH + 1
    with pytest.raises(ProtocolError, match=f"deeper than {MAX_DEPTH}"):
        decode(b"\x91" * (MAX_DEPTH + 1) + b"\xc0")


@pytest.mark.parametrize("data, match", [(b"\x92\x01", "ends inside"), (b"\xc6\x00\x00\x00\x09ab", "ends inside"),
                                         (b"\xc1", "reserved"), (b"\xd6\xff" + bytes(4), "ext")])
def test_the_scan_refuses_what_the_unpacker_would(data: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match) as caught:
        decode(data)
    assert caught.value.code == "bad_encoding"


def test_the_scan_counts_every_object_of_real_messages() -> None:
    from protocol.codec import scan

    def count(node: Any) -> int:
        if isinstance(node, dict):
            return 1 + sum(count(k) + count(v) for k, v in node.items())
        if isinstance(node, list):
            return 1 + sum(count(v) for v in node)
        return 1

    for msg in (transitions(PIXELS), Ack(next_seq=3, credit=9, durable_seq=3),
                WeightsMsg(weights=Weights(version=1, arch_name=arch_for(PIXELS).name,
                                           params=init_params(arch_for(PIXELS),
                                                              np.random.default_rng(0))))):
        data = encode(msg)
        assert scan(data) == count(msgpack.unpackb(data, raw=False))


# --------------------------------------------------------------------------- values in range
def test_rewards_outside_the_documented_bound_are_refused_at_the_wire() -> None:
    from protocol.messages import REWARD_BOUND

    transitions(rewards=np.full(5, REWARD_BOUND, np.float32))  # the bound itself is fine
    for bad in (1e30, -1e30, REWARD_BOUND * 1.01):
        with pytest.raises(ProtocolError, match="Transitions.rewards") as caught:
            transitions(rewards=np.full(5, bad, np.float32))
        assert caught.value.code == "bad_field"
    good = transitions()
    wire = msgpack.unpackb(encode(good), raw=False)
    rewards = wire["body"]["rewards"]
    rewards["data"] = np.full(5, 1e30, np.float32).tobytes()
    with pytest.raises(ProtocolError, match="Transitions.rewards"):
        decode(msgpack.packb(wire, use_bin_type=True))


@pytest.mark.parametrize("name, value", [("frames", 3e38), ("frames", -1.5), ("first_frames", 2.0)])
def test_rays_outside_their_range_are_refused_by_the_session(name: str, value: float) -> None:
    batch = transitions()
    batch.check(RAYS, 0)  # in range: accepted
    values = getattr(batch, name).copy()
    values.flat[3] = value
    bad = transitions(**{name: values})  # a well-formed message ...
    with pytest.raises(ProtocolError, match=f"Transitions.{name}: ray observations") as caught:
        bad.check(RAYS, 0)  # ... that the rays session refuses
    assert caught.value.code == "bad_field"
