"""Resumable learner states: everything a killed learner needs to go on as if it had not died.

A state file ``RUN_DIR/state/state-FFFFFFFFFFFF.safetensors`` (F: frames of all games processed)
holds, as arrays:

    backend/<key>           online and target weights, Adam moments and steps (`state_dict()`)
    replay/<game>/<key>     each game's replay shard (`FrameReplay.state_dict()`)
    snapshot/<v>/<name>     the weight snapshots a game may still ask for (GetWeights v)

and, in the safetensors metadata, ``format`` (FORMAT), ``digest`` (SHA-256 over ``state`` and
every array's name, dtype, shape and bytes, so a flipped bit is caught, not only a truncation)
and ``state``:
JSON with the counters (frames, updates, errors), each game's stream (transitions processed,
whether its episode is open, whether it has finished), the episode log's open episodes and recent
outcomes, the sampling generator's state, the run id, backend and config hash, and the byte length
of ``episodes.jsonl`` and ``learner_metrics.jsonl`` when the state was taken (a resumed learner
cuts them back there, so that nothing is counted twice). No pickle: arrays and JSON only.

Writes are atomic (``protocol.checkpoint.write_safetensors``: a temporary file in the same
directory, fsync, rename, fsync of the directory).
The newest ``keep`` states are kept, so when the newest one is damaged the one before is intact.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError, safe_open
from protocol.checkpoint import (
    CheckpointError, DiskFault, disk_fault, foreign_entries, read_safetensors,
    write_safetensors,
)

FORMAT = "trl-learner-state-1"
STATE_DIR = "state"
_NAME = re.compile(r"state-(\d{12})\.safetensors")


def state_dir(run_dir: Path) -> Path:
    return Path(run_dir) / STATE_DIR


def list_states(run_dir: Path) -> list[Path]:
    """The run's state files, oldest first (temporary files of an interrupted write excluded)."""
    folder = state_dir(run_dir)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if _NAME.fullmatch(p.name))


def _digest(arrays: Mapping[str, np.ndarray], text: str) -> str:
    h = hashlib.sha256(text.encode())
    for key in sorted(arrays):
        a = np.require(arrays[key], requirements="C")
        h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.data if a.size else b"")
    return h.hexdigest()


