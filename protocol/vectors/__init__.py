"""Golden vectors of the protocol (PROTOCOL.md, "Golden vectors"): files anyone can test a
codec, a learner or a game against, in any language.

* ``messages.json``: for each message kind, valid messages as hex msgpack with their fields;
* ``invalid.json``: invalid frames, each with the exact error code a receiver must answer;
* ``session.json``: a short session, frame by frame (Hello, Welcome, transitions and Acks, a
  weight request and its reply, Bye and the last Ack);
* ``forward.json``: for each architecture, small fixed weights and inputs given by a formula
  (exact in float32 in any language) and the expected Q-values.

``python -m protocol.vectors`` writes them from the reference code; a test checks that the files
in the repository are what it writes, and runs the codec and a real learner against them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

HERE = Path(__file__).resolve().parent
FILES = ("messages.json", "invalid.json", "session.json", "forward.json")


def formula_params(arch) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    """Parameter k (in wire order), element j (C order): ((7 j + 13 k) mod 17 - 8) / 64."""
    from protocol.models import param_shapes

    params = {}
    for k, (name, shape) in enumerate(param_shapes(arch)):
        j = np.arange(math.prod(shape), dtype=np.int64)
        params[name] = (((7 * j + 13 * k) % 17 - 8) / 64).astype(np.float32).reshape(shape)
    return params


def formula_obs(arch, batch: int = 2) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Element j (C order) of the batch: pixels (31 j mod 256) as uint8; rays ((5 j mod 11) - 5) / 8."""
    j = np.arange(batch * math.prod(arch.in_shape), dtype=np.int64)
    if arch.is_cnn:
        return ((31 * j) % 256).astype(np.uint8).reshape(batch, *arch.in_shape)
    return (((5 * j) % 11 - 5) / 8).astype(np.float32).reshape(batch, *arch.in_shape)


def _spec(obs: str = "rays"):  # type: ignore[no-untyped-def]
    from protocol.messages import EnvSpec

    if obs == "pixels":
        return EnvSpec("source", "pixels", (4, 84, 84), (84, 84), "uint8", 7, 4)
    return EnvSpec("source", "rays", (27,), (27,), "float32", 7, 1)


def _small_arch():  # type: ignore[no-untyped-def]
    from protocol.models import ArchSpec

    return ArchSpec("dueling_mlp", (27,), 7, (4,))


def _transitions(seq: int, n: int, start: bool):  # type: ignore[no-untyped-def]
    from protocol.messages import OUTCOME_CODE, Transitions

    j = np.arange(n * 27)
    frames = (((5 * j) % 11 - 5) / 8).astype(np.float32).reshape(n, 27)
    terminated = np.zeros(n, bool)
    terminated[-1] = True  # each batch ends its episode in a collision with the wall
    outcome = np.where(terminated, OUTCOME_CODE[("collision", "wall")], 0).astype(np.uint8)
    rewards = np.where(terminated, -900.0, -1.0).astype(np.float32)
    episode_start = np.zeros(n, bool)
    episode_start[0] = start
    return Transitions(game_id="game-0", seq=seq, frames=frames,
                       actions=(np.arange(n) % 7).astype(np.uint8), rewards=rewards,
                       terminated=terminated, truncated=np.zeros(n, bool),
                       episode_start=episode_start, first_frames=frames[:1] * start if start
                       else frames[:0], branch=np.ones(n, np.uint8),
                       epsilon=np.full(n, 0.5, np.float32), outcome=outcome, blocked_seconds=0.0)


def _describe(value: Any) -> Any:
    """A message's fields as JSON, those on the wire (``protocol.codec.on_wire``): arrays as
    {dtype, shape, values}."""
    from dataclasses import is_dataclass

    from protocol.codec import on_wire

    if is_dataclass(value):
        out = {name: _describe(getattr(value, name)) for name in on_wire(value)}
        if hasattr(type(value), "kind"):
            out = {"kind": type(value).kind, **out}
        return out
    if isinstance(value, np.ndarray):
        return {"dtype": value.dtype.name, "shape": list(value.shape),
                "values": value.ravel().tolist()}
    if isinstance(value, dict):
        return [[k, _describe(v)] for k, v in value.items()]
    if isinstance(value, tuple):
        return list(value)
    return value


