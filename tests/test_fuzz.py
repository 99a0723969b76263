"""Fuzzing both ends of the protocol with hypothesis (PROTOCOL.md sections 3, 4, 8 and 9).

Learner (`test_learner_survives_fuzzing_and_keeps_training_a_good_game`). A real LearnerServer
(numpy-dqn, rays, async mode, four places) runs in a thread on loopback. Before the fuzzing, a
fuzzing session says Hello and sends 30 valid transitions, and a game says Hello and then nothing
ever again (a fifth socket connects and never says anything at all). Four DEALER sockets (that
session, two named sockets that never complete a Hello, one with no routing id) then send at
least 10,000 messages that hypothesis generates: random bytes,
msgpack junk, truncated and bit-flipped valid messages, envelope and field mutations (wrong
version, unknown kind, missing or extra keys, wrong types), transitions with wrong shapes, dtypes,
NaN or infinite numbers, out-of-range actions, branches and epsilons, inconsistent episode flags,
repeated and out-of-order seqs, Hellos with a wrong hash, mode or EnvSpec, GetWeights with bad
versions, Byes with wrong counts, learner-to-game kinds, multi-part frames and a few messages over
the size limit. Each message is checked against a prediction (the reference decoder's code, or
what the session's state makes of it): every reply must be that Error, in order, and none may be
anything else; a message the learner could rightly accept (a valid Hello, the next batch in line)
is never sent. A well-behaved GameClient joins a quarter of the way in and plays 1,500 frames
amid the fuzzing; it must finish. Then the learner must finish normally, having trained, with one
Error sent per bad message, and its replay must hold exactly the valid transitions (the good
game's and the session's 30, compared one by one with what was sent), all finite and in range,
with no shard for a socket that never completed a Hello.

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

Both runs are reproducible (hypothesis derandomized, no example database, generation only: no
shrinking against a live peer) and bounded in count and wall-clock time. Known bugs are strict
xfails at the end of this file, each naming the fix.
"""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any, Callable

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from experiment.config import config_hash, quick_profile, save_config, with_overrides
from experiment.run import free_endpoint
from game.client import GameClient, env_spec
from game.config import ActingConfig
from game.policy import EpsilonSchedule
from learner.backends import make_backend
from learner.server import LearnerServer
from protocol.codec import decode, encode
from protocol.fields import PROTOCOL_VERSION, ProtocolError
from protocol.messages import (
    MESSAGE_TYPES, Ack, Bye, Error, GetWeights, Hello, Message, Transitions, Weights, WeightsMsg,
    Welcome, arch_for,
)
from protocol.models import ArchSpec, init_params
from protocol.transport import LearnerChannel, PeerTimeout, RemoteError

ROOT = Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------------------- the learner run
K = 100  # [frames] weight period (and lag) of the learner run
MAX_BYTES = 64 * 1024  # [bytes] the learner's message size limit: small, so oversize is cheap
GOOD_FRAMES = 1_500  # [frames] the well-behaved game's budget
LEARNER_MESSAGES = 10_000  # generated messages sent to the learner, at least
PER_EXAMPLE = 24  # messages per hypothesis example (hypothesis caps the data of one example)
MAX_OVERSIZE = 20  # messages over the size limit (each ~100 KB): "a few"
# [s] only a guard against a hang: the message counts end each loop, however slow the machine
FUZZ_BUDGET_S = 600.0
SESSION, SILENT, GOOD = "fz-session", "fz-silent", "good"
SESSION_FRAMES = 30  # [frames] valid transitions the fuzzing session sends before fuzzing
SESSION_OPEN = True  # they end inside an episode

CONFIG = with_overrides(quick_profile(), **{
    "acting.mode": "async", "acting.weight_period": K, "acting.weight_lag": K,
    "acting.send_batch": 50, "total_frames": GOOD_FRAMES, "eval.final_episodes": 0,
    "learner.games": 4, "learner.learning_starts": 100, "learner.replay_capacity": 4 * 2_048,
    "learner.credit_window": 400, "learner.idle_timeout": 8.0, "learner.join_timeout": 10.0,
    "learner.max_message_bytes": MAX_BYTES, "learner.dqn.hidden": (32, 32)})
SPEC = env_spec(CONFIG.env)
ARCH = arch_for(SPEC, hidden=CONFIG.learner.dqn.hidden)
HASH = config_hash(CONFIG)
MODE = CONFIG.acting.mode
OUTCOME_REWARD = {0: -1.0, 1: 200.0, 2: -900.0, 3: -900.0, 4: -1.0}  # the game's rewards

SETTINGS = settings(deadline=None, database=None, derandomize=True, phases=[Phase.generate],
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much,
                                           HealthCheck.large_base_example])


class SetupError(RuntimeError):
    """A test could not set up what it checks (not a finding: never an expected failure)."""


def require(condition: object, what: str) -> None:
    if not condition:
        raise SetupError(what)


def pack(tree: object) -> bytes:
    return msgpack.packb(tree, use_bin_type=True)


def unpack(data: bytes) -> Any:
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


