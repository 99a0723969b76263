"""What ``evaluate`` can play: a weights file, or a learner state's online network; and, when
the file asked for is not there, what the run directory does hold.

A run stopped early (Ctrl-C on a hand-started learner) has no ``checkpoints/final.safetensors``:
the learner writes only a resumable state when it is stopped (``learner/state.py``). What is
left to evaluate, newest weights first:

* the newest learner state, ``state/state-F.safetensors``: :func:`load_network` plays its
  online network (the learner's backend rebuilt from the run's ``config.json``; a torch
  backend's state needs torch);
* the newest unplayed snapshot, ``eval/frames_F.safetensors`` (played ones are deleted; with no
  evaluator running, they all stay);
* ``checkpoints/best.safetensors``, the best evaluation point so far (with an evaluator).

:func:`load_network` of a missing file raises a CheckpointError that names these, each with the
command that evaluates it (issue 29: "final.safetensors does not exist", and nothing else).
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np

from protocol.checkpoint import BEST, CheckpointError, load_weights, snapshots
from protocol.models import ArchSpec

STATE_FORMAT = "trl-learner-state-1"  # learner.state.FORMAT, read here without the learner


def _run_dir_of(path: Path) -> Path:
    """The run directory a checkpoint path points into (``RUN/checkpoints/x``, ``RUN/state/x``,
    ``RUN/eval/x``), else the file's own directory."""
    path = Path(path)
    return path.parent.parent if path.parent.name in ("checkpoints", "state", "eval") \
        else path.parent


def trained_task(path: Path) -> str | None:
    """The task the network in ``path`` was trained on, from its run's config.json; None where
    there is no readable one (a file copied out of its run)."""
    try:
        config = json.loads((_run_dir_of(path) / "config.json").read_text())
        task = config["config"]["env"]["task"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return task if isinstance(task, str) else None


DEFAULT_TASK_HELP = ("default: the task the checkpoint's run trained on (its config.json), else "
                     "source, train's default")


def task_for(checkpoint: Path, task: str | None) -> tuple[str, str]:
    """(task, why) for ``evaluate`` and ``replay --checkpoint``, which share this default: the
    given task, else the one the checkpoint was trained on, else source (train's default)."""
    if task:
        return task, ""
    found = trained_task(checkpoint)
    return (found, " (its run's task)") if found else ("source", " (the default: no run "
                                                                  "config.json beside it)")


def _states(run_dir: Path) -> list[Path]:
    folder = run_dir / "state"
    return sorted(folder.glob("state-" + "[0-9]" * 12 + ".safetensors")) if folder.is_dir() \
        else []


def left_to_evaluate(run_dir: Path) -> list[tuple[str, Path]]:
    """(what it is, its path) of each network in ``run_dir`` there is to evaluate, newest
    weights first."""
    found = []
    states = _states(run_dir)
    if states:
        frames = int(states[-1].stem.split("-")[1])
        found.append((f"the learner's newest state, {frames:,} frames", states[-1]))
    pending = snapshots(run_dir)
    if pending:
        frame, path = pending[-1]
        found.append((f"the newest evaluation snapshot, {frame:,} frames", path))
    if (run_dir / BEST).is_file():
        found.append(("the best evaluation point so far", run_dir / BEST))
    return found


def missing(path: Path) -> CheckpointError:
    """The error for a checkpoint ``path`` that does not exist: what its run holds instead."""
    run_dir = _run_dir_of(path)
    there = left_to_evaluate(run_dir)
    if not there:
        return CheckpointError(f"checkpoint {path} does not exist, and {run_dir} holds no other "
                               "network to evaluate (no learner state, evaluation snapshot or "
                               "best.safetensors)")
    options = "; ".join(f"{what}: python launch.py evaluate {shlex.quote(str(p))}"
                        for what, p in there)
    return CheckpointError(f"checkpoint {path} does not exist (a run stopped early writes none; "
                           f"its learner writes a state to go on from). {run_dir} holds: "
                           f"{options}")


def _is_state(path: Path) -> bool:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="numpy") as f:
            return (f.metadata() or {}).get("format") == STATE_FORMAT
    except Exception:  # not a safetensors file at all: load_weights says what it is
        return False


def state_network(path: Path) -> tuple[ArchSpec, dict[str, np.ndarray]]:
    """The online network of the learner state ``path``, rebuilt through its backend from the
    run's config.json (the state's run directory's)."""
    from experiment.design.config import load_config
    from game.config import env_spec
    from learner.backends import make_backend
    from learner.state import load_state, split
    from protocol.messages import arch_for

    arrays, state = load_state(path)
    config_path = _run_dir_of(path) / "config.json"
    if not config_path.is_file():
        raise CheckpointError(f"{path} is a learner state, and its network is built from the "
                              f"run's config, but {config_path} does not exist")
    config = load_config(config_path)
    arch = arch_for(env_spec(config.env), config.learner.dqn.hidden, config.learner.dqn.network)
    model = make_backend(state["backend"], arch, config.learner.dqn, seed=config.seed,
                         device="cpu")
    model.load_state_dict({**split(arrays, "backend"), **state["backend_ints"]})
    return arch, model.params()


def load_network(path: Path) -> tuple[ArchSpec, dict[str, np.ndarray], dict[str, str]]:
    """(architecture, parameters, metadata) of a weights file or of a learner state's online
    network; CheckpointError naming what there is instead where ``path`` does not exist."""
    path = Path(path)
    if not path.exists():
        raise missing(path)
    if _is_state(path):
        arch, params = state_network(path)
        return arch, params, {"learner_state": json.dumps(str(path))}
    return (*load_weights(path),)