def valid_messages() -> list[Any]:
    from protocol.messages import (
        Ack, Bye, Error, GetWeights, Hello, Weights, WeightsMsg, Welcome,
    )

    arch = _small_arch()
    weights = Weights(version=0, arch_name=arch.name, params=formula_params(arch))
    return [
        Hello(game_id="game-0", seed=7, config_hash="4bd93609404fdd64", mode="deterministic",
              env=_spec(), next_seq=0, held_from=0),
        Welcome(run_id="a-3f2a9c1d", arch=arch, weights=weights, weight_period=500,
                weight_lag=500, credit=2000, resume_seq=0),
        _transitions(0, 3, True),
        Ack(next_seq=3, credit=2003, durable_seq=0),
        GetWeights(version=500),
        GetWeights(version=-1),
        WeightsMsg(weights=Weights(version=500, arch_name=arch.name, params=weights.params)),
        Bye(game_id="game-0", frames=3, episodes=1),
        Error(code="mismatch", message="config hash differs: game 9b1c, learner 3f2a",
              in_reply_to="hello"),
    ]


def _envelope(kind: Any, body: Any, v: Any = None) -> bytes:
    from protocol.fields import PROTOCOL_VERSION

    return msgpack.packb({"v": PROTOCOL_VERSION if v is None else v, "kind": kind, "body": body},
                         use_bin_type=True)


def invalid_frames() -> list[tuple[str, bytes, str]]:
    """(what is wrong, the frame, the error code it must get), in the decoding order of
    PROTOCOL.md section 3. Every version in them derives from PROTOCOL_VERSION: "version 1" is
    the version before this one, which no receiver of this one understands."""
    from protocol.codec import encode
    from protocol.fields import PROTOCOL_VERSION as V
    from protocol.messages import Ack

    ack = msgpack.unpackb(encode(Ack(next_seq=3, credit=5, durable_seq=0)), raw=False)
    hello = msgpack.unpackb(encode(valid_messages()[0]), raw=False)
    body = ack["body"]
    cases = [
        ("not msgpack: a reserved byte", b"\xc1", "bad_encoding"),
        ("two objects in one frame", _envelope("ack", body) + b"\x00", "bad_encoding"),
        ("truncated", _envelope("ack", body)[:-1], "bad_encoding"),
        ("an ext type", msgpack.packb({"v": V, "kind": "ack", "body": msgpack.ExtType(5, b"x")},
                                      use_bin_type=True), "bad_encoding"),
        ("nesting deeper than 32", b"\x91" * 33 + b"\xc0", "bad_encoding"),
        ("an envelope that is a list", msgpack.packb([V, "ack", body]), "bad_encoding"),
        ("no version key", msgpack.packb({"kind": "ack", "body": body}), "bad_encoding"),
        (f"version {V - 1}", _envelope("ack", body, v=V - 1), "bad_version"),
        ("version as a string", _envelope("ack", body, v=str(V)), "bad_version"),
        ("an extra envelope key", msgpack.packb({"v": V, "kind": "ack", "body": body, "x": 1}),
         "bad_encoding"),
        ("an unknown kind", _envelope("nack", body), "unknown_kind"),
        ("a body that is a list", _envelope("ack", [3, 5, 0]), "bad_encoding"),
        ("a missing field", _envelope("ack", {"next_seq": 3, "credit": 5}), "bad_field"),
        ("an extra field", _envelope("ack", {**body, "x": 1}), "bad_field"),
        ("a field of the wrong type", _envelope("ack", {**body, "credit": 5.0}), "bad_field"),
        ("a bool where an int goes", _envelope("ack", {**body, "credit": True}), "bad_field"),
        ("a field out of range", _envelope("ack", {**body, "next_seq": -1}), "bad_field"),
        ("fields inconsistent with each other", _envelope("ack", {**body, "credit": 2}),
         "bad_field"),
        ("a game_id with a space", _envelope("hello", {**hello["body"], "game_id": "game 0"}),
         "bad_field"),
        ("an unknown error code", _envelope("error", {"code": "oops", "message": "x",
                                                      "in_reply_to": ""}), "bad_field"),
    ]
    return cases


