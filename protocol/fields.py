"""Field rules: what every value on the wire must be, and the error that says it is not.

The first layer of the protocol (PROTOCOL.md sections 3 and 4); everything else builds on it:

- the vocabulary: ``PROTOCOL_VERSION`` (the envelope's ``v``), ``ERROR_CODES`` (an Error's
  ``code``), ``DTYPES`` (the only array dtypes), ``DEFAULT_MAX_MESSAGE_BYTES`` (the size limit);
- ``ProtocolError(code, message, in_reply_to)``: every fault a peer can cause, as one exception
  a receiver turns into an Error reply and goes on;
- a field's ``Rule`` and ``check_field``, the one checker every wire dataclass runs on
  construction (``protocol.messages``), so that a bad message can be neither built nor decoded;
  ``optional``: the fields added without a new version (``Rule.since``) and their defaults;
- ``Struct``, the base of every wire dataclass: checked on construction, equal by value;
- ``printable``: peer text made safe to print.

A field's type hint says what kind of value it is (``hint_kind``); its ``Rule``, kept in the
dataclass field's metadata by ``rule(...)``, says what more it must satisfy:

=========================  ====================================================================
type hint                  check_field accepts
=========================  ====================================================================
int                        an int (never a bool) within 64 bits and the Rule's min/max
float                      a finite int or float (never a bool) within min/max
str                        a str in ``choices``, fully matching ``pattern``, non-empty if
                           ``nonempty`` (each when the Rule sets it)
tuple[int, ...]            a tuple of such ints, non-empty if ``nonempty``
np.ndarray                 dtype one of ``dtypes`` (DTYPES names; all if empty), ``ndim``
                           dimensions (else at least 1), finite if float, values in min/max
dict[str, np.ndarray]      a dict of str -> such arrays, non-empty if ``nonempty``
a dataclass                an instance of it (which has checked itself)
=========================  ====================================================================

A violation raises ``ProtocolError("bad_field", "Where.field: expected ..., got ...")``.
"""

from __future__ import annotations

import functools
import math
import re
import typing
import unicodedata
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Literal, NoReturn

import numpy as np

PROTOCOL_VERSION = 2  # 2: resume fields in Hello, Welcome and Ack
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # [bytes] checked before unpacking
DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"  # where a learner binds and a game connects unless told
ERROR_CODES = ("bad_encoding", "bad_version", "unknown_kind", "bad_field", "too_large",
               "mismatch", "out_of_order", "internal")
DTYPES = {"uint8": "|u1", "bool": "|b1", "float32": "<f4", "int64": "<i8"}
"""The only array dtypes on the wire: numpy name -> wire ``dtype.str`` (little-endian)."""
_INT_RANGE = (-(2**63), 2**64 - 1)  # what a msgpack int can carry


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
    """Raise ProtocolError("bad_field") for ``where`` (``Class.field``): ``what`` was wrong."""
    raise ProtocolError("bad_field", f"{where}: {what}")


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
    # An optional field (PROTOCOL.md section 10): (version, revision) that added it, e.g. (2, 1)
    # for "2.1"; None: a field of its version from the start, always on the wire.
    since: tuple[int, int] | None = None


_NO_DEFAULT: Any = object()


def rule(default: Any = _NO_DEFAULT, **constraints: Any) -> Any:
    """A dataclass field carrying a Rule (typed Any so it can stand in for any field type).

    Without ``since``, ``default`` only spares Python callers a keyword: the field is always on
    the wire. With ``since`` the field is optional: added without a new version, it needs a
    scalar default that means what a peer without the field meant; a sender leaves it out at
    its default and a receiver takes the default for one that is missing (``optional``).
    """
    since = constraints.get("since")
    if since is not None:
        if (type(since) is not tuple or len(since) != 2 or not all(type(n) is int for n in since)
                or since[0] > PROTOCOL_VERSION or since[1] < 1):
            raise TypeError(f"rule: since must be (version <= {PROTOCOL_VERSION}, revision >= 1),"
                            f" got {since!r}")
        if type(default) not in (int, float, str):
            raise TypeError(f"rule: an optional field (since {since}) needs an int, float or str "
                            f"default, got {default!r}")
    if default is _NO_DEFAULT:
        return field(metadata={"rule": Rule(**constraints)})
    return field(default=default, metadata={"rule": Rule(**constraints)})


@functools.cache
def optional(cls: type) -> dict[str, Any]:
    """name -> default of each optional field of a wire dataclass (its Rule has ``since``)."""
    return {f.name: f.default for f in fields(cls) if f.metadata.get("rule", Rule()).since}


def at_default(value: Any, default: Any) -> bool:
    """An optional field's value is its default, so that a sender leaves it out."""
    return type(value) is type(default) and value == default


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


def type_name(value: object) -> str:
    """What a bad value was, for an error message: its type's name."""
    return type(value).__name__


def _bounds(where: str, r: Rule, low: float, high: float) -> None:
    if r.min is not None and low < r.min:
        fail(where, f"expected values >= {r.min}, got {low}")
    if r.max is not None and high > r.max:
        fail(where, f"expected values <= {r.max}, got {high}")


def _check_int(where: str, r: Rule, value: object) -> None:
    if type(value) is not int:  # bool is an int subclass in Python, never on this wire
        fail(where, f"expected int, got {type_name(value)}")
    if not _INT_RANGE[0] <= value <= _INT_RANGE[1]:
        fail(where, f"int of {value.bit_length()} bits does not fit in 64")
    _bounds(where, r, value, value)


def _check_array(where: str, r: Rule, value: object) -> None:
    if not isinstance(value, np.ndarray):
        fail(where, f"expected ndarray, got {type_name(value)}")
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
            fail(where, f"expected float, got {type_name(value)}")
        if not math.isfinite(value):
            fail(where, f"expected a finite float, got {value}")
        _bounds(where, r, value, value)
    elif kind == "str":
        if type(value) is not str:
            fail(where, f"expected str, got {type_name(value)}")
        if r.choices and value not in r.choices:
            fail(where, f"expected one of {list(r.choices)}, got {value!r:.80}")
        if r.pattern and not re.fullmatch(r.pattern, value):
            fail(where, f"expected a string matching {r.pattern}, got {value!r:.80}")
        if r.nonempty and not value:
            fail(where, "expected a non-empty string")
    elif kind == "shape":
        if type(value) is not tuple:
            fail(where, f"expected tuple of int, got {type_name(value)}")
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
                fail(where, f"expected str names, got {type_name(name)}")
            _check_array(f"{where}[{name!r}]", r, array)
    elif not isinstance(value, hint):
        fail(where, f"expected {hint.__name__}, got {type_name(value)}")


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and bool(np.array_equal(a, b)))
    if isinstance(a, dict) and isinstance(b, dict):  # params: the order is part of the layout
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    return a == b


class Struct:
    """Base of every wire dataclass: checked on construction, equal by value (arrays included)."""

    def __post_init__(self) -> None:
        cls = type(self).__name__
        for name, kind, hint, r in schema(type(self)):
            check_field(f"{cls}.{name}", kind, hint, r, getattr(self, name))
        self._invariants()

    def _invariants(self) -> None:
        """Cross-field rules; a subclass overrides this."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        names = [f.name for f in fields(self)]  # type: ignore[arg-type]
        return all(_same(getattr(self, name), getattr(other, name)) for name in names)

    __hash__ = None  # type: ignore[assignment]  # holds arrays
