"""The wire: how a field is checked, how a message becomes one msgpack frame and back.

Envelope ``{"v": PROTOCOL_VERSION, "kind": str, "body": map}``; the body has exactly the
message's fields (`protocol.messages` declares them). A field's wire form follows its type hint:

=========================  ====================================================================
python                     msgpack
=========================  ====================================================================
int, float, str            int, float (an int is accepted), str; bool is never an int
tuple[int, ...]            array of int
np.ndarray                 map ``{"dtype": dtype.str, "shape": [int, ...], "data": bin}``,
                           dtype a value of DTYPES; data is C-order, exactly
                           prod(shape) * itemsize bytes; bool bytes are 0 or 1
dict[str, np.ndarray]      array of ``[name, array map]`` pairs, in order (Weights.params)
a dataclass                map of its fields (EnvSpec, ArchSpec, Weights)
=========================  ====================================================================

A field's `Rule` (bounds, choices, dtypes) sits in its dataclass metadata; `check_field` is the
one checker, run on construction by every message, so a bad message can be neither built nor
decoded. `decode` rejects input over `max_bytes` before unpacking, and every fault, a decoder bug
included (code "internal"), comes out as a `ProtocolError`, so a server can answer and go on.
Decoded arrays are read-only views of the received bytes. No pickle, no msgpack ext types.
"""

from __future__ import annotations

import functools
import math
import re
import typing
import unicodedata
from dataclasses import dataclass, field, fields, is_dataclass
from typing import TYPE_CHECKING, Any, Literal, NoReturn

import msgpack
import numpy as np

if TYPE_CHECKING:  # messages builds on this module; the registry links them at run time
    from protocol.messages import Message

PROTOCOL_VERSION = 2  # 2: resume fields in Hello, Welcome and Ack
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # [bytes] checked before unpacking
ERROR_CODES = ("bad_encoding", "bad_version", "unknown_kind", "bad_field", "too_large",
               "mismatch", "out_of_order", "internal")
DTYPES = {"uint8": "|u1", "bool": "|b1", "float32": "<f4", "int64": "<i8"}
"""The only array dtypes on the wire: numpy name -> wire ``dtype.str`` (little-endian)."""
MESSAGE_TYPES: dict[str, type[Message]] = {}
"""kind -> message class; `protocol.messages` fills it (importing `protocol` loads both)."""

MAX_OBJECTS = 65_536
"""Most msgpack objects (maps, arrays, strings, numbers, ...) one message may hold, and a message
of ``size`` bytes at most ``object_budget(size)``: 1,024 plus one per 16 bytes. A decoded object
costs up to ~100 bytes of Python memory however few bytes it took, so the budget bounds what a
message decodes into at a small multiple of its bytes. Real messages hold far fewer: a Transitions
batch ~60 objects in kilobytes, the Weights of a deep MLP ~13 per parameter in ~40 bytes each."""
MIN_OBJECTS, BYTES_PER_OBJECT = 1_024, 16
MAX_DEPTH = 32
"""Deepest nesting of maps and arrays in a message (ours reach 6)."""
_INT_RANGE = (-(2**63), 2**64 - 1)  # what a msgpack int can carry
_MAX_NDIM = 32    # numpy's own limit is 64; no message comes close
_MAX_DIM = 2**32  # per dimension; _MAX_SPAN bounds their product
_MAX_SPAN = np.iinfo(np.intp).max  # [bytes] numpy refuses larger shapes, even empty ones


PRINTABLE_LIMIT = 500  # [characters] of peer text in one printed or logged line


def printable(text: object, limit: int = PRINTABLE_LIMIT) -> str:
    """``text`` made safe for a console or a log: every control, format or unassigned character
    (newlines, ANSI escapes, bidi overrides, ...) written as its escape (``\\n``, ``\\x1b``,
    ``\\u202e``), and the result cut to ``limit`` characters with a count of the rest. Peer text
    (an Error's message, anything quoted from a received message) goes through this before it
    is printed, so a peer can neither forge a line nor flood one."""
    out: list[str] = []
    size = 0
    text = str(text)
    for i, char in enumerate(text):
        piece = char
        if unicodedata.category(char)[0] == "C":
            piece = char.encode("unicode_escape").decode("ascii")
        if size + len(piece) > limit:
            out.append(f"... ({len(text) - i:,} more characters)")
            break
        out.append(piece)
        size += len(piece)
    return "".join(out)


