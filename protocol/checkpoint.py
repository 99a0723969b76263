"""Network checkpoints: safetensors files (no pickle) with what it takes to rebuild the network.

The protocol owns them, like the parameter layout they store, so that the game (an expert to
follow), the learner (a student to initialise) and tools all read them with numpy alone.

A file holds the float32 parameters under their protocol names (``protocol.models``) and string
metadata: ``arch`` (the ArchSpec as JSON), ``format`` (``trl-weights-1``) and whatever the writer
adds (version, config hash, task, observation mode, run id). numpy only, so the game process can
read an expert or a final network without torch. Writes are atomic (temporary file, fsync, rename).
"""

from __future__ import annotations

import errno
import json
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from safetensors import SafetensorError, safe_open
from safetensors.numpy import save_file

from protocol.models import ArchSpec, param_shapes

FORMAT = "trl-weights-1"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used, with the file's name and the reason."""


def arch_to_json(arch: ArchSpec) -> str:
    return json.dumps({"name": arch.name, "in_shape": list(arch.in_shape),
                       "n_actions": arch.n_actions, "hidden": list(arch.hidden)})


def arch_from_json(text: str) -> ArchSpec:
    d = json.loads(text)
    return ArchSpec(name=d["name"], in_shape=tuple(d["in_shape"]), n_actions=d["n_actions"],
                    hidden=tuple(d["hidden"]))


class DiskFault(CheckpointError):
    """A file could not be written (no space, too many open files, read-only, ...); what was on
    disk before is untouched."""


_WHAT_TO_DO = {
    errno.ENOSPC: "no space left on the device: free some there",
    errno.EDQUOT: "the disk quota is exhausted: free some of it",
    errno.EMFILE: "too many open files in this process: close connections to it or raise its "
                  "limit (ulimit -n)",
    errno.ENFILE: "too many open files on this machine: close some",
    errno.EROFS: "the file system is read-only: choose a writable directory",
    errno.EACCES: "permission denied: choose a directory this user may write",
    errno.EPERM: "permission denied: choose a directory this user may write",
}


def disk_fault(path: Path, exc: BaseException, nbytes: int = 0) -> DiskFault:
    """A one-line DiskFault for a failed write of ``path`` (an OSError or safetensors' own)."""
    code = getattr(exc, "errno", None)
    if code is None:  # safetensors reports "... (os error 28)"
        found = re.search(r"os error (\d+)", str(exc))
        code = int(found.group(1)) if found else None
    why = _WHAT_TO_DO.get(code or -1)
    if why is None:  # not a resource fault: say what the system said
        return DiskFault(f"{path}: {getattr(exc, 'strerror', None) or exc}")
    size = f" ({nbytes / 1e6:,.1f} MB)" if nbytes else ""
    return DiskFault(f"could not write {path}{size}: {why}")


