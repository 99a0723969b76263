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


def later_fields() -> dict[str, str]:
    """Every config field marked "later" (left out of the config hash at its default): dotted
    path -> its default as config.json writes it."""
    import dataclasses
    import json

    from experiment.design.config import quick_profile, to_dict

    found: dict[str, str] = {}

    def walk(obj: object, path: str) -> None:
        for f in dataclasses.fields(obj):  # type: ignore[arg-type]
            if f.metadata.get("later"):
                default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
                found[path + f.name] = json.dumps(to_dict(default))
            elif dataclasses.is_dataclass(getattr(obj, f.name)):
                walk(getattr(obj, f.name), f"{path}{f.name}.")

    walk(quick_profile(), "")
    return found


def test_the_config_hash_row_lists_every_later_field_with_its_default() -> None:
    row = next(line for line in section(4).splitlines() if line.startswith("| `config_hash`"))
    listed = dict(re.findall(r"`([a-z_]+(?:\.[a-z_]+)+)` = `([^`]+)`", row))
    assert listed == later_fields()
    assert "acting.explore_matched" in listed  # game/config.py's, not only the learner's


def test_the_timeouts_in_the_document_are_the_code_s() -> None:
    from experiment.design.config import quick_profile
    from experiment.runs.keys import KEYS_WAIT
    from experiment.runs.run import reply_timeout
    from game.client import HANDSHAKE_WAIT
    from game.uplink import LIVENESS, WAIT_NOTICE
    from protocol.gate import ADMIT_DEADLINE, PENDING_CAP

    config = quick_profile()
    peer, idle = reply_timeout(config), config.learner.idle_timeout
    table = " ".join(section(9).split())
    assert f"`handshake_timeout` ({HANDSHAKE_WAIT:g} s" in table
    assert f"`peer_timeout` ({peer:g} s: twice the run's `learner.idle_timeout`" in table
    assert peer == 2 * idle and f"`idle_timeout` ({idle:g} s)" in table
    assert f"waiting up to {peer:g} s" in table  # what the game prints (game/uplink.py)
    assert f"{LIVENESS:g} s, or a quarter of `peer_timeout`" in table
    assert f"within **{ADMIT_DEADLINE:g} s**" in table and f"at most **{PENDING_CAP}**" in table
    start = " ".join(section(5).split())
    assert f"(default {HANDSHAKE_WAIT:g} s," in start and f"every {WAIT_NOTICE:g} s" in start
    assert f"waiting up to {KEYS_WAIT:g} s for a learner" in " ".join(section(2).split())
    assert (f"game: {HANDSHAKE_WAIT:g} s for the first Welcome, 2 × `learner.idle_timeout` "
            f"({peer:g} s)") in FLAT


def test_section_13_counts_what_the_vectors_and_the_kits_hold() -> None:
    from protocol.conformance import game_check_count, learner_check_count
    from protocol.vectors import invalid_frames, valid_messages

    text = " ".join(section(13).split())
    assert f"of each kind ({len(valid_messages())} in all)" in text
    assert f"`invalid.json`: {len(invalid_frames())} invalid frames" in text
    one, two = learner_check_count(1), learner_check_count(2)
    assert f"| learner, one game (either mode) | {one} | {len(invalid_frames())} invalid" in text
    assert learner_check_count(1, "async") == one
    g = 5  # any number of games: 51 + g
    assert learner_check_count(g) - g == two - 2 and f"| {two - 2} + g |" in text
    assert f"({two} for two)" in text
    assert f"| learner, g ≥ 2 games, async | {learner_check_count(g, 'async')} |" in text
    assert one - learner_check_count(1, weight_period=1) == 2 and "| 2 fewer |" in text
    assert f"| game | {game_check_count()} | 10, and 2" in text
    assert f"({game_check_count(restart=False)} with `restart=False`)" in text