def session_frames() -> list[tuple[str, Any]]:
    """A short deterministic session: (sender, message)."""
    from protocol.messages import Ack, Bye, GetWeights, Weights, WeightsMsg

    hello, welcome = valid_messages()[:2]
    arch = _small_arch()
    first, second = _transitions(0, 3, True), _transitions(3, 2, True)
    return [
        ("game", hello), ("learner", welcome),
        ("game", first), ("learner", Ack(next_seq=3, credit=2003, durable_seq=0)),
        ("game", second), ("learner", Ack(next_seq=5, credit=2005, durable_seq=0)),
        ("game", GetWeights(version=-1)),
        ("learner", WeightsMsg(weights=Weights(version=5, arch_name=arch.name,
                                               params=formula_params(arch)))),
        ("game", Bye(game_id="game-0", frames=5, episodes=2)),
        ("learner", Ack(next_seq=5, credit=5, durable_seq=5)),
    ]


def q_tolerance(q: Any, rtol: float) -> np.ndarray:
    """How far a forward pass may be from forward.json's Q-values, per value: ``rtol`` times the
    largest |Q| of its row (PROTOCOL.md, "Golden vectors"). Relative to the row, not to the
    value: a Q-value near 0 is a difference of larger ones (V + Adv - mean Adv) and carries
    their rounding, which differs between CPUs (BLAS picks the order of its sums per CPU)."""
    return rtol * np.abs(np.asarray(q, np.float64)).max(axis=-1, keepdims=True)


def forward_cases() -> list[Any]:
    from protocol.models import ArchSpec, q_values

    cases = []
    for arch in (ArchSpec("dueling_mlp", (27,), 7, (16, 8)),
                 ArchSpec("mnih2013_dueling_cnn", (2, 20, 24), 3),
                 ArchSpec("nature_dueling_cnn", (1, 36, 40), 3)):
        params, obs = formula_params(arch), formula_obs(arch)
        q = q_values(arch, params, obs)
        cases.append({"arch": {"name": arch.name, "in_shape": list(arch.in_shape),
                               "n_actions": arch.n_actions, "hidden": list(arch.hidden)},
                      "params": "formula_params: parameter k (wire order), element j (C order) = "
                                "((7 j + 13 k) mod 17 - 8) / 64, float32",
                      "obs": "formula_obs, batch 2: element j (C order) = (31 j mod 256) as "
                             "uint8 for pixels, ((5 j mod 11) - 5) / 8 as float32 for rays",
                      "q": [[float(f"{v:.7g}") for v in row] for row in q.tolist()],
                      "rtol": 1e-5})
    return cases


def build() -> dict[str, Any]:
    """Every file's content, from the reference code."""
    from protocol.codec import encode

    return {
        "messages.json": [{"kind": type(m).kind, "hex": encode(m).hex(), "fields": _describe(m)}
                          for m in valid_messages()],
        "invalid.json": [{"what": what, "hex": frame.hex(), "code": code}
                         for what, frame, code in invalid_frames()],
        "session.json": [{"from": who, "kind": type(m).kind, "hex": encode(m).hex()}
                         for who, m in session_frames()],
        "forward.json": forward_cases(),
    }


def write(folder: Path = HERE) -> None:
    for name, content in build().items():
        (folder / name).write_text(json.dumps(content, indent=1) + "\n")