def save_state(run_dir: Path, frames: int, arrays: Mapping[str, np.ndarray],
               state: Mapping[str, Any], keep: int = 2) -> Path:
    """Write a state atomically, then delete all but the newest ``keep``; returns its path."""
    folder = state_dir(run_dir)
    path = folder / f"state-{frames:012d}.safetensors"
    tensors = {k: np.require(v, requirements="C") for k, v in arrays.items()}  # keeps 0-d
    text = json.dumps(dict(state))
    meta = {"format": FORMAT, "digest": _digest(tensors, text), "state": text}
    try:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            for stale in folder.glob(".state-*.tmp-*"):  # left by a learner killed mid-write
                stale.unlink(missing_ok=True)
        except OSError as exc:
            raise disk_fault(path, exc) from None
        write_safetensors(path, tensors, meta)
    except DiskFault as exc:
        try:
            kept = list_states(run_dir)
            intact = (f"the newest state on disk, {kept[-1].name}, is intact: after freeing, go "
                      f"on with --resume") if kept else "no earlier state was written"
        except OSError:  # even listing fails (EMFILE): what is on disk was not touched
            intact = "the states already on disk are untouched: after freeing, go on with --resume"
        raise DiskFault(f"learner state: {exc}; {intact}") from None
    for old in list_states(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load_state(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, state) of a state file; CheckpointError naming the file if it is unusable."""
    arrays, meta = read_safetensors(path, "learner state")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a {FORMAT} file (format {meta.get('format')!r})")
    if _digest(arrays, meta.get("state", "")) != meta.get("digest"):
        raise CheckpointError(f"learner state {path} is corrupt: its contents do not match the "
                              "digest written with them")
    try:
        state = json.loads(meta["state"])
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f"learner state {path} has bad metadata: {exc}") from None
    return arrays, state


def refuse_unwritable(run_dir: Path) -> None:
    """CheckpointError, before anything starts, if ``run_dir`` (or, while it does not exist,
    the nearest directory above it) cannot be written: read-only, not ours, or under a file."""
    import os
    import tempfile

    run_dir = Path(run_dir)
    where = run_dir
    while not where.exists() and where != where.parent:
        where = where.parent
    if not where.is_dir():
        raise CheckpointError(f"cannot make run directory {run_dir}: {where} is a file")
    try:
        with tempfile.TemporaryFile(dir=where):
            pass
    except OSError as exc:
        reason = os.strerror(exc.errno) if exc.errno else str(exc)
        raise CheckpointError(f"run directory {run_dir} cannot be written ({where}: {reason}): "
                              "choose a writable one; nothing was started") from None


def refuse_new_run(run_dir: Path, resume: str) -> None:
    """CheckpointError if a new run must not start in ``run_dir``: it holds files that no run
    writes, an earlier learner's states (``resume`` is the command that goes on from them), or a
    finished run, or cannot be written. Checked before anything is written there."""
    run_dir = Path(run_dir)
    refuse_unwritable(run_dir)
    foreign = foreign_entries(run_dir) if run_dir.is_dir() else []
    if foreign:
        raise CheckpointError(f"{run_dir} is not a run directory (it holds "
                              f"{', '.join(foreign[:5])}): choose another run directory; "
                              "nothing was written")
    if list_states(run_dir):
        raise CheckpointError(f"{state_dir(run_dir)} holds the states of an earlier learner: go "
                              f"on from them with {resume} {run_dir}, or choose another run "
                              "directory")
    if (run_dir / "learner_summary.json").is_file():
        raise CheckpointError(f"{run_dir} holds a finished run: choose another run directory "
                              "(or delete this one yourself); nothing was written")


SUMMARY = "learner_summary.json"


def completion(frames: int, budget: int | None, games_finished: int, refused: str,
               resume: str) -> dict[str, Any]:
    """The summary's word on whether a run got its budget: ``{"complete": True}``, or
    ``complete`` False with ``incomplete`` (why, one line) and ``resume`` (the command that goes
    on). Incomplete: fewer frames than ``budget`` (all games together; None: unknown), or no
    game finished (its only game refused or gone)."""
    why = []
    if budget is not None and frames < budget:
        why.append(f"{frames:,} of its {budget:,} frames")
    if games_finished == 0:
        why.append("no game finished" + (f" (a handshake was refused: {refused})"
                                         if refused else ""))
    if not why:
        return {"complete": True}
    return {"complete": False, "incomplete": "; ".join(why), "resume": resume}


def finished_run(run_dir: Path) -> dict[str, Any] | None:
    """The summary of a run that finished with its budget, or None (no summary, an incomplete
    one, or one that cannot be read: then a resume may go on). A summary written before
    ``complete`` existed counts as complete."""
    try:
        summary = json.loads((Path(run_dir) / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or summary.get("complete", True) is not True:
        return None
    return summary


def refuse_links_outside(run_dir: Path) -> None:
    """CheckpointError if an entry of ``run_dir`` (or of its folders) is a symbolic link that
    leads outside it: a learner truncates, rewrites and deletes its files, which must not reach
    through a link to a file that is not the run's."""
    import os

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return
    home = os.path.realpath(run_dir)
    for top, dirs, files in os.walk(run_dir):  # links to folders are not followed, but checked
        for name in (*dirs, *files):
            path = Path(top) / name
            if not path.is_symlink():
                continue
            target = os.path.realpath(path)
            if os.path.commonpath([home, target]) != home:
                raise CheckpointError(f"{path} is a symbolic link to {target}, outside the run "
                                      "directory: a run's files must be its own; replace it "
                                      "with a copy; nothing was changed")


def refuse_start(run_dir: Path, resume: bool) -> None:
    """CheckpointError where a learner must not start, checked before anything is written: a
    new run over another's files (``refuse_new_run``), or a resume of a directory that cannot be
    written or holds a finished run; and, either way, links that lead outside it."""
    refuse_links_outside(run_dir)
    if resume:
        refuse_unwritable(run_dir)
        refuse_finished(run_dir)
    else:
        refuse_new_run(run_dir, "launch.py learner --resume")


def refuse_finished(run_dir: Path) -> None:
    """CheckpointError for a resume of a run that is complete: nothing is left to do, and a
    resume would rewrite its final network, state and logs."""
    summary = finished_run(run_dir)
    if summary is not None:
        frames = summary.get("frames")
        raise CheckpointError(f"{run_dir} holds a finished run"
                              f"{f' ({frames:,} frames)' if isinstance(frames, int) else ''}: "
                              "there is nothing to resume; nothing was changed")


def latest_state(run_dir: Path) -> tuple[Path, dict[str, np.ndarray], dict[str, Any]]:
    """The newest state of ``run_dir``, loaded; a clear CheckpointError when there is none or
    when the newest is damaged (the message names it and the previous one, if that is intact)."""
    states = list_states(run_dir)
    if not states:
        raise CheckpointError(f"no learner state in {state_dir(run_dir)} to resume from (the "
                              "learner writes one every LearnerConfig.state_period frames); "
                              "start it again without --resume: running games send everything "
                              "again from transition 0")
    try:
        return (states[-1], *load_state(states[-1]))
    except CheckpointError as exc:
        hint = ""
        for previous in reversed(states[:-1]):
            try:
                load_state(previous)
            except CheckpointError:
                continue
            hint = (f"; the previous state {previous} is intact: move {states[-1].name} away to "
                    "resume from it (running games still hold what it needs)")
            break
        raise CheckpointError(f"{exc}{hint}") from None


def peek(run_dir: Path) -> dict[str, Any]:
    """The JSON part of the newest state without loading its arrays ({} if none is readable)."""
    states = list_states(run_dir)
    try:
        with safe_open(str(states[-1]), framework="numpy") as f:
            return dict(json.loads((f.metadata() or {})["state"]))
    except (IndexError, KeyError, ValueError, OSError, SafetensorError):
        return {}


def split(arrays: Mapping[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    """The arrays under ``prefix/``, with the prefix removed."""
    n = len(prefix) + 1
    return {k[n:]: v for k, v in arrays.items() if k.startswith(prefix + "/")}


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    return dict(rng.bit_generator.state)


def set_rng_state(rng: np.random.Generator, state: Mapping[str, Any]) -> None:
    rng.bit_generator.state = dict(state)
