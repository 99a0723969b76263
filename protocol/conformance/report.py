"""What a conformance kit reports: one `Check` per rule tested, and their printed form."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Check:
    """One conformance check: its name (it starts with the PROTOCOL.md section it tests),
    whether it passed, and on failure what was seen."""

    name: str
    passed: bool
    detail: str = ""


class Report:
    """The checks of one run of a kit, in the order they were made."""

    def __init__(self) -> None:
        self.checks: list[Check] = []

    def check(self, name: str, passed: bool, detail: str = "") -> bool:
        """Record a check; returns ``passed``, so that a script can stop where it must."""
        self.checks.append(Check(name, bool(passed), detail))
        return bool(passed)


def format_checks(checks: list[Check]) -> str:
    """The checks as the kit prints them: PASS or FAIL per line (with the detail of a failure),
    then the count that pass."""
    lines = [f"{'PASS' if c.passed else 'FAIL'}  {c.name}" + (f"  ({c.detail})" if c.detail and
                                                             not c.passed else "")
             for c in checks]
    passed = sum(c.passed for c in checks)
    lines.append(f"{passed} of {len(checks)} conformance checks pass")
    return "\n".join(lines)