class ProtocolError(Exception):
    """A message that is malformed or breaks the contract.

    code: one of ERROR_CODES. message: what was wrong (field, expected vs got).
    in_reply_to: the offending message's kind when it was known, else "" (what `Error` needs).
    """

    def __init__(self, code: str, message: str, in_reply_to: str = "") -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"ProtocolError.code: expected one of {ERROR_CODES}, got {code!r}")
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message
        self.in_reply_to = in_reply_to

    def __reduce__(self) -> tuple[Any, ...]:  # the custom __init__ would break pickling
        return (ProtocolError, (self.code, self.message, self.in_reply_to))


def fail(where: str, what: str) -> NoReturn:
    raise ProtocolError("bad_field", f"{where}: {what}")


# ------------------------------------------------------------------------------ field checks

@dataclass(frozen=True)
class Rule:
    """What a field must satisfy beyond its type hint. Bounds apply to every number in it."""

    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] = ()
    pattern: str = ""             # str: a regular expression it must fully match
    nonempty: bool = False        # str, tuple, dict
    dtypes: tuple[str, ...] = ()  # arrays and dict values: allowed DTYPES names (all if empty)
    ndim: int | None = None       # arrays: exact number of dimensions (else at least 1)


_NO_DEFAULT: Any = object()


def rule(default: Any = _NO_DEFAULT, **constraints: Any) -> Any:
    """A dataclass field carrying a Rule (typed Any so it can stand in for any field type).

    ``default`` only spares Python callers a keyword: on the wire every field is always present.
    """
    if default is _NO_DEFAULT:
        return field(metadata={"rule": Rule(**constraints)})
    return field(default=default, metadata={"rule": Rule(**constraints)})


HintKind = Literal["int", "float", "str", "shape", "array", "params", "struct"]


def hint_kind(hint: Any) -> HintKind:
    """The wire form of a type hint: both the checker and the conversion dispatch on it."""
    simple: dict[Any, HintKind] = {int: "int", float: "float", str: "str", np.ndarray: "array"}
    if hint in simple:
        return simple[hint]
    if hint == tuple[int, ...]:
        return "shape"
    if hint == dict[str, np.ndarray]:
        return "params"
    if isinstance(hint, type) and is_dataclass(hint):
        return "struct"
    raise TypeError(f"no wire form for type hint {hint!r}")


@functools.cache
def schema(cls: type) -> tuple[tuple[str, HintKind, Any, Rule], ...]:
    """(name, kind, hint, rule) for each field of a wire dataclass, in declaration order."""
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hint_kind(hints[f.name]), hints[f.name], f.metadata.get("rule", Rule()))
                 for f in fields(cls))


def _name(value: object) -> str:
    return type(value).__name__


def _bounds(where: str, r: Rule, low: float, high: float) -> None:
    if r.min is not None and low < r.min:
        fail(where, f"expected values >= {r.min}, got {low}")
    if r.max is not None and high > r.max:
        fail(where, f"expected values <= {r.max}, got {high}")


def _check_int(where: str, r: Rule, value: object) -> None:
    if type(value) is not int:  # bool is an int subclass in Python, never on this wire
        fail(where, f"expected int, got {_name(value)}")
    if not _INT_RANGE[0] <= value <= _INT_RANGE[1]:
        fail(where, f"int of {value.bit_length()} bits does not fit in 64")
    _bounds(where, r, value, value)


def _check_array(where: str, r: Rule, value: object) -> None:
    if not isinstance(value, np.ndarray):
        fail(where, f"expected ndarray, got {_name(value)}")
    allowed = r.dtypes or tuple(DTYPES)
    if value.dtype.str not in [DTYPES[name] for name in allowed]:
        fail(where, f"expected dtype {' or '.join(allowed)}, got {value.dtype.str} ({value.dtype})")
    if not (value.ndim == r.ndim if r.ndim is not None else value.ndim >= 1):
        fail(where, f"expected {r.ndim or 'at least 1'} dimension(s), got shape {value.shape}")
    if value.dtype.kind == "f" and not np.isfinite(value).all():
        fail(where, "non-finite values (nan or inf)")
    if value.size and (r.min is not None or r.max is not None):
        _bounds(where, r, value.min().item(), value.max().item())


