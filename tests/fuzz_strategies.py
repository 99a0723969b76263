"""What the fuzz tests share (PROTOCOL.md sections 3, 4, 8 and 9): the runs' constants, the
messages they start from, and the hypothesis strategies that mutate them, for the learner
(``tests/test_fuzz_learner.py``) and for the game (``tests/test_fuzz_game.py``).

Both runs are reproducible (hypothesis derandomized, no example database, generation only: no
shrinking against a live peer) and bounded in count and wall-clock time.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st

from experiment.design.config import config_hash, quick_profile, with_overrides
from game.config import env_spec
from game.policy import EpsilonSchedule
from protocol.codec import encode
from protocol.fields import PROTOCOL_VERSION, ProtocolError
from protocol.messages import (
    MESSAGE_TYPES, Ack, Bye, Error, GetWeights, Hello, Transitions, Weights, WeightsMsg, Welcome,
    arch_for,
)
from protocol.models import ArchSpec, init_params
from protocol.transport import PeerTimeout, RemoteError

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
