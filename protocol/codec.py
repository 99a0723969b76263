"""The codec: a message as the bytes of one msgpack frame, and those bytes back as a message.

Envelope ``{"v": PROTOCOL_VERSION, "kind": str, "body": map}``; ``kind`` names a class of
``protocol.messages.MESSAGE_TYPES`` and the body has exactly that message's fields, in order,
but an optional one (``protocol.fields.optional``, PROTOCOL.md section 10) at its default: the
encoder leaves it out (``on_wire``) and the decoder takes its default when it is missing. A
field's wire form follows its type hint (``protocol.fields.hint_kind``):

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

Decoding builds each message through its own constructor, so the field rules
(``protocol.fields``) judge every value. ``decode`` rejects input over ``max_bytes`` before
unpacking, counts its objects before any is built (``scan``: the memory bound), and every fault,
a decoder bug included (code "internal"), comes out as a ``ProtocolError``, so a server can answer
and go on. Decoded arrays are read-only views of the received bytes. No pickle, no msgpack ext
types.
"""

from __future__ import annotations

import math
from typing import Any, NoReturn

import msgpack
import numpy as np

from protocol.fields import (
    DEFAULT_MAX_MESSAGE_BYTES,
    DTYPES,
    PROTOCOL_VERSION,
    ProtocolError,
    at_default,
    fail,
    optional,
    schema,
    type_name,
)
from protocol.messages import MESSAGE_TYPES, Message

MAX_OBJECTS = 65_536
"""Most msgpack objects (maps, arrays, strings, numbers, ...) one message may hold, and a message
of ``size`` bytes at most ``object_budget(size)``: 1,024 plus one per 16 bytes. A decoded object
costs up to ~100 bytes of Python memory however few bytes it took, so the budget bounds what a
message decodes into at a small multiple of its bytes. Real messages hold far fewer: a Transitions
batch ~60 objects in kilobytes, the Weights of a deep MLP ~13 per parameter in ~40 bytes each."""
MIN_OBJECTS, BYTES_PER_OBJECT = 1_024, 16
MAX_DEPTH = 32
"""Deepest nesting of maps and arrays in a message (ours reach 6)."""
_MAX_NDIM = 32    # numpy's own limit is 64; no message comes close
_MAX_DIM = 2**32  # per dimension; _MAX_SPAN bounds their product
_MAX_SPAN = np.iinfo(np.intp).max  # [bytes] numpy refuses larger shapes, even empty ones


def wire_structs() -> list[type]:
    """Every wire dataclass, each once: the messages in MESSAGE_TYPES order, then the structs
    nested in them (EnvSpec, ArchSpec, Weights)."""
    found, todo = [], list(MESSAGE_TYPES.values())
    while todo:
        cls = todo.pop(0)
        if cls not in found:
            found.append(cls)
            todo += [hint for _, kind, hint, _ in schema(cls) if kind == "struct"]
    return found


PROTOCOL_REVISION = max((r.since[1] for cls in wire_structs() for *_, r in schema(cls)
                         if r.since and r.since[0] == PROTOCOL_VERSION), default=0)
"""The revision of PROTOCOL_VERSION this code speaks: the newest optional field's ``since``
(PROTOCOL.md section 10); 0 while the version has none. It never goes on the wire."""


def encode(msg: Message) -> bytes:
    """One message (an instance of a MESSAGE_TYPES class) as the bytes of one frame."""
    kind = getattr(type(msg), "kind", None)
    if not isinstance(kind, str) or MESSAGE_TYPES.get(kind) is not type(msg):
        raise ProtocolError("internal", f"encode: expected a message, got {type_name(msg)}")
    try:
        return msgpack.packb({"v": PROTOCOL_VERSION, "kind": kind, "body": _struct_to_wire(msg)},
                             use_bin_type=True)
    except Exception as exc:  # only reachable by getting round the dataclass checks
        raise ProtocolError("internal", f"encode {kind}: {type_name(exc)}: {exc}") from exc