def check_field(where: str, kind: HintKind, hint: Any, r: Rule, value: Any) -> None:
    """Raise ProtocolError("bad_field") naming `where` unless `value` fits its hint and rule."""
    if kind == "int":
        _check_int(where, r, value)
    elif kind == "float":
        if type(value) not in (int, float):  # an int is a fine float; a bool is not
            fail(where, f"expected float, got {_name(value)}")
        if not math.isfinite(value):
            fail(where, f"expected a finite float, got {value}")
        _bounds(where, r, value, value)
    elif kind == "str":
        if type(value) is not str:
            fail(where, f"expected str, got {_name(value)}")
        if r.choices and value not in r.choices:
            fail(where, f"expected one of {list(r.choices)}, got {value!r:.80}")
        if r.pattern and not re.fullmatch(r.pattern, value):
            fail(where, f"expected a string matching {r.pattern}, got {value!r:.80}")
        if r.nonempty and not value:
            fail(where, "expected a non-empty string")
    elif kind == "shape":
        if type(value) is not tuple:
            fail(where, f"expected tuple of int, got {_name(value)}")
        for i, dim in enumerate(value):
            _check_int(f"{where}[{i}]", r, dim)
        if r.nonempty and not value:
            fail(where, "expected a non-empty tuple")
    elif kind == "array":
        _check_array(where, r, value)
    elif kind == "params":
        if type(value) is not dict or (r.nonempty and not value):
            fail(where, f"expected a non-empty dict of name -> ndarray, got {value!r:.40}")
        for name, array in value.items():
            if type(name) is not str:
                fail(where, f"expected str names, got {_name(name)}")
            _check_array(f"{where}[{name!r}]", r, array)
    elif not isinstance(value, hint):
        fail(where, f"expected {hint.__name__}, got {_name(value)}")


# ------------------------------------------------------------------------------ bytes

def encode(msg: Message) -> bytes:
    """One message (an instance of a MESSAGE_TYPES class) as the bytes of one frame."""
    kind = getattr(type(msg), "kind", None)
    if not isinstance(kind, str) or MESSAGE_TYPES.get(kind) is not type(msg):
        raise ProtocolError("internal", f"encode: expected a message, got {_name(msg)}")
    try:
        return msgpack.packb({"v": PROTOCOL_VERSION, "kind": kind, "body": _struct_to_wire(msg)},
                             use_bin_type=True)
    except Exception as exc:  # only reachable by getting round the dataclass checks
        raise ProtocolError("internal", f"encode {kind}: {_name(exc)}: {exc}") from exc