def wire_array(a: np.ndarray) -> dict[str, Any]:
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def from_wire(obj: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(obj["data"], np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()


def batch(game_id: str, seq: int, n: int, rng: np.random.Generator, open_before: bool,
          ends: tuple[tuple[int, int], ...] | list[tuple[int, int]] = ()) -> Transitions:
    """n valid transitions; ``ends``: (index, outcome code) of the steps that end an episode."""
    outcome = np.zeros(n, np.uint8)
    for i, code in ends:
        outcome[i] = code
    truncated = outcome == 4
    terminated = (outcome > 0) & ~truncated
    start = np.concatenate([[seq == 0 or not open_before], (terminated | truncated)[:-1]])
    return Transitions(
        game_id=game_id, seq=seq, frames=rng.random((n, *SPEC.frame_shape), np.float32),
        actions=rng.integers(0, SPEC.n_actions, n).astype(np.uint8),
        rewards=np.array([OUTCOME_REWARD[int(c)] for c in outcome], np.float32),
        terminated=terminated, truncated=truncated, episode_start=start,
        first_frames=rng.random((int(start.sum()), *SPEC.frame_shape), np.float32),
        branch=rng.integers(0, 3, n).astype(np.uint8), epsilon=rng.random(n, np.float32),
        outcome=outcome, blocked_seconds=0.0)


def hello(game_id: str, config=CONFIG, **more: Any) -> Hello:  # type: ignore[no-untyped-def]
    return Hello(game_id=game_id, seed=0, config_hash=config_hash(config),
                 mode=config.acting.mode, env=SPEC, **more)


def weights_of(arch: ArchSpec, version: int, seed: int = 0) -> Weights:
    return Weights(version=version, arch_name=arch.name,
                   params=init_params(arch, np.random.default_rng(seed)))


PREFIX = [batch(SESSION, 0, 10, np.random.default_rng(1), False, ((7, 2),)),
          batch(SESSION, 10, 10, np.random.default_rng(2), True, ((9, 4),)),
          batch(SESSION, 20, 10, np.random.default_rng(3), False, ((4, 1),))]
assert sum(len(b.actions) for b in PREFIX) == SESSION_FRAMES


def _learner_pool() -> list[bytes]:
    """Valid messages that fuzzing mutates (all kinds; some would even be accepted as they are)."""
    rng = np.random.default_rng(4)
    w = weights_of(ARCH, 0)
    return [encode(m) for m in (
        hello("fz-a"), Hello(game_id=SESSION, seed=1, config_hash="0" * 16, mode=MODE, env=SPEC),
        batch(SESSION, SESSION_FRAMES, 8, rng, SESSION_OPEN, ((3, 2),)),
        batch("fz-a", 0, 4, rng, False), GetWeights(version=-1), GetWeights(version=K),
        Bye(game_id=SESSION, frames=SESSION_FRAMES, episodes=3),
        Ack(next_seq=3, credit=10, durable_seq=1),
        Welcome(run_id="r", arch=ARCH, weights=w, weight_period=K, weight_lag=K, credit=400),
        WeightsMsg(weights=w), Error(code="bad_field", message="m", in_reply_to="ack"))]


LEARNER_POOL = _learner_pool()
LEARNER_ONLY_KINDS = LEARNER_POOL[7:10]  # Ack, Welcome, WeightsMsg: a learner never takes them


# ------------------------------------------------------------------------------- strategies
class Fuzz:
    """One generated message: its frames (normally one), or a tree packed when it is sent.

    version: weights for the game, "requested", "next" or a number (set when sent);
    durable_within_sent: an Ack's durable_seq is cut to what the game has sent.
    """

    def __init__(self, what: str, parts: tuple[bytes, ...] = (), tree: Any = None,
                 version: str | int | None = None, durable_within_sent: bool = False,
                 for_session: bool = False) -> None:
        self.what, self.parts, self.tree = what, parts, tree
        self.version, self.durable_within_sent = version, durable_within_sent
        self.for_session = for_session  # made against the fuzzing session's state: send it there

    def __repr__(self) -> str:  # short: hypothesis prints the draws of a failing example
        first = self.parts[0] if self.parts else pack(self.tree)
        return f"Fuzz({self.what!r}, {len(first)} bytes: {first[:48]!r}...)"


TEXT = st.text(st.characters(codec="utf-8"), max_size=8)
INT = st.integers(-(2**63), 2**64 - 1)  # what msgpack can carry
UINT = st.integers(0, 2**64 - 1)
FLOAT = st.floats()  # NaN and infinities included
SMALL_BYTES = st.binary(max_size=8)
ODD_VALUES = (2**63, 2**64 - 1, -(2**63), -1, 0, 1, 1.0, math.nan, math.inf, "", b"", [], {})


@st.composite
def _junk(draw, depth=0):  # type: ignore[no-untyped-def]
    """Any msgpack value (ext types and timestamps included), nested at most 3 deep: what
    st.recursive gives, at a fifth of its cost per draw."""
    kind = draw(st.integers(0, 11 if depth < 2 else 9))
    if kind == 0:
        return None
    if kind == 1:
        return draw(st.booleans())
    if kind == 2:
        return draw(INT)
    if kind == 3:
        return draw(FLOAT)
    if kind == 4:
        return draw(TEXT)
    if kind == 5:
        return draw(SMALL_BYTES)
    if kind == 6:
        return msgpack.ExtType(draw(st.integers(0, 127)), draw(SMALL_BYTES))
    if kind == 7:
        return msgpack.Timestamp(draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 10**9 - 1)))
    if kind in (8, 9):
        return ODD_VALUES[draw(st.integers(0, len(ODD_VALUES) - 1))]
    items = [draw(_junk(depth + 1)) for _ in range(draw(st.integers(0, 3)))]
    if kind == 10:
        return items
    keys = [draw(TEXT) if draw(st.integers(0, 4)) else draw(st.integers(0, 3)) for _ in items]
    return dict(zip(keys, items))  # an int key: strict_map_key refuses it


JUNK = _junk()
NAN32 = struct.pack("<f", math.nan)
# Strategies are built once, here: hypothesis is slow to build (and check) new ones per draw.
TEXT_OR_JUNK = TEXT | JUNK
BAD_VERSION = INT.filter(lambda v: v != PROTOCOL_VERSION) | JUNK
BAD_SEQ = INT.filter(lambda s: s != SESSION_FRAMES) | JUNK
BAD_HASH = TEXT | st.none()
INT_OR_JUNK = INT | JUNK
RESUME_SEQ = st.integers(0, 10**6) | INT
NEGATIVE = st.integers(-(2**63), -1) | JUNK


def pick(draw, options):  # type: ignore[no-untyped-def]
    """One of ``options`` (a plain sequence), drawn by index."""
    return options[draw(st.integers(0, len(options) - 1))]


def pick_or(draw, options, other):  # type: ignore[no-untyped-def]
    """One of ``options``, or a value of the strategy ``other``."""
    k = draw(st.integers(0, len(options)))
    return options[k] if k < len(options) else draw(other)


def _clamp(value: int) -> int:
    return min(max(value, -(2**63)), 2**64 - 1)