def decode(data: bytes, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Message:
    """The message in one frame's bytes; raises ProtocolError, and nothing else, when it is bad."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("bad_encoding", f"expected bytes, got {type_name(data)}")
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
                            f"not one valid msgpack object: {type_name(exc)}: {exc}") from exc
    kind = ""
    try:
        kind, body = _open_envelope(tree)
        msg: Message = _struct_from_wire(body, MESSAGE_TYPES[kind], MESSAGE_TYPES[kind].__name__)
        return msg
    except ProtocolError as exc:
        exc.in_reply_to = exc.in_reply_to or kind
        raise
    except Exception as exc:  # a bug here, not the peer's fault; still answerable
        raise ProtocolError("internal",
                            f"decoding {kind or 'a message'}: {type_name(exc)}: {exc}",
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
        raise ProtocolError("bad_encoding", f"envelope: expected a map, got {type_name(tree)}")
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
        raise ProtocolError("bad_encoding", "envelope: expected body to be a map, got "
                            f"{type_name(tree['body'])}", kind)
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
        got = sorted(f"{key!r:.40}" for key in obj) if isinstance(obj, dict) else type_name(obj)
        fail(where, f"expected an array map with keys 'dtype', 'shape', 'data', got {got}")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if type(dtype) is not str or dtype not in DTYPES.values():
        fail(f"{where}.dtype", f"expected one of {sorted(DTYPES.values())}, got {dtype!r:.40}")
    if (type(shape) is not list or len(shape) > _MAX_NDIM
            or any(type(d) is not int or not 0 <= d <= _MAX_DIM for d in shape)):
        fail(f"{where}.shape",
             f"expected a list of at most {_MAX_NDIM} non-negative ints, got {shape!r:.80}")
    if type(data) is not bytes:
        fail(f"{where}.data", f"expected bin, got {type_name(data)}")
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


def on_wire(obj: Any) -> list[str]:
    """The names of ``obj``'s fields that go on the wire, in order: every field but an optional
    one at its default (PROTOCOL.md section 10), which the sender leaves out."""
    defaults = optional(type(obj))
    return [name for name, _, _, _ in schema(type(obj))
            if name not in defaults or not at_default(getattr(obj, name), defaults[name])]


def _struct_to_wire(obj: Any) -> dict[str, Any]:
    wire: dict[str, Any] = {}
    sent = on_wire(obj)
    for name, kind, _, _ in schema(type(obj)):
        if name not in sent:
            continue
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
        fail(where, f"expected a map, got {type_name(obj)}")
    spec, defaults = schema(cls), optional(cls)
    names = [name for name, _, _, _ in spec]
    # An optional field may be missing: its default (the dataclass's own) stands for it.
    missing = [name for name in names if name not in obj and name not in defaults]
    if missing:
        fail(where, f"missing field(s) {missing}")
    unknown = [f"{key!r:.40}" for key in obj if key not in names]
    if unknown:
        fail(where, f"unknown field(s) {unknown}")
    values: dict[str, Any] = {}
    for name, kind, hint, _ in spec:
        if name not in obj:
            continue
        value, at = obj[name], f"{where}.{name}"
        if kind == "array":
            value = decode_array(value, at)
        elif kind == "shape":
            if type(value) is not list:
                fail(at, f"expected an array of int, got {type_name(value)}")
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
        fail(where, f"expected an array of [name, array] pairs, got {type_name(obj)}")
    params: dict[str, np.ndarray] = {}
    for i, pair in enumerate(obj):
        if type(pair) is not list or len(pair) != 2 or type(pair[0]) is not str:
            fail(f"{where}[{i}]", f"expected a [name: str, array] pair, got {pair!r:.80}")
        if pair[0] in params:
            fail(f"{where}[{i}]", f"duplicate parameter name {pair[0]!r:.40}")
        params[pair[0]] = decode_array(pair[1], f"{where}[{pair[0]!r:.40}]")
    return params