def decode(data: bytes, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Message:
    """The message in one frame's bytes; raises ProtocolError, and nothing else, when it is bad."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("bad_encoding", f"expected bytes, got {_name(data)}")
    size = memoryview(data).nbytes
    if size > max_bytes:
        raise ProtocolError("too_large", f"message of {size} bytes exceeds the limit, {max_bytes}")
    try:
        scan(data)  # counts the objects before any is built: the memory bound
        tree = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_no_ext)
        _reject_timestamps(tree)
    except ProtocolError:
        raise
    except Exception as exc:
        raise ProtocolError("bad_encoding",
                            f"not one valid msgpack object: {_name(exc)}: {exc}") from exc
    kind = ""
    try:
        kind, body = _open_envelope(tree)
        msg: Message = _struct_from_wire(body, MESSAGE_TYPES[kind], MESSAGE_TYPES[kind].__name__)
        return msg
    except ProtocolError as exc:
        exc.in_reply_to = exc.in_reply_to or kind
        raise
    except Exception as exc:  # a bug here, not the peer's fault; still answerable
        raise ProtocolError("internal", f"decoding {kind or 'a message'}: {_name(exc)}: {exc}",
                            kind) from exc


# Fixed-size msgpack types after their type byte: nil, bools, floats, ints.
_FIXED = {0xc0: 0, 0xc2: 0, 0xc3: 0, 0xca: 4, 0xcb: 8, 0xcc: 1, 0xcd: 2, 0xce: 4, 0xcf: 8,
          0xd0: 1, 0xd1: 2, 0xd2: 4, 0xd3: 8}
_SIZED = {0xc4: 1, 0xc5: 2, 0xc6: 4, 0xd9: 1, 0xda: 2, 0xdb: 4}  # bin8..32, str8..32: length bytes
_COUNTED = {0xdc: (2, 1), 0xdd: (4, 1), 0xde: (2, 2), 0xdf: (4, 2)}  # array16/32, map16/32
_EXT = {0xc7, 0xc8, 0xc9, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8}


def object_budget(size: int) -> int:
    """The most msgpack objects a message of ``size`` bytes may hold (see MAX_OBJECTS)."""
    return min(MAX_OBJECTS, MIN_OBJECTS + size // BYTES_PER_OBJECT)


def scan(data: bytes | bytearray | memoryview, max_objects: int | None = None,
         max_depth: int = MAX_DEPTH) -> int:
    """Walk one msgpack object's headers without building it; returns its object count.

    Raises ProtocolError("bad_encoding") for more than ``max_objects`` objects, nesting deeper
    than ``max_depth``, an ext type, a reserved byte or input that ends inside the object. Bin
    and str payloads are skipped by their length, so the walk costs one step per object, and
    ``msgpack.unpackb`` then builds at most ``max_objects`` of them (default: the budget of the
    data's size): a message's memory is its bytes plus at most ~100 bytes per object. Trailing
    bytes are left to the unpacker.
    """
    view = memoryview(data).cast("B")
    end, at, objects = len(view), 0, 0
    if max_objects is None:
        max_objects = object_budget(end)
    pending = [1]  # objects still to read at each open nesting level
    while pending:
        if pending[-1] == 0:
            pending.pop()
            continue
        pending[-1] -= 1
        objects += 1
        if objects > max_objects:
            raise ProtocolError("bad_encoding", f"more than {max_objects} msgpack objects in "
                                                f"one message")
        if at >= end:
            raise ProtocolError("bad_encoding", "not one valid msgpack object: the input ends "
                                                "inside it")
        byte = view[at]
        at += 1
        children = 0
        if byte <= 0x7f or byte >= 0xe0:  # fixints
            continue
        if byte <= 0x8f:
            children = 2 * (byte & 0x0f)
        elif byte <= 0x9f:
            children = byte & 0x0f
        elif byte <= 0xbf:
            at += byte & 0x1f
        elif byte in _FIXED:
            at += _FIXED[byte]
        elif byte in _SIZED:
            width = _SIZED[byte]
            at += width + int.from_bytes(view[at:at + width], "big")
        elif byte in _COUNTED:
            width, per = _COUNTED[byte]
            children = per * int.from_bytes(view[at:at + width], "big")
            at += width
        elif byte in _EXT:
            raise ProtocolError("bad_encoding", "msgpack ext types are not allowed (got ext type "
                                                f"byte 0x{byte:02x}, timestamps included)")
        else:
            raise ProtocolError("bad_encoding", f"not one valid msgpack object: reserved byte "
                                                f"0x{byte:02x}")
        if children:
            if len(pending) > max_depth:
                raise ProtocolError("bad_encoding", f"msgpack nesting deeper than {max_depth}")
            if children > max_objects:  # before the loop would count them one by one
                raise ProtocolError("bad_encoding", f"more than {max_objects} msgpack objects "
                                                    f"in one message")
            pending.append(children)
    if at > end:
        raise ProtocolError("bad_encoding", "not one valid msgpack object: the input ends inside it")
    return objects


def _no_ext(code: int, data: bytes) -> NoReturn:
    raise ProtocolError("bad_encoding", f"msgpack ext types are not allowed (got ext type {code})")


def _reject_timestamps(tree: object) -> None:
    """msgpack decodes its timestamp ext itself, without asking ext_hook: find them."""
    stack = [tree]
    while stack:  # iterative: nesting depth is the peer's choice
        node = stack.pop()
        if isinstance(node, msgpack.Timestamp):
            raise ProtocolError("bad_encoding", "msgpack ext types are not allowed (got timestamp)")
        if isinstance(node, dict):
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)


def _open_envelope(tree: object) -> tuple[str, dict[Any, Any]]:
    if not isinstance(tree, dict):
        raise ProtocolError("bad_encoding", f"envelope: expected a map, got {_name(tree)}")
    if "v" not in tree:
        raise ProtocolError("bad_encoding", "envelope: missing the version key 'v'")
    # The version comes first: a newer peer may also have changed the rest of the envelope.
    if type(tree["v"]) is not int or tree["v"] != PROTOCOL_VERSION:
        raise ProtocolError("bad_version",
                            f"expected protocol version {PROTOCOL_VERSION}, got {tree['v']!r:.40}")
    if len(tree) != 3 or not {"v", "kind", "body"} <= tree.keys():
        raise ProtocolError("bad_encoding", "envelope: expected exactly the keys 'v', 'kind', "
                            f"'body', got {sorted(f'{key!r:.40}' for key in tree)}")
    kind = tree["kind"]
    if type(kind) is not str or kind not in MESSAGE_TYPES:
        raise ProtocolError("unknown_kind",
                            f"unknown message kind {kind!r:.40}; known: {list(MESSAGE_TYPES)}")
    if not isinstance(tree["body"], dict):
        raise ProtocolError("bad_encoding",
                            f"envelope: expected body to be a map, got {_name(tree['body'])}", kind)
    return kind, tree["body"]


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """An array as its wire map; its dtype must be a value of DTYPES (the dataclasses ensure it)."""
    if a.dtype.str not in DTYPES.values():
        raise ProtocolError("internal", f"encode_array: dtype {a.dtype.str} cannot go on the wire")
    # A memoryview of the C-contiguous buffer: msgpack copies it once, into the message.
    data = memoryview(np.ascontiguousarray(a)).cast("B") if a.size else b""
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": data}


def decode_array(obj: object, where: str) -> np.ndarray:
    """A wire map as a read-only array over the received bytes (no copy)."""
    if not isinstance(obj, dict) or obj.keys() != {"dtype", "shape", "data"}:
        got = sorted(f"{key!r:.40}" for key in obj) if isinstance(obj, dict) else _name(obj)
        fail(where, f"expected an array map with keys 'dtype', 'shape', 'data', got {got}")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if type(dtype) is not str or dtype not in DTYPES.values():
        fail(f"{where}.dtype", f"expected one of {sorted(DTYPES.values())}, got {dtype!r:.40}")
    if (type(shape) is not list or len(shape) > _MAX_NDIM
            or any(type(d) is not int or not 0 <= d <= _MAX_DIM for d in shape)):
        fail(f"{where}.shape",
             f"expected a list of at most {_MAX_NDIM} non-negative ints, got {shape!r:.80}")
    if type(data) is not bytes:
        fail(f"{where}.data", f"expected bin, got {_name(data)}")
    itemsize = np.dtype(dtype).itemsize
    # numpy checks the product of the non-zero dimensions even for an empty array: an empty
    # (0, 2**32, 2**32, 2**32) would fail inside numpy ("internal") rather than here.
    if math.prod(d for d in shape if d) * itemsize > _MAX_SPAN:
        fail(f"{where}.shape",
             f"expected at most {_MAX_SPAN} bytes in all, got shape {shape!r:.80}")
    expected = math.prod(shape) * itemsize
    if len(data) != expected:
        fail(f"{where}.data",
             f"expected {expected} bytes for shape {shape} {dtype}, got {len(data)}")
    array = np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape)
    if dtype == DTYPES["bool"] and array.size and array.view(np.uint8).max() > 1:
        fail(f"{where}.data", "bool bytes must be 0 or 1")
    return array


def _struct_to_wire(obj: Any) -> dict[str, Any]:
    wire: dict[str, Any] = {}
    for name, kind, _, _ in schema(type(obj)):
        value = getattr(obj, name)
        if kind == "array":
            value = encode_array(value)
        elif kind == "shape":
            value = list(value)
        elif kind == "params":
            value = [[key, encode_array(a)] for key, a in value.items()]
        elif kind == "struct":
            value = _struct_to_wire(value)
        wire[name] = value
    return wire


def _struct_from_wire(obj: object, cls: type, where: str) -> Any:
    """Build `cls` from its wire map; scalars pass through for its own checks to judge."""
    if not isinstance(obj, dict):
        fail(where, f"expected a map, got {_name(obj)}")
    spec = schema(cls)
    names = [name for name, _, _, _ in spec]
    missing = [name for name in names if name not in obj]
    if missing:
        fail(where, f"missing field(s) {missing}")
    unknown = [f"{key!r:.40}" for key in obj if key not in names]
    if unknown:
        fail(where, f"unknown field(s) {unknown}")
    values: dict[str, Any] = {}
    for name, kind, hint, _ in spec:
        value, at = obj[name], f"{where}.{name}"
        if kind == "array":
            value = decode_array(value, at)
        elif kind == "shape":
            if type(value) is not list:
                fail(at, f"expected an array of int, got {_name(value)}")
            value = tuple(value)
        elif kind == "params":
            value = _params_from_wire(value, at)
        elif kind == "struct":
            value = _struct_from_wire(value, hint, at)
        values[name] = value
    try:
        return cls(**values)
    except ProtocolError as exc:
        if where == cls.__name__:
            raise
        # A nested struct's own checks name its class; say where in the message it sat.
        raise ProtocolError(exc.code, f"{where}: {exc.message}") from exc
    except (TypeError, ValueError) as exc:  # ArchSpec checks itself with ValueError
        raise ProtocolError("bad_field", f"{where}: {exc}") from exc


def _params_from_wire(obj: object, where: str) -> dict[str, np.ndarray]:
    if type(obj) is not list:
        fail(where, f"expected an array of [name, array] pairs, got {_name(obj)}")
    params: dict[str, np.ndarray] = {}
    for i, pair in enumerate(obj):
        if type(pair) is not list or len(pair) != 2 or type(pair[0]) is not str:
            fail(f"{where}[{i}]", f"expected a [name: str, array] pair, got {pair!r:.80}")
        if pair[0] in params:
            fail(f"{where}[{i}]", f"duplicate parameter name {pair[0]!r:.40}")
        params[pair[0]] = decode_array(pair[1], f"{where}[{pair[0]!r:.40}]")
    return params