def near(draw, value: Any) -> Any:  # type: ignore[no-untyped-def]
    """A value close to ``value`` that a careless decoder might let through."""
    if type(value) is int:
        return pick_or(draw, [_clamp(v) for v in (value + 1, value - 1, -1, 0, 2**63, -(2**63),
                                                  2**64 - 1)] + [True, float(value)], INT)
    if type(value) is float:
        return pick(draw, [math.nan, math.inf, -math.inf, -1.0, 1e308, 2.0, 0])
    if type(value) is str:
        return pick(draw, ["", value + "x", value[:-1], value.upper(), "é", "a b", "x" * 65,
                           value.encode()])
    if type(value) is bytes:
        return pick(draw, [value[:-1], value + b"\0", b"\xff" * len(value),
                           NAN32 + value[4:] if len(value) >= 4 else b"\x02",
                           struct.pack("<f", math.inf) * (len(value) // 4)])
    if type(value) is list:
        return pick(draw, [value[:-1], value + value[-1:], [], [value]])
    if type(value) is dict:
        return pick(draw, [{}, [value], dict(value, extra=1)])
    return pick(draw, [0, 1, "", b""])


raw_bytes = st.binary(max_size=96).map(lambda b: Fuzz("random bytes", (b,)))
junk_msgpack = JUNK.map(lambda tree: Fuzz("msgpack junk", (pack(tree),)))


@st.composite
def junk_envelope(draw):  # type: ignore[no-untyped-def]
    tree = {"v": pick_or(draw, [PROTOCOL_VERSION], JUNK),
            "kind": pick_or(draw, list(MESSAGE_TYPES), JUNK), "body": draw(JUNK)}
    return Fuzz("junk envelope", (pack(tree),))


@st.composite
def truncated(draw, pool):  # type: ignore[no-untyped-def]
    data = pick(draw, pool)
    return Fuzz("truncated", (data[:draw(st.integers(0, len(data) - 1))],))


@st.composite
def flipped(draw, pool):  # type: ignore[no-untyped-def]
    data = bytearray(pick(draw, pool))
    for _ in range(draw(st.integers(1, 3))):
        data[draw(st.integers(0, len(data) - 1))] ^= draw(st.integers(1, 255))
    return Fuzz("bit flips", (bytes(data),))


@st.composite
def envelope(draw, pool):  # type: ignore[no-untyped-def]
    tree = unpack(pick(draw, pool))
    how = pick(draw, ["version", "drop", "extra", "kind", "body"])
    if how == "version":
        tree["v"] = draw(BAD_VERSION)
    elif how == "drop":
        del tree[pick(draw, ["v", "kind", "body"])]
    elif how == "extra":
        key = draw(TEXT)
        tree[key + "_" if key in tree else key] = draw(JUNK)
    elif how == "kind":
        tree["kind"] = draw(TEXT_OR_JUNK)
    else:
        tree["body"] = draw(JUNK)
    return Fuzz(f"envelope ({how})", (pack(tree),))


@st.composite
def mutated(draw, pool):  # type: ignore[no-untyped-def]
    """A valid message with one value somewhere inside its body dropped, replaced or added."""
    tree = unpack(pick(draw, pool))
    parent, key, path = tree, "body", [tree["kind"]]
    while True:
        node = parent[key]
        keys = sorted(node) if isinstance(node, dict) else list(range(len(node))) \
            if isinstance(node, list) else []
        if not keys or not draw(st.booleans()):
            break
        parent, key = node, pick(draw, keys)
        path.append(str(key))
    how = pick(draw, ["drop", "junk", "near", "extra"])
    if how == "drop":
        del parent[key]
    elif how == "junk":
        parent[key] = draw(JUNK)
    elif how == "near":
        parent[key] = near(draw, parent[key])
    elif isinstance(parent[key], dict):
        parent[key][draw(TEXT)] = draw(JUNK)
    else:
        parent[key] = [parent[key], draw(JUNK)]
    return Fuzz(f"mutated field ({how} {'.'.join(path[:3])})", (pack(tree),))


def multipart(pool):  # type: ignore[no-untyped-def]
    part = st.integers(0, len(pool) - 1).map(pool.__getitem__) | st.binary(max_size=16)
    return st.lists(part, min_size=2, max_size=3).map(lambda ps: Fuzz("multi-part", tuple(ps)))


DEFECTS = ("seq", "frame shape", "frame dtype", "non-finite", "action", "branch", "epsilon",
           "outcome", "both flags", "episode start", "first frames", "length", "blocked",
           "game id", "reward dtype", "ndim")
DEFECT_LISTS = st.lists(st.sampled_from(DEFECTS), min_size=1, max_size=3, unique=True)


@st.composite
@np.errstate(invalid="ignore", over="ignore")  # casting NaN to an int, on purpose
def bad_transitions(draw):  # type: ignore[no-untyped-def]
    """A batch for the fuzzing session (next in line at SESSION_FRAMES) with 1-3 defects."""
    n = draw(st.integers(1, 12))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    ends = {draw(st.integers(0, n - 1)): draw(st.integers(1, 4))
            for _ in range(draw(st.integers(0, 2)))}
    body = unpack(encode(batch(SESSION, SESSION_FRAMES, n, rng, SESSION_OPEN,
                               list(ends.items()))))["body"]
    defects = draw(DEFECT_LISTS)
    arrays = {name: from_wire(body[name]) for name in (
        "frames", "actions", "rewards", "terminated", "truncated", "episode_start",
        "first_frames", "branch", "epsilon", "outcome")}
    i = draw(st.integers(0, n - 1))

    def at(name: str) -> int:  # index i in an array that an earlier defect may have shortened
        return i % max(len(arrays[name]), 1)

    for defect in defects:
        if defect == "seq":  # repeated, out of order, or not a seq at all
            body["seq"] = pick_or(draw, [0, 1, 10, 20, 29, 31, 40, 10**6, 2**63, -1], BAD_SEQ)
        elif defect == "frame shape":
            shape = pick(draw, [(26,), (28,), (1,), (27, 1), (), (3, 9)])
            arrays["frames"] = rng.random((n, *shape), np.float32)
            if draw(st.booleans()):  # consistent first_frames: the session's check must catch it
                arrays["first_frames"] = rng.random((len(arrays["first_frames"]), *shape),
                                                    np.float32)
        elif defect == "frame dtype":
            dtype = pick(draw, [np.uint8, np.float64, np.int64, np.bool_])
            arrays["frames"] = arrays["frames"].astype(dtype)
            if draw(st.booleans()):
                arrays["first_frames"] = arrays["first_frames"].astype(dtype)
        elif defect == "non-finite":
            floats = [name for name in ("frames", "rewards", "epsilon", "first_frames")
                      if arrays[name].dtype.kind == "f" and arrays[name].size]
            name = pick(draw, floats or ["rewards"])
            if name not in floats:  # earlier defects left no float array: make one
                arrays[name] = np.zeros(n, np.float32)
            flat = arrays[name].reshape(-1)
            flat[draw(st.integers(0, flat.size - 1))] = pick(draw, [math.nan, math.inf, -math.inf])
        elif defect == "action":
            arrays["actions"][at("actions")] = draw(st.integers(SPEC.n_actions, 255))
        elif defect == "branch":
            arrays["branch"][at("branch")] = draw(st.integers(3, 255))
        elif defect == "epsilon":
            arrays["epsilon"][at("epsilon")] = pick(draw, [-0.5, -1e-6, 1.0001, 2.0, 1e30])
        elif defect == "outcome":
            code = int(arrays["outcome"][at("outcome")])
            wrong = [c for c in range(5) if c != code and not (
                (code in (1, 2, 3) and c in (1, 2, 3)))] + [5, 255]
            arrays["outcome"][at("outcome")] = pick(draw, wrong)
        elif defect == "both flags":
            arrays["terminated"][at("terminated")] = arrays["truncated"][at("truncated")] = True
        elif defect == "episode start":
            j = at("episode_start")
            arrays["episode_start"][j] = not arrays["episode_start"][j]
            if draw(st.booleans()):  # keep first_frames' count consistent with it
                k = int(arrays["episode_start"].sum())
                arrays["first_frames"] = rng.random((k, *SPEC.frame_shape), np.float32)
        elif defect == "first frames":
            k = len(arrays["first_frames"])
            k = pick(draw, [k + 1, k + 2] + ([k - 1] if k else []))
            arrays["first_frames"] = rng.random((k, *SPEC.frame_shape), np.float32)
        elif defect == "length":
            name = pick(draw, ["frames", "rewards", "terminated", "truncated", "episode_start",
                               "branch", "epsilon", "outcome"])
            a = arrays[name]
            arrays[name] = a[:-1] if n > 1 and draw(st.booleans()) else np.concatenate([a, a[:1]])
        elif defect == "blocked":
            body["blocked_seconds"] = pick(draw, [-1.0, math.nan, math.inf, -math.inf, True, "1",
                                                  None, -(2**63)])
        elif defect == "game id":
            body["game_id"] = pick(draw, ["", "a b", "x" * 65, "é", "fz/x", 5, None])
        elif defect == "reward dtype":
            arrays["rewards"] = arrays["rewards"].astype(pick(draw, [np.float64, np.int64,
                                                                     np.uint8]))
        elif defect == "ndim":
            name = pick(draw, ["actions", "rewards", "terminated", "epsilon"])
            arrays[name] = arrays[name].reshape(-1, 1)
    for name, a in arrays.items():
        body[name] = wire_array(np.ascontiguousarray(a))
    return Fuzz(f"transitions ({', '.join(defects)})",
                (pack({"v": PROTOCOL_VERSION, "kind": "transitions", "body": body}),),
                for_session=True)


@st.composite
def replayed_transitions(draw):  # type: ignore[no-untyped-def]
    """A valid batch with a repeated seq (one the session sent again, or any seq below
    SESSION_FRAMES) or one ahead of it."""
    how = pick(draw, ["resent", "repeated", "ahead"])
    if how == "resent":
        return Fuzz("transitions (resent)", (encode(pick(draw, PREFIX)),), for_session=True)
    seq = draw(st.integers(0, SESSION_FRAMES - 1) if how == "repeated"
               else st.integers(SESSION_FRAMES + 1, 2**63))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    msg = batch(SESSION, seq, draw(st.integers(1, 12)), rng, draw(st.booleans()))
    return Fuzz(f"transitions ({how} seq)", (encode(msg),), for_session=True)


ENV_ALTERNATIVES = {"task": ["target", "", "x"], "obs_mode": ["pixels", "Rays"],
                    "obs_shape": [[26], [27, 1], [], [0], [4, 84, 84]],
                    "frame_shape": [[26], [84, 84], [], [-1]],
                    "obs_dtype": ["uint8", "float64", ""], "n_actions": [0, 6, 8, 256, 257, -1],
                    "stack": [0, 2, 4, -1]}
HELLO_CHANGES = ("hash", "mode", "env", "game id", "seed", "resume")
CHANGE_LISTS = st.lists(st.sampled_from(HELLO_CHANGES), min_size=1, max_size=3, unique=True)


@st.composite
def bad_hello(draw):  # type: ignore[no-untyped-def]
    """A Hello with 1-3 changes; one that would still be accepted is never sent."""
    body = unpack(encode(Hello(
        game_id=pick(draw, ["fz-a", "fz-b", SESSION, GOOD, SILENT, "fz-new"]),
        seed=draw(UINT), config_hash=HASH, mode=MODE, env=SPEC)))["body"]
    changes = draw(CHANGE_LISTS)
    for change in changes:
        if change == "hash":
            body["config_hash"] = pick_or(draw, ["", "0" * 16, HASH[:-1], HASH + "0",
                                                 HASH.upper()], BAD_HASH)
        elif change == "mode":
            body["mode"] = pick_or(draw, ["deterministic", "Async", "", "async "], JUNK)
        elif change == "env":
            name = pick(draw, sorted(body["env"]))
            how = draw(st.integers(0, 2))
            body["env"][name] = (pick(draw, ENV_ALTERNATIVES[name]) if how == 0 else
                                 near(draw, body["env"][name]) if how == 1 else draw(JUNK))
        elif change == "game id":
            body["game_id"] = pick_or(draw, ["", "a b", "x" * 65, "é", "fz/x"], JUNK)
        elif change == "seed":
            body["seed"] = draw(NEGATIVE)
        else:
            body["next_seq"] = draw(RESUME_SEQ)
            body["held_from"] = draw(RESUME_SEQ)
    return Fuzz(f"hello ({', '.join(changes)})",
                (pack({"v": PROTOCOL_VERSION, "kind": "hello", "body": body}),))


@st.composite
def bad_get_weights(draw):  # type: ignore[no-untyped-def]
    version = pick_or(draw, [-2, -1, 0, 1, K - 1, K + 1, 3 * K + 7, 2**63], INT_OR_JUNK)
    return Fuzz("get_weights", (pack({"v": PROTOCOL_VERSION, "kind": "get_weights",
                                      "body": {"version": version}}),), for_session=True)


@st.composite
def bad_bye(draw):  # type: ignore[no-untyped-def]
    body = {"game_id": pick_or(draw, [SESSION, "fz-a", GOOD, "", "a b"], JUNK),
            "frames": pick_or(draw, [0, SESSION_FRAMES - 1, SESSION_FRAMES + 1, SESSION_FRAMES,
                                     -1], INT),
            "episodes": pick_or(draw, [0, 3, -1], INT)}
    return Fuzz("bye", (pack({"v": PROTOCOL_VERSION, "kind": "bye", "body": body}),),
                for_session=True)


learner_only = st.integers(0, len(LEARNER_ONLY_KINDS) - 1).map(
    lambda k: Fuzz("a kind for games", (LEARNER_ONLY_KINDS[k],)))
oversize = st.integers(MAX_BYTES + 1, 2 * MAX_BYTES - 64).map(  # zmq cuts off above 2x
    lambda size: Fuzz("over the size limit", (pack({"v": PROTOCOL_VERSION, "kind": "transitions",
                                                    "body": {"pad": bytes(size)}}),)))

LEARNER_FUZZ = st.one_of(
    raw_bytes, junk_msgpack, junk_envelope(), truncated(LEARNER_POOL), flipped(LEARNER_POOL),
    envelope(LEARNER_POOL), mutated(LEARNER_POOL), mutated(LEARNER_POOL), bad_transitions(),
    bad_transitions(), bad_transitions(), replayed_transitions(), bad_hello(), bad_get_weights(),
    bad_bye(), learner_only, multipart(LEARNER_POOL), oversize)


# ------------------------------------------------------------------------------- learner side
BYE_FRAMES = UINT.filter(lambda f: f != SESSION_FRAMES)


def expected_codes(parts: tuple[bytes, ...], session: bool) -> frozenset[str] | None:
    """The Error codes the learner may answer with, or None where it might accept the message
    (those are not sent). ``session``: sent by the fuzzing session (30 frames in, episode open)."""
    if len(parts) != 1:
        return frozenset({"bad_encoding"})
    try:
        msg = decode(parts[0], MAX_BYTES)
    except ProtocolError as exc:
        return frozenset({exc.code})
    if isinstance(msg, Error):
        return None  # PROTOCOL.md: never answered (logged only); not sent
    if isinstance(msg, Hello):
        if msg.env == SPEC and msg.mode == MODE and msg.config_hash == HASH:
            return None  # could take the free place, or stand for a connected game
        return frozenset({"mismatch", "out_of_order"})
    if not session:
        return frozenset({"out_of_order"})
    if isinstance(msg, (Transitions, Bye)) and msg.game_id != SESSION:
        return frozenset({"mismatch"})  # speaking for another game
    if isinstance(msg, Transitions):
        try:
            msg.check(SPEC, SESSION_FRAMES)
        except ProtocolError as exc:
            return frozenset({exc.code})
        if bool(msg.episode_start[0]) == SESSION_OPEN:
            return frozenset({"bad_field"})
        return None  # the next batch in line: it would be stored
    if isinstance(msg, GetWeights):
        return frozenset({"bad_field"}) if msg.version != -1 and msg.version % K else None
    if isinstance(msg, Bye):
        return frozenset({"mismatch"}) if msg.frames != SESSION_FRAMES else None
    return frozenset({"unknown_kind"})  # Ack, Welcome, WeightsMsg


class Peer:
    """A DEALER that sends raw frames and checks, in order, that each reply is the Error
    predicted for it."""

    def __init__(self, endpoint: str, identity: str | None = None) -> None:
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        if identity:
            self.sock.setsockopt(zmq.ROUTING_ID, identity.encode())
        self.sock.connect(endpoint)
        self.name = identity or "(no routing id)"
        self.session = False
        self.expected: deque[tuple[frozenset[str], str]] = deque()
        self.codes: Counter[str] = Counter()

    def request(self, msg: Message | bytes, timeout: float = 10.0) -> Message:
        self.sock.send(msg if isinstance(msg, bytes) else encode(msg))
        if not self.sock.poll(int(timeout * 1000)):
            raise SetupError(f"{self.name}: no reply within {timeout} s")
        return decode(self.sock.recv())

    def send(self, parts: tuple[bytes, ...], codes: frozenset[str], what: str) -> None:
        self.sock.send_multipart(list(parts))
        self.expected.append((codes, what))

    def collect(self, timeout: float = 10.0) -> list[str]:
        """Match every awaited reply; what went wrong, if anything."""
        problems = []
        while self.expected:
            codes, what = self.expected.popleft()
            if not self.sock.poll(int(timeout * 1000)):
                self.expected.clear()
                return problems + [f"{self.name}: no reply to {what} within {timeout} s"]
            reply = decode(self.sock.recv())
            if isinstance(reply, Ack):  # the learner checking a silent game is still there
                self.expected.appendleft((codes, what))
                continue
            if not isinstance(reply, Error):
                problems.append(f"{self.name}: {what} was answered with {reply.kind}, not Error")
            elif reply.code not in codes:
                problems.append(f"{self.name}: {what} got {reply.code} ({reply.message}), "
                                f"expected {sorted(codes)}")
            else:
                self.codes[reply.code] += 1
        return problems

    def close(self) -> None:
        self.sock.close(linger=0)


def start_learner(run_dir: Path, config=CONFIG):  # type: ignore[no-untyped-def]
    arch = arch_for(SPEC, hidden=config.learner.dqn.hidden)
    backend = make_backend("numpy-dqn", arch, config.learner.dqn, seed=config.seed, device="cpu")
    server = LearnerServer(config.learner, SPEC, arch, backend, seed=config.seed,
                           config_hash=config_hash(config), run_dir=run_dir,
                           endpoint=free_endpoint(), weight_period=config.acting.weight_period,
                           weight_lag=config.acting.weight_lag, mode=config.acting.mode,
                           total_frames=config.total_frames, progress=False)
    outcome: dict[str, BaseException] = {}

    def serve() -> None:
        try:
            server.serve()
        except BaseException as exc:  # reported to the test thread
            outcome["error"] = exc

    thread = threading.Thread(target=serve, daemon=True, name="learner")
    thread.start()
    return server, thread, outcome


def stop_learner(server: LearnerServer, thread: threading.Thread) -> None:
    server.done = True  # the loop ends within its poll interval
    thread.join(10)


Stored = tuple[np.ndarray, int, float, np.ndarray, bool, bool]  # (s, a, r, s', term., trunc.)


def stored(shard) -> list[Stored]:  # type: ignore[no-untyped-def]
    """Every sampleable transition of a replay shard: (s, a, r, s', terminated, truncated)."""
    lo, hi = shard.window
    idx = np.arange(lo, max(lo, hi - 1))
    idx = idx[shard.is_valid(idx)]
    if not idx.size:
        return []
    b = shard.batch_at(idx)
    return [(b.obs[j], int(b.actions[j]), float(b.rewards[j]), b.next_obs[j],
             bool(b.terminated[j]), bool(b.truncated[j])) for j in range(len(idx))]


def expected(batches: list[Transitions]) -> list[Stored]:
    """The same list rebuilt from the transitions as they were sent (stack 1: s' = frame)."""
    out, last = [], None
    for b in sorted(batches, key=lambda b: b.seq):
        firsts = iter(b.first_frames)
        for i in range(len(b.actions)):
            obs = next(firsts) if b.episode_start[i] else last
            out.append((obs, int(b.actions[i]), float(b.rewards[i]), b.frames[i],
                        bool(b.terminated[i]), bool(b.truncated[i])))
            last = b.frames[i]
    return out


def assert_same(got: list, want: list, who: str) -> None:  # type: ignore[type-arg]
    assert len(got) == len(want), f"{who}: replay holds {len(got)} transitions, sent {len(want)}"
    for j, (g, w) in enumerate(zip(got, want)):
        same = (np.array_equal(g[0], w[0]) and g[1:3] == w[1:3] and np.array_equal(g[3], w[3])
                and g[4:] == w[4:])
        assert same, f"{who}: stored transition {j} differs from the one sent"


def assert_in_range(transitions: list, who: str) -> None:  # type: ignore[type-arg]
    for obs, action, reward, next_obs, terminated, truncated in transitions:
        for frame in (obs, next_obs):
            assert frame.dtype == np.float32 and frame.shape == SPEC.frame_shape, who
            assert np.isfinite(frame).all() and frame.min() >= -1 and frame.max() <= 1, who
        assert 0 <= action < SPEC.n_actions, who
        assert math.isfinite(reward) and reward in OUTCOME_REWARD.values(), who
        assert not (terminated and truncated), who


def test_learner_survives_fuzzing_and_keeps_training_a_good_game(tmp_path):
    run_dir = tmp_path / "run"
    server, thread, outcome = start_learner(run_dir)
    endpoint = server.endpoint
    session, silent = Peer(endpoint, SESSION), Peer(endpoint, SILENT)
    strangers = [Peer(endpoint, "fz-a"), Peer(endpoint, "fz-b"), Peer(endpoint)]
    mute = Peer(endpoint, "fz-mute")  # connects and never says anything
    peers = [session, *strangers]
    good: dict[str, Any] = {}
    good_batches: list[Transitions] = []
    try:
        # The first Hello must be a good one: a refused first Hello ends a run on purpose.
        assert isinstance(session.request(hello(SESSION)), Welcome)
        session.session = True
        for b in PREFIX:
            ack = session.request(b)
            assert isinstance(ack, Ack) and ack.next_seq == b.seq + len(b.actions), ack
        assert isinstance(silent.request(hello(SILENT)), Welcome)  # and then never a word

        def play() -> None:
            try:
                client = GameClient(CONFIG.env, CONFIG.acting, seed=CONFIG.seed,
                                    config_hash=HASH, endpoint=endpoint, game_id=GOOD,
                                    reply_timeout=30.0, progress=False)
                send = client.uplink.channel.send

                def recording(msg: Message) -> None:
                    if isinstance(msg, Transitions):
                        good_batches.append(msg)
                    send(msg)

                client.uplink.channel.send = recording  # type: ignore[method-assign]
                good["summary"] = client.run(GOOD_FRAMES)
            except BaseException as exc:  # reported to the test thread
                good["error"] = exc

        # The good game joins a quarter of the way into the fuzzing, and plays amid it.
        game = threading.Thread(target=play, daemon=True, name="good game")

        stats: Counter[str] = Counter()
        problems: list[str] = []
        started = time.monotonic()

        @settings(SETTINGS, max_examples=LEARNER_MESSAGES // (PER_EXAMPLE + 1) + 40)
        @given(st.data())
        def fuzz(data: st.DataObject) -> None:
            # Draws do not depend on how far the run is (hypothesis checks that); sends do.
            done = problems or stats["sent"] >= LEARNER_MESSAGES or \
                time.monotonic() - started > FUZZ_BUDGET_S
            for _ in range(PER_EXAMPLE):
                item = data.draw(LEARNER_FUZZ, label="message")
                first = data.draw(st.integers(0, len(peers) - 1), label="sender")
                if done:
                    continue
                if stats["sent"] >= LEARNER_MESSAGES // 4 and not game.ident:
                    game.start()
                if item.what == "over the size limit":
                    if stats[item.what] >= MAX_OVERSIZE:
                        item = Fuzz("truncated", (item.parts[0][:4096],))
                first = 0 if item.for_session else first
                for peer in [peers[first], *(p for p in peers if p is not peers[first])]:
                    codes = expected_codes(item.parts, peer.session)
                    if codes is not None:
                        peer.send(item.parts, codes, item.what)
                        stats["sent"] += 1
                        stats[item.what.split(" (")[0]] += 1
                        stats[f"from {peer.name}"] += 1
                        break
                else:
                    stats["not sent (could be accepted)"] += 1
            # The session says something decodable in every example, so it is never idle.
            frames = data.draw(BYE_FRAMES, label="bye frames")
            if done:
                return
            session.send((encode(Bye(game_id=SESSION, frames=frames, episodes=0)),),
                         frozenset({"mismatch"}), "bye (frames)")
            stats["sent"] += 1
            stats["bye"] += 1
            stats[f"from {session.name}"] += 1
            for peer in peers:
                problems.extend(peer.collect())

        fuzz()
        elapsed = time.monotonic() - started
        print(f"\nlearner fuzz: {stats['sent']:,} messages in {elapsed:.1f} s; "
              f"{dict(sorted(stats.items()))}")
        for peer in peers:
            print(f"replies to {peer.name}: {dict(peer.codes)}")
        assert not problems, "\n".join(problems[:20])
        assert stats["sent"] >= LEARNER_MESSAGES, \
            f"only {stats['sent']} messages within the {FUZZ_BUDGET_S} s budget"
        assert stats["over the size limit"] >= 3
        assert game.ident, "the good game never started"
        assert thread.is_alive() and not outcome, outcome

        # zmq drops a frame over twice the limit with the connection; the learner goes on.
        huge = Peer(endpoint, "fz-huge")
        huge.sock.send(bytes(2 * MAX_BYTES + 1))
        time.sleep(0.2)
        huge.close()
        reply = strangers[0].request(b"\xc1")
        assert isinstance(reply, Error) and reply.code == "bad_encoding"

        ack = session.request(Bye(game_id=SESSION, frames=SESSION_FRAMES, episodes=3))
        assert isinstance(ack, Ack) and ack.next_seq == SESSION_FRAMES, ack
        game.join(90)
        assert not game.is_alive(), "the good game did not finish: blocked by the fuzzing?"
        assert "error" not in good, f"the good game failed: {good.get('error')!r}"
        assert good["summary"]["frames"] == GOOD_FRAMES
        assert good["summary"]["seconds"] < 60, "the fuzzing held the good game up"
        print(f"good game: {GOOD_FRAMES} frames in {good['summary']['seconds']:.1f} s, while "
              "fuzzed")
        thread.join(30)  # the silent game is dropped after idle_timeout, then join_timeout
        assert not thread.is_alive(), "the learner did not finish"
        assert not outcome, f"the learner stopped with {outcome['error']!r}"
    finally:
        for peer in [*peers, silent, mute]:
            peer.close()
        if thread.is_alive():
            stop_learner(server, thread)

    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["frames"] == server.frames == GOOD_FRAMES + SESSION_FRAMES
    assert summary["errors_sent"] == stats["sent"] + 1  # and one for the probe after the fuzz
    assert server.backend.n_updates > 0, "the learner never trained"
    assert all(np.isfinite(p).all() for p in server.backend.params().values())
    # Exactly the valid transitions: the good game's and the session's; none for the others.
    assert set(server.replay.shards) == {SESSION, SILENT, GOOD}
    assert stored(server.replay.shards[SILENT]) == []
    for who, batches in ((GOOD, good_batches), (SESSION, PREFIX)):
        unique = list({b.seq: b for b in reversed(batches)}.values())  # any resent once
        got = stored(server.replay.shards[who])
        assert_same(got, expected(unique), who)
        assert_in_range(got, who)
    assert len(server.replay) == GOOD_FRAMES + SESSION_FRAMES  # nothing left the window


# ------------------------------------------------------------------------------- game side
GAME_K = 20
GAME_STEP = 5  # [frames] per batch, and the credit each Ack adds
GAME_MESSAGES = 2_000  # generated messages taken in by games, at least
GAME_PER_EXAMPLE = 12
GAME_CONFIG = with_overrides(quick_profile(), **{
    "acting.send_batch": GAME_STEP, "acting.weight_period": GAME_K, "acting.weight_lag": GAME_K,
    "acting.epsilon": EpsilonSchedule(0.5, 0.5, 1)})  # half the steps use the network
GAME_ARCH = arch_for(SPEC, hidden=(16,))
GAME_ALLOWED = (ProtocolError, RemoteError, PeerTimeout, RuntimeError)
HANG_S = 8.0  # [s] a game neither going on nor stopping for this long hangs (its timeout is 3)
STOP = Error(code="internal", message="fuzz: stop now", in_reply_to="")


def good_weights(version: int) -> Weights:
    return weights_of(GAME_ARCH, version, seed=version)


GAME_POOL = [encode(m) for m in (
    Ack(next_seq=5, credit=10, durable_seq=5), WeightsMsg(weights=good_weights(GAME_K)),
    Welcome(run_id="fuzz", arch=GAME_ARCH, weights=good_weights(0), weight_period=GAME_K,
            weight_lag=GAME_K, credit=GAME_STEP),
    Error(code="bad_field", message="fuzz", in_reply_to="transitions"))]
NOT_FOR_GAMES = [encode(m) for m in (
    hello("g"), batch("g", 0, 3, np.random.default_rng(5), False), GetWeights(version=GAME_K),
    Bye(game_id="g", frames=5, episodes=0),
    Welcome(run_id="fuzz", arch=GAME_ARCH, weights=good_weights(0), weight_period=GAME_K,
            weight_lag=GAME_K, credit=100))]


wrong_kind = st.integers(0, len(NOT_FOR_GAMES) - 1).map(
    lambda k: Fuzz("a kind for learners", (NOT_FOR_GAMES[k],)))
NONEMPTY_TEXT = TEXT.filter(bool)


@st.composite
def odd_ack(draw):  # type: ignore[no-untyped-def]
    next_seq = pick_or(draw, [0, 1, GAME_STEP, 10**6, 2**64 - 1], UINT)
    credit = pick_or(draw, [0, next_seq, min(next_seq + 1, 2**64 - 1), 2**64 - 1], UINT)
    durable = pick_or(draw, [0, next_seq], UINT)
    body = {"next_seq": next_seq, "credit": credit, "durable_seq": durable}
    return Fuzz("ack", tree={"v": PROTOCOL_VERSION, "kind": "ack", "body": body})


@st.composite
def odd_weights(draw):  # type: ignore[no-untyped-def]
    """Weights for the version the game will act with next, the one after, or any."""
    version = pick_or(draw, ["requested", "next"], UINT)
    params = [[name, a.copy()] for name, a in good_weights(7).params.items()]
    how = pick(draw, ["fine", "scaled", "shape", "rename", "drop", "extra", "reorder",
                      "arch name", "non-finite", "dtype", "empty"])
    j = draw(st.integers(0, len(params) - 1))
    arch_name = GAME_ARCH.name
    if how == "scaled":
        factor = pick(draw, [0.0, -1.0, 1e30, 1e-30, 3e38])
        with np.errstate(over="ignore"):
            params[j][1] = (params[j][1] * np.float32(factor)).astype(np.float32)
    elif how == "shape":
        params[j][1] = params[j][1].reshape(-1)[:-1] if params[j][1].size > 1 else \
            np.zeros((2, 2), np.float32)
    elif how == "rename":
        params[j][0] = pick(draw, ["fc2.weight", "", params[j][0].upper()])
    elif how == "drop":
        del params[j]
    elif how == "extra":
        params.append(["extra.bias", np.zeros(3, np.float32)])
    elif how == "reorder":
        params[0], params[1] = params[1], params[0]
    elif how == "arch name":
        arch_name = pick(draw, ["nature_dueling_cnn", "mlp", ""])
    elif how == "non-finite":
        flat = params[j][1].reshape(-1)
        flat[draw(st.integers(0, flat.size - 1))] = pick(draw, [math.nan, math.inf, -math.inf])
    elif how == "dtype":
        params[j][1] = params[j][1].astype(pick(draw, [np.float64, np.int64, np.uint8]))
    elif how == "empty":
        params = []
    tree = {"v": PROTOCOL_VERSION, "kind": "weights", "body": {"weights": {
        "version": 0, "arch_name": arch_name,
        "params": [[name, wire_array(np.ascontiguousarray(a))] for name, a in params]}}}
    return Fuzz(f"weights ({how}, version {version if isinstance(version, str) else 'any'})",
                tree=tree, version=version)


@st.composite
def remote_error(draw):  # type: ignore[no-untyped-def]
    error = Error(code=pick(draw, ["bad_field", "mismatch", "internal"]),
                  message=draw(NONEMPTY_TEXT), in_reply_to="transitions")
    return Fuzz("error", (encode(error),))


GAME_FUZZ = st.one_of(
    raw_bytes, junk_msgpack, junk_envelope(), truncated(GAME_POOL), flipped(GAME_POOL),
    envelope(GAME_POOL), mutated(GAME_POOL), mutated(GAME_POOL), wrong_kind, odd_ack(),
    odd_ack(), odd_weights(), odd_weights(), odd_weights(), remote_error(), multipart(GAME_POOL))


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


# ------------------------------------------------------------------------------- found by fuzzing
def test_an_empty_array_with_huge_dimensions_is_a_bad_field_not_an_internal_error():
    """Fixed in protocol/codec.py: numpy refuses such a shape even when it has a zero in it."""
    arrays = {"dtype": "<f4", "shape": [0, 2**32, 2**32, 2**32], "data": b""}
    tree = {"v": PROTOCOL_VERSION, "kind": "weights", "body": {"weights": {
        "version": 0, "arch_name": "dueling_mlp", "params": [["fc1.weight", arrays]]}}}
    with pytest.raises(ProtocolError) as caught:
        decode(pack(tree))
    assert caught.value.code == "bad_field" and "shape" in caught.value.message


def test_learner_refuses_a_game_id_that_is_not_the_senders(tmp_path):
    config = with_overrides(CONFIG, **{"learner.games": 2})
    server, thread, _ = start_learner(tmp_path / "run", config)
    ok, rogue = Peer(server.endpoint, "ok"), Peer(server.endpoint, "rogue")
    try:
        require(isinstance(ok.request(hello("ok", config)), Welcome), "no welcome")
        reply = rogue.request(hello("other", config))
        assert isinstance(reply, Error) and reply.code == "mismatch", \
            f"a Hello naming game 'other' from socket 'rogue' got {reply.kind}"
        reply = ok.request(batch("zzz", 0, 5, np.random.default_rng(0), False))
        assert isinstance(reply, Error) and reply.code == "mismatch", \
            f"transitions naming game 'zzz' from socket 'ok' got {reply.kind}"
    finally:
        ok.close()
        rogue.close()
        stop_learner(server, thread)


def test_learner_never_answers_an_error(tmp_path):
    server, thread, _ = start_learner(tmp_path / "run")
    ok, stranger = Peer(server.endpoint, "ok"), Peer(server.endpoint, "stranger")
    try:
        require(isinstance(ok.request(hello("ok")), Welcome), "no welcome")
        for peer in (ok, stranger):
            peer.sock.send(encode(Error(code="bad_field", message="fuzz", in_reply_to="ack")))
            reply = peer.request(b"\xc1")  # never msgpack: answered with bad_encoding
            assert isinstance(reply, Error) and reply.code == "bad_encoding", \
                f"{peer.name}: the learner answered an Error with {reply.code}: {reply.message}"
    finally:
        ok.close()
        stranger.close()
        stop_learner(server, thread)


def test_learner_refuses_transitions_past_the_credit(tmp_path):
    config = with_overrides(CONFIG, **{"learner.games": 1, "learner.credit_window": 50})
    server, thread, _ = start_learner(tmp_path / "run", config)
    ok = Peer(server.endpoint, "ok")
    try:
        welcome = ok.request(hello("ok", config))
        require(isinstance(welcome, Welcome), f"no welcome: {welcome}")
        reply = ok.request(batch("ok", 0, welcome.credit + 1, np.random.default_rng(0), False))
        assert isinstance(reply, Error) and reply.code == "out_of_order", \
            f"{welcome.credit + 1} transitions against a credit of {welcome.credit} got {reply}"
    finally:
        ok.close()
        stop_learner(server, thread)


def test_a_peer_that_never_reads_its_replies_does_not_block_the_learner(tmp_path):
    config = with_overrides(CONFIG, **{"learner.games": 1, "learner.join_timeout": 60.0})
    save_config(config, tmp_path / "config.json")
    endpoint = free_endpoint()
    log = (tmp_path / "learner.log").open("w")
    learner = subprocess.Popen(  # a process of its own: it may stay blocked until killed
        [sys.executable, str(ROOT / "launch.py"), "learner", "--config",
         str(tmp_path / "config.json"), "--run-dir", str(tmp_path / "run"), "--endpoint",
         endpoint, "--backend", "numpy-dqn", "--device", "cpu", "--no-progress"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log)
    probe = Peer(endpoint, "probe")
    rogue = zmq.Context.instance().socket(zmq.DEALER)
    try:
        probe.sock.send(b"\xc1")  # queued until the learner is up (imports take a moment)
        deadline = time.monotonic() + 30
        while not probe.sock.poll(200):
            require(learner.poll() is None and time.monotonic() < deadline,
                    "the learner did not start: " + (tmp_path / "learner.log").read_text())
        require(isinstance(decode(probe.sock.recv()), Error), "the probe got no Error")
        rogue.setsockopt(zmq.LINGER, 0)
        rogue.setsockopt(zmq.RCVHWM, 1)
        rogue.setsockopt(zmq.SNDTIMEO, 500)
        rogue.setsockopt(zmq.ROUTING_ID, b"rogue")
        rogue.connect(endpoint)
        for _ in range(200_000):  # requests, never reading a reply, until it cannot send
            try:
                rogue.send(b"\xc1" * 400)
            except zmq.Again:
                break
        probe.sock.send(b"\xc1")
        assert probe.sock.poll(2000), "the learner stopped answering other games"
    finally:
        rogue.close(linger=0)
        probe.close()
        learner.kill()
        learner.wait(10)
        log.close()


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
