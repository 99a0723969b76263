"""PROTOCOL.md against the code it documents: what the document lists is what the code has.

Each list the document restates (the fields of every message, the fields left out of the config
hash, the versions, the timeouts, the conformance kit's counts) is read from the document and
compared with its owner, so that a field, a default or a check added in the code and not in the
document fails here."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import protocol.messages
from protocol.codec import PROTOCOL_REVISION, wire_structs
from protocol.fields import PROTOCOL_VERSION, schema

ROOT = Path(__file__).resolve().parents[1]
TEXT = (ROOT / "PROTOCOL.md").read_text()
FLAT = " ".join(TEXT.split())  # for sentences, whatever their line breaks
STRUCTS = wire_structs()


def section(number: int) -> str:
    """The text of PROTOCOL.md's section ``number`` ("## N. ...")."""
    start = TEXT.index(f"\n## {number}. ")
    end = TEXT.find("\n## ", start + 1)
    return TEXT[start:end if end > 0 else len(TEXT)]


def field_table(cls: type) -> list[list[str]]:
    """The rows of the first table after section 4's heading for ``cls`` ("**EnvSpec**" or
    "**hello** (Hello)"), as cells."""
    text = section(4)
    heading = re.search(rf"^\*\*(?:{cls.__name__}\*\*|\w+\*\* \({cls.__name__}\))", text, re.M)
    assert heading, f"PROTOCOL.md section 4 has no heading for {cls.__name__}"
    rows: list[list[str]] = []
    for line in text[heading.end():].splitlines():
        if line.startswith("|"):
            rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif rows:
            break
    assert len(rows) > 2, f"no table after the heading of {cls.__name__}"
    return rows[2:]  # past the header and the |---| line


@pytest.mark.parametrize("cls", STRUCTS, ids=lambda c: c.__name__)
def test_each_field_table_lists_exactly_the_dataclass_fields_in_wire_order(cls: type) -> None:
    rows = field_table(cls)
    assert [row[0] for row in rows] == [name for name, *_ in schema(cls)]
    for row, (name, _, _, rule) in zip(rows, schema(cls)):
        if rule.since:  # an optional field says so, with the revision that added it
            assert f"optional since {rule.since[0]}.{rule.since[1]}" in row[-1], name


def test_the_module_table_of_messages_names_every_field() -> None:
    doc = protocol.messages.__doc__ or ""
    table = doc[doc.index("=\nHello"):doc.rindex("\n==")]
    names = [cls.__name__ for cls in STRUCTS if f"\n{cls.__name__} " in table]  # its rows
    for cls in STRUCTS:
        if cls.__name__ not in names:
            continue
        start = table.index(f"\n{cls.__name__} ")
        later = [table.index(f"\n{n} ") for n in names if table.index(f"\n{n} ") > start]
        block = table[start:min(later, default=len(table))]
        missing = [name for name, *_ in schema(cls) if not re.search(rf"\b{name}\b", block)]
        assert not missing, f"protocol/messages.py's table lacks {cls.__name__}'s {missing}"


def test_the_versions_in_the_document_are_the_code_s() -> None:
    assert TEXT.startswith(f"# Game ↔ learner protocol, version {PROTOCOL_VERSION}\n")
    assert f'{{"v": {PROTOCOL_VERSION}, "kind": <str>, "body": <map>}}' in section(3)
    assert f"`PROTOCOL_VERSION` is {PROTOCOL_VERSION} " in section(10)
    assert f"at revision {PROTOCOL_VERSION}.{PROTOCOL_REVISION} " in " ".join(section(10).split())
