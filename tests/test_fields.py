"""protocol/fields.py: the one field checker, case by case (no messages, no sockets)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from protocol.fields import (
    DTYPES, ERROR_CODES, ProtocolError, Rule, check_field, fail, hint_kind, rule, schema,
)


@dataclass(frozen=True)
class _Inner:
    x: int = rule(min=0)


@dataclass(frozen=True)
class _Sample:
    n: int = rule(min=1, max=3)
    f: float = rule()
    s: str = rule(choices=("a", "b"))
    shape: tuple[int, ...] = rule(min=1, nonempty=True)
    a: np.ndarray = rule(dtypes=("uint8",), ndim=1)
    p: dict[str, np.ndarray] = rule(dtypes=("float32",), nonempty=True)
    inner: _Inner = rule()
    d: int = rule(default=7)


def test_schema_reads_hints_and_rules_in_declaration_order() -> None:
    spec = schema(_Sample)
    assert [(name, kind) for name, kind, _, _ in spec] == [
        ("n", "int"), ("f", "float"), ("s", "str"), ("shape", "shape"), ("a", "array"),
        ("p", "params"), ("inner", "struct"), ("d", "int")]
    assert spec[0][3] == Rule(min=1, max=3) and spec[-1][3] == Rule()
    assert _Sample.__dataclass_fields__["d"].default == 7


@pytest.mark.parametrize("hint", [list, dict[str, int], tuple[str, ...], bool, bytes])
def test_a_hint_without_a_wire_form_is_a_type_error(hint: Any) -> None:
    with pytest.raises(TypeError, match="no wire form"):
        hint_kind(hint)


U8 = np.zeros(3, np.uint8)
F32 = np.zeros(2, np.float32)

ACCEPTED = [
    ("int", int, Rule(), 0),
    ("int", int, Rule(), 2**64 - 1),
    ("int", int, Rule(), -(2**63)),
    ("int", int, Rule(min=1, max=3), 3),
    ("float", float, Rule(), 3),
    ("float", float, Rule(min=0.0, max=1.0), 1.0),
    ("str", str, Rule(choices=("a", "b")), "b"),
    ("str", str, Rule(pattern=r"[a-z]{1,3}"), "abc"),
    ("str", str, Rule(), ""),
    ("shape", tuple[int, ...], Rule(min=1), (4, 84, 84)),
    ("shape", tuple[int, ...], Rule(), ()),
    ("array", np.ndarray, Rule(dtypes=("uint8",), ndim=1), U8),
    ("array", np.ndarray, Rule(), np.zeros((2, 2), np.int64)),
    ("array", np.ndarray, Rule(min=0, max=0), np.zeros(0, np.float32).reshape(0, 3)),
    ("params", dict[str, np.ndarray], Rule(nonempty=True), {"w": F32}),
    ("struct", _Inner, Rule(), _Inner(1)),
]


@pytest.mark.parametrize("kind, hint, r, value", ACCEPTED)
def test_values_that_fit_pass(kind: Any, hint: Any, r: Rule, value: Any) -> None:
    check_field("X.y", kind, hint, r, value)


REJECTED = [
    ("int", int, Rule(), True, "expected int, got bool"),
    ("int", int, Rule(), 1.0, "expected int, got float"),
    ("int", int, Rule(), 2**64, "does not fit in 64"),
    ("int", int, Rule(), -(2**63) - 1, "does not fit in 64"),
    ("int", int, Rule(min=1), 0, "expected values >= 1, got 0"),
    ("int", int, Rule(max=3), 4, "expected values <= 3, got 4"),
    ("float", float, Rule(), False, "expected float, got bool"),
    ("float", float, Rule(), float("inf"), "expected a finite float"),
    ("float", float, Rule(min=0.0), -0.5, "expected values >= 0.0"),
    ("str", str, Rule(), b"a", "expected str, got bytes"),
    ("str", str, Rule(choices=("a", "b")), "c", "expected one of \\['a', 'b'\\]"),
    ("str", str, Rule(pattern=r"[a-z]+"), "a b", "expected a string matching"),
    ("str", str, Rule(nonempty=True), "", "expected a non-empty string"),
    ("shape", tuple[int, ...], Rule(), [1, 2], "expected tuple of int, got list"),
    ("shape", tuple[int, ...], Rule(min=1), (4, 0), r"X\.y\[1\]: expected values >= 1"),
    ("shape", tuple[int, ...], Rule(nonempty=True), (), "expected a non-empty tuple"),
    ("array", np.ndarray, Rule(), [1], "expected ndarray, got list"),
    ("array", np.ndarray, Rule(dtypes=("uint8",)), F32, "expected dtype uint8, got <f4"),
    ("array", np.ndarray, Rule(), np.zeros(2, np.float64), "expected dtype uint8 or bool or"),
    ("array", np.ndarray, Rule(ndim=1), np.zeros((1, 1), np.uint8), "expected 1 dimension"),
    ("array", np.ndarray, Rule(), np.zeros((), np.uint8), "expected at least 1 dimension"),
    ("array", np.ndarray, Rule(), np.array([np.nan], np.float32), "non-finite"),
    ("array", np.ndarray, Rule(max=1), np.array([0, 2], np.uint8), "expected values <= 1, got 2"),
    ("params", dict[str, np.ndarray], Rule(nonempty=True), {}, "non-empty dict"),
    ("params", dict[str, np.ndarray], Rule(), [("w", F32)], "non-empty dict"),
    ("params", dict[str, np.ndarray], Rule(), {1: F32}, "expected str names, got int"),
    ("params", dict[str, np.ndarray], Rule(dtypes=("float32",)), {"w": U8},
     r"X\.y\['w'\]: expected dtype float32"),
    ("struct", _Inner, Rule(), {"x": 1}, "expected _Inner, got dict"),
]


@pytest.mark.parametrize("kind, hint, r, value, says", REJECTED)
def test_values_that_do_not_fit_are_bad_fields_naming_the_field(kind: Any, hint: Any, r: Rule,
                                                                 value: Any, says: str) -> None:
    with pytest.raises(ProtocolError, match=says) as info:
        check_field("X.y", kind, hint, r, value)
    assert info.value.code == "bad_field" and info.value.message.startswith("X.y")


def test_protocol_error_codes_are_a_closed_set_and_survive_pickling() -> None:
    import pickle

    with pytest.raises(ValueError, match="ProtocolError.code"):
        ProtocolError("no_such_code", "x")
    for code in ERROR_CODES:
        exc = pickle.loads(pickle.dumps(ProtocolError(code, "what", "hello")))
        assert (exc.code, exc.message, exc.in_reply_to, str(exc)) == (
            code, "what", "hello", f"[{code}] what")
    with pytest.raises(ProtocolError, match=r"^\[bad_field\] A\.b: wrong$"):
        fail("A.b", "wrong")


def test_each_wire_dtype_is_its_numpy_dtype_little_endian() -> None:
    for name, wire in DTYPES.items():
        assert np.dtype(wire) == np.dtype(name) and wire[0] in "<|", (name, wire)
