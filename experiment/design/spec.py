"""Experiment spec files (TOML): what an experiment runs, in a file a researcher can copy and edit.

The shipped specs are ``experiment/specs/{quick,smoke,pixels,paper}.toml``; ``--profile NAME``
runs one, ``--spec FILE`` any other. A spec names its base run config, backend, frame scale,
seeds, experts, evaluation points, the student's start, its tasks and its configurations (each
with its kind, and for ε_T-greedy its T_tran in paper frames, β0 and top-k). Every key is
checked: an unknown or mistyped one is an error that names it.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

from game.world import N_ACTIONS, TASKS

SPECS = Path(__file__).parents[1] / "specs"  # experiment/specs/, beside the rooms
KINDS = ("bootstrap", "copy_expert", "transfer", "copy_matched")
SCHEDULED = ("transfer", "copy_matched")  # the kinds that take a transfer schedule
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")  # a directory name, never a path
TOP = {"name": str, "base": str, "backend": str, "frame_scale": (int, float), "seeds": int,
       "experts": int, "eval_points": int, "student_start": str, "tasks": list,
       "configurations": list, "twins": bool, "summary": str}
OPTIONAL = ("twins", "summary")  # top-level keys a spec may leave out
CONFIGURATION = {"name": str, "label": str, "kind": str, "transfer_period": int,
                 "transfer_belief": (int, float), "top_k": int, "set": dict}
TASK = {"task": str, "role": str, "seeds": int, "configurations": list}


TWIN_SUFFIX = "_frozen"  # a frozen twin's name: its configuration's plus this


class SpecError(ValueError):
    """A spec file that cannot be an experiment; the message names the file and the key."""


def read_spec(path: Path) -> dict[str, Any]:
    """The spec at ``path`` as checked plain data (no defaults filled in beyond the tasks')."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SpecError(f"cannot read spec {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"spec {path} is not valid TOML: {exc}") from None
    _keys(path, "", data, TOP, required=tuple(k for k in TOP if k not in OPTIONAL))
    if not 0 < data["frame_scale"] <= 1 or data["seeds"] < 1 or data["experts"] < 1 or \
            data["eval_points"] < 1:
        raise SpecError(f"spec {path}: frame_scale must be in (0, 1], seeds, experts and "
                        "eval_points >= 1")
    if not NAME.fullmatch(data["name"]):
        raise SpecError(f"spec {path}: name must be letters, digits, '_', '.' or '-', got "
                        f"{data['name']!r}")
    from learner.backends import BACKENDS

    _choice(path, "backend", data["backend"], sorted(BACKENDS))
    _choice(path, "student_start", data["student_start"], ["expert", "random"])
    names = []
    for i, c in enumerate(data["configurations"]):
        where = f"configurations[{i}]."
        _keys(path, where, c, CONFIGURATION, required=("name", "label", "kind"))
        if not NAME.fullmatch(c["name"]):
            raise SpecError(f"spec {path}: {where}name must be letters, digits, '_', '.' or '-' "
                            f"(it names a directory), got {c['name']!r}")
        _choice(path, f"{where}kind", c["kind"], list(KINDS))
        transfer = ("transfer_period", "transfer_belief", "top_k")
        if c["kind"] in SCHEDULED:
            # copy_matched takes no expert action, so its top_k is optional (the paper's 3)
            needed = transfer if c["kind"] == "transfer" else transfer[:2]
            missing = [k for k in needed if k not in c]
            if missing:
                what = "an ε_T-greedy" if c["kind"] == "transfer" else \
                    "a matched-exploration (its ε follows an ε_T-greedy schedule's)"
                raise SpecError(f"spec {path}: {where[:-1]} ({c['name']}) is {what} "
                                f"configuration and needs {', '.join(missing)}")
            if c["transfer_period"] < 1 or not 0 <= c["transfer_belief"] <= 1 or \
                    not 1 <= c.get("top_k", 1) <= N_ACTIONS:
                raise SpecError(f"spec {path}: {where[:-1]}: transfer_period >= 1, "
                                f"transfer_belief in [0, 1] and top_k in [1, {N_ACTIONS}]")
        elif any(k in c for k in transfer):
            raise SpecError(f"spec {path}: {where[:-1]} ({c['name']}) is {c['kind']}: "
                            f"{', '.join(k for k in transfer if k in c)} apply to "
                            f"{' and '.join(repr(k) for k in SCHEDULED)} only")
        for key, value in c.get("set", {}).items():
            if isinstance(value, (dict, list)):
                raise SpecError(f"spec {path}: {where}set.{key} must be a number, string or "
                                f"boolean (a run-config field, e.g. learner.replay_capacity)")
        names.append(c["name"])
    if data.get("twins"):
        clash = sorted(n for n in names if n.endswith(TWIN_SUFFIX))
        if clash:
            raise SpecError(f"spec {path}: with twins = true the name(s) {clash} are reserved: "
                            f"a frozen twin is named after its configuration plus {TWIN_SUFFIX!r}")
    if len(set(names)) != len(names) or not names:
        raise SpecError(f"spec {path}: configuration names must be unique and at least one")
    for i, t in enumerate(data["tasks"]):
        where = f"tasks[{i}]."
        _keys(path, where, t, TASK, required=("task", "role"))
        _choice(path, f"{where}task", t["task"], sorted(TASKS))
        _choice(path, f"{where}role", t["role"], ["main", "sensitivity"])
        if t["role"] == "main" and ("seeds" in t or "configurations" in t):
            raise SpecError(f"spec {path}: {where[:-1]} is the main task: its seeds are the "
                            "spec's `seeds` and it runs every configuration (no seeds or "
                            "configurations keys)")
        if t.get("seeds", 1) < 1:
            raise SpecError(f"spec {path}: {where}seeds must be >= 1")
        unknown = set(t.get("configurations", names)) - set(names)
        if unknown:
            raise SpecError(f"spec {path}: {where}configurations names {sorted(unknown)}, which "
                            f"the spec does not define (it has {names})")
    if len({t["task"] for t in data["tasks"]}) != len(data["tasks"]):
        raise SpecError(f"spec {path}: each task may appear once")
    if [t["role"] for t in data["tasks"]][:1] != ["main"] or \
            [t["role"] for t in data["tasks"]].count("main") != 1:
        raise SpecError(f"spec {path}: the first task, and only it, must have role 'main'")
    return data


def _choice(path: Path, key: str, value: str, choices: list[str]) -> None:
    if value not in choices:
        raise SpecError(f"spec {path}: {key} must be one of {choices}, got {value!r}")


def _keys(path: Path, where: str, table: Any, schema: dict, required: tuple) -> None:  # type: ignore[type-arg]
    if not isinstance(table, dict):
        raise SpecError(f"spec {path}: {where[:-1] or 'the file'} must be a table")
    unknown = sorted(set(table) - set(schema))
    if unknown:
        raise SpecError(f"spec {path}: unknown key(s) {', '.join(where + k for k in unknown)}; "
                        f"known: {', '.join(schema)}")
    missing = [k for k in required if k not in table]
    if missing:
        raise SpecError(f"spec {path}: missing key(s) {', '.join(where + k for k in missing)}")
    for key, value in table.items():
        kinds = schema[key]
        if (isinstance(value, bool) and kinds is not bool) or not isinstance(value, kinds):
            want = " or ".join(k.__name__ for k in (kinds if isinstance(kinds, tuple) else (kinds,)))
            raise SpecError(f"spec {path}: {where}{key} must be a {want}, got {value!r}")


# The shipped experiments: each is its spec file, experiment/specs/NAME.toml, and the list is
# the folder's (a file added there is a profile; none is parsed for the CLI to offer it), the
# default first. numpy-dqn (quick, smoke): the same dueling double DQN (a parity test holds it to
# torch's), 1.3x torch's updates/s for the rays MLP on one CPU thread (README "Speed").
PROFILE_NAMES = tuple(sorted((path.stem for path in SPECS.glob("*.toml")),
                             key=lambda name: (name != "quick", name)))


def shipped(name: str) -> Path:
    """The shipped spec file of profile ``name``."""
    return SPECS / f"{name}.toml"


def profile_help() -> str:
    """``--profile``'s help: each shipped profile's ``summary``, from its spec file."""
    def summary(name: str) -> str:
        try:
            found = tomllib.loads(shipped(name).read_text(encoding="utf-8")).get("summary")
        except (OSError, tomllib.TOMLDecodeError):
            found = None
        return f"{name}: {found}" if isinstance(found, str) else name

    return "; ".join(summary(n) for n in PROFILE_NAMES) + \
        ". Each is a spec file, experiment/specs/PROFILE.toml."