def write_safetensors(path: Path, tensors: Mapping[str, np.ndarray],
                      metadata: Mapping[str, str]) -> Path:
    """Write a safetensors file atomically: a temporary file beside it (``.NAME.tmp-PID``),
    fsync, rename over ``path``, fsync of the directory (so the rename survives a crash too).
    A failed write (a full disk, EMFILE, ...) removes its temporary file, leaves ``path`` as it
    was and raises DiskFault, one line saying what to free."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file(dict(tensors), str(tmp), metadata=dict(metadata))
        with tmp.open("rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except (OSError, SafetensorError) as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise disk_fault(path, exc, sum(t.nbytes for t in tensors.values())) from None
    return path


def read_safetensors(path: Path, what: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(tensors, metadata) of a safetensors file, in one read; CheckpointError naming ``what``
    and the file when it is missing, truncated or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} {path} does not exist")
    try:
        with safe_open(str(path), framework="numpy") as f:
            return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata() or {})
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{what} {path} is truncated or corrupt: {exc}") from None


def save_weights(path: Path, arch: ArchSpec, params: Mapping[str, np.ndarray],
                 metadata: Mapping[str, object]) -> Path:
    """Write ``params`` (protocol layout for ``arch``) and metadata to ``path`` atomically."""
    want = param_shapes(arch)
    got = [(name, tuple(a.shape)) for name, a in params.items()]
    if got != want:
        raise ValueError(f"parameters do not match {arch}: expected {want}, got {got}")
    meta = {k: str(v) for k, v in metadata.items()}
    meta.update(format=FORMAT, arch=arch_to_json(arch), order=json.dumps([n for n, _ in want]))
    tensors = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in params.items()}
    return write_safetensors(path, tensors, meta)


def load_weights(path: Path) -> tuple[ArchSpec, dict[str, np.ndarray], dict[str, str]]:
    """(architecture, parameters in protocol order, metadata); CheckpointError if unusable."""
    tensors, meta = read_safetensors(path, "checkpoint")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a {FORMAT} file "
                              f"(format {meta.get('format')!r})")
    try:
        arch = arch_from_json(meta["arch"])
        order = json.loads(meta["order"])
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path} has bad metadata: {exc}") from None
    want = param_shapes(arch)
    if order != [n for n, _ in want] or any(tuple(tensors[n].shape) != s for n, s in want
                                            if n in tensors) or set(tensors) != set(order):
        raise CheckpointError(f"checkpoint {path}: parameters do not match {arch}")
    for name in order:
        if tensors[name].dtype != np.float32 or not np.isfinite(tensors[name]).all():
            raise CheckpointError(f"checkpoint {path}: parameter {name} is not finite float32 "
                                  "(a network no run should have saved)")
    return arch, {name: tensors[name] for name in order}, meta


# ------------------------------------------------------------------------------- run directory
# Everything a run writes into its directory (launch.py train, the learner, game 0's
# recordings, the evaluator, the experiment's DONE marker and train.log).
RUN_ENTRIES = frozenset({"DONE", "config.json", "train.log", "episodes.jsonl", "eval.jsonl",
                         "eval.json", "learner_metrics.jsonl", "learner_summary.json",
                         "checkpoints", "recordings", "state", "eval", "keys", "tb",
                         "run.lock", "machine.json"})


def foreign_entries(run_dir: Path) -> list[str]:
    """Entries of ``run_dir`` that no run writes (a temporary file of an interrupted write,
    ``.NAME.tmp...``, is a run's): a directory holding any is not a run's to overwrite."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    return sorted(e.name for e in run_dir.iterdir() if e.name not in RUN_ENTRIES
                  and not (e.name.startswith(".") and ".tmp" in e.name))


# ------------------------------------------------------------------------------- evaluation files
# The run directory's evaluation files (PROTOCOL.md, section 12): the learner writes snapshots and
# END, the evaluator (experiment/runs/evaluator.py) plays the snapshots into EVAL_LOG and BEST.
EVAL_DIR = "eval"  # the snapshots' folder in a run directory
EVAL_END = "END"  # written there by a learner that has finished, after its last snapshot
EVAL_LOG = "eval.jsonl"  # one line per evaluation point
BEST = Path("checkpoints") / "best.safetensors"  # the best point's weights
_SNAPSHOT = re.compile(r"frames_(\d{9,})\.safetensors")


def snapshot_path(run_dir: Path, frame: int) -> Path:
    """Where the weights after ``frame`` frames go for the evaluator."""
    return run_dir / EVAL_DIR / f"frames_{frame:09d}.safetensors"


def snapshots(run_dir: Path) -> list[tuple[int, Path]]:
    """The evaluation snapshots in ``run_dir``, as (frame, path) in frame order."""
    folder = run_dir / EVAL_DIR
    if not folder.is_dir():
        return []
    found = ((_SNAPSHOT.fullmatch(p.name), p) for p in folder.iterdir())
    return sorted((int(m.group(1)), p) for m, p in found if m)


def clear_evaluation(run_dir: Path, fresh: bool) -> None:
    """No END of an earlier learner (an evaluator would take it for this one's) and, for a
    ``fresh`` run, no points, best or snapshots (played or not) of an earlier one."""
    folder = run_dir / EVAL_DIR
    (folder / EVAL_END).unlink(missing_ok=True)
    if fresh:
        for path in [run_dir / EVAL_LOG, run_dir / BEST,
                     *(folder.glob("*frames_*.safetensors") if folder.is_dir() else [])]:
            path.unlink(missing_ok=True)
