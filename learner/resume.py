"""What a learner state holds, and how a learner takes it back; the file itself: ``learner/state.py``.

Enough for a resumed learner to go on bit for bit as if it had never stopped:

=================  =============================================================================
arrays             ``backend/*`` (online and target weights, Adam moments and steps),
                   ``replay/<game>/*`` (each game's shard), ``snapshot/<v>/*`` (the weight
                   versions a game may still ask for)
JSON               the run id, config hash and backend; frames processed, errors sent; the
                   backend's ints (n_updates); each shard's counters; the sampling generator's
                   state; each game's Stream (``learner/sessions.py``); whether the lockstep
                   rounds were given up; the episode log's open episodes and recent
                   outcomes; the byte length of ``episodes.jsonl`` and ``learner_metrics.jsonl``;
                   the accounting (running seconds, bytes in and out, each game's counters, the
                   last metrics line's counters), so that ``learner_metrics.jsonl`` goes on as
                   if the learner had never stopped
=================  =============================================================================

Not kept, because nothing computed depends on them: connections (the games reconnect) and
pending weight requests (the games ask again). The time the learner was down is not counted in
its seconds.

The learner hands over its parts explicitly (``Parts``): ``capture`` reads them, ``restore``
loads the objects among them in place and sets the rest, and the learner takes them back. So
nothing here knows the learner's attributes, and a state can be taken and put back without a
socket. ``Durability`` keeps which stream positions the kept states hold: Acks advertise the
oldest, so that the games still hold what a resume from any kept state needs.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from learner.accounting import Accounting
from learner.backends import Backend
from learner.metrics import EpisodeLog
from learner.sharded import ShardedReplay
from learner.sessions import Stream
from learner.state import (
    latest_state, refuse_finished, refuse_links_outside, refuse_new_run, rng_state,
    set_rng_state, split,
)
from learner.tensorboard import TB_DIR
from protocol.checkpoint import CheckpointError, clear_evaluation
from protocol.messages import Weights
from protocol.models import ArchSpec, param_shapes

LOGS = ("episodes.jsonl", "learner_metrics.jsonl")


@dataclass
class Parts:
    """A learner's state, part by part: what ``capture`` reads and ``restore`` fills in. The
    objects (backend to accounting) are loaded in place; the values are set on this record."""

    arch: ArchSpec
    run_id: str
    config_hash: str
    backend_name: str
    frames: int  # [frames] processed, all games together
    errors_sent: int
    degraded: bool  # lockstep rounds given up
    bytes_in: int  # [bytes] the channel's counts
    bytes_out: int
    snapshots: dict[int, Weights]  # the weight versions a game may still ask for
    streams: dict[str, Stream]  # in order of arrival; filled in place
    backend: Backend
    replay: ShardedReplay
    rng: np.random.Generator  # the sampling generator
    episodes: EpisodeLog
    accounting: Accounting


def capture(parts: Parts, run_dir: Path,
            logs: Iterable[IO[str] | None]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, JSON state) of ``parts`` now; the open ``logs`` are flushed and fsynced first,
    since the state records the lengths of ``run_dir``'s LOGS."""
    backend = parts.backend.state_dict()
    arrays = {f"backend/{k}": v for k, v in backend.items() if isinstance(v, np.ndarray)}
    replay = {}
    for game, shard in parts.replay.shards.items():
        shard_state = shard.state_dict()
        arrays.update({f"replay/{game}/{k}": v for k, v in shard_state.items()
                       if isinstance(v, np.ndarray)})
        replay[game] = {k: int(v) for k, v in shard_state.items() if not isinstance(v, np.ndarray)}
    for version, weights in parts.snapshots.items():
        arrays.update({f"snapshot/{version}/{n}": a for n, a in weights.params.items()})
    for log in logs:
        if log:
            log.flush()
            os.fsync(log.fileno())
    state = {
        "run_id": parts.run_id, "config_hash": parts.config_hash,
        "backend": parts.backend_name, "frames": parts.frames,
        "errors_sent": parts.errors_sent,
        "backend_ints": {k: int(v) for k, v in backend.items() if not isinstance(v, np.ndarray)},
        "replay": replay, "snapshots": sorted(parts.snapshots), "rng": rng_state(parts.rng),
        "streams": {game: {**asdict(stream), "since": None, "durable_seq": stream.next_seq}
                    for game, stream in parts.streams.items()},
        "episodes": parts.episodes.state(), "degraded": parts.degraded,
        "files": {name: (run_dir / name).stat().st_size for name in LOGS},
        "accounting": parts.accounting.state(parts.bytes_in, parts.bytes_out),
    }
    return arrays, state


def check_resumable(path: Path, state: dict[str, Any], config_hash: str, backend_name: str,
                    run_dir: Path) -> None:
    """CheckpointError unless ``state`` belongs to this run (``config_hash``) and backend
    (``backend_name``, "" for any); then cut ``run_dir``'s logs back to their length at the
    state (before the learner opens them)."""
    if state.get("config_hash") != config_hash:
        raise CheckpointError(f"{path} belongs to a run with config hash "
                              f"{state.get('config_hash')}, not {config_hash}: resume "
                              "with the run's own config.json")
    if backend_name and state.get("backend") != backend_name:
        raise CheckpointError(f"{path} was written by backend {state.get('backend')!r}; "
                              f"resume with --backend {state.get('backend')}")
    for name, size in state["files"].items():
        log = run_dir / name
        have = log.stat().st_size if log.exists() else 0
        if have < size:
            raise CheckpointError(f"{log} is shorter ({have} bytes) than when {path} was "
                                  f"written ({size} bytes): the run directory is damaged")
        with log.open("rb+") as f:
            f.truncate(size)


def restore(parts: Parts, arrays: dict[str, np.ndarray], state: dict[str, Any]) -> None:
    """Put ``parts`` back where ``capture`` found them (``check_resumable`` has run)."""
    parts.run_id = state["run_id"]
    parts.frames = int(state["frames"])
    parts.errors_sent = int(state["errors_sent"])
    parts.backend.load_state_dict({**split(arrays, "backend"), **state["backend_ints"]})
    for game, ints in state["replay"].items():  # shards in their order of arrival
        parts.replay.shard(game).load_state_dict({**split(arrays, f"replay/{game}"), **ints})
    names = [n for n, _ in param_shapes(parts.arch)]
    parts.snapshots = {}
    for version in state["snapshots"]:
        params = split(arrays, f"snapshot/{version}")
        parts.snapshots[version] = Weights(version=version, arch_name=parts.arch.name,
                                           params={n: params[n] for n in names})
    set_rng_state(parts.rng, state["rng"])
    for game, fields_ in state["streams"].items():
        parts.streams[game] = stream = Stream(**{k: v for k, v in fields_.items()
                                                 if k != "since"})
        parts.accounting.game(game).frames = stream.next_seq
    parts.episodes.load_state(state["episodes"])
    parts.degraded = bool(state["degraded"])
    if "accounting" in state:  # (states written before it was kept have none)
        parts.bytes_in, parts.bytes_out = parts.accounting.load_state(state["accounting"])


def open_run(run_dir: Path, resume: bool, config_hash: str,
             backend_name: str) -> tuple[Path, dict[str, np.ndarray], dict[str, Any]] | None:
    """Make ``run_dir`` ready for a learner: with ``resume``, its newest state (path, arrays,
    JSON), checked and with the logs cut back to it; otherwise None, and a run directory that
    holds no run (the logs and curves of a learner that died before its first state go)."""
    refuse_links_outside(run_dir)  # before any log is cut back or deleted
    if resume:
        refuse_finished(run_dir)  # a complete run: nothing to go on with, nothing rewritten
    restored = latest_state(run_dir) if resume else None
    if restored:  # before the logs are opened: they are cut back to the state's point
        with readable_state(restored[0]):
            check_resumable(restored[0], restored[2], config_hash, backend_name, run_dir)
    else:
        refuse_new_run(run_dir, "launch.py learner --resume")
        for name in LOGS:
            (run_dir / name).unlink(missing_ok=True)
        shutil.rmtree(run_dir / TB_DIR, ignore_errors=True)  # an earlier start's curves
    # This learner has not finished; a new one's weights were never evaluated.
    clear_evaluation(run_dir, fresh=not restored)
    return restored


@contextlib.contextmanager
def readable_state(path: Path) -> Iterator[None]:
    """A state whose digest checks out but whose contents lack what this learner reads (another
    version wrote it, or it was forged): a CheckpointError naming it, not a KeyError."""
    try:
        yield
    except (KeyError, TypeError, IndexError) as exc:
        raise CheckpointError(f"learner state {path} lacks what this learner needs "
                              f"({type(exc).__name__}: {exc}): it was written by another "
                              "version of the learner, or damaged; resume from another state "
                              "or start a new run") from None


@dataclass
class Durability:
    """The states written: each kept state's stream positions, oldest first."""

    kept: deque[dict[str, int]]  # maxlen: the states kept on disk
    frames: int = 0  # [frames] at the last state written (or resumed from)
    path: Path | None = field(default=None)  # the last state written (or resumed from)

    def due(self, frames: int, period: int) -> bool:
        """A periodic state is due: ``frames`` has passed a multiple of ``period`` (0: never)."""
        return bool(period) and frames // period > self.frames // period

    def wrote(self, path: Path, frames: int, streams: Mapping[str, Stream]) -> None:
        """A state at ``frames`` is on disk: what it holds of each stream is durable once it is
        the oldest kept (``Stream.durable_seq``)."""
        if self.kept and frames == self.frames:
            self.kept.pop()  # the same file, written again
        self.kept.append(positions(streams))
        for game, stream in streams.items():
            stream.durable_seq = self.kept[0].get(game, 0)
        self.frames, self.path = frames, path

    def resumed(self, path: Path, frames: int, streams: Mapping[str, Stream]) -> None:
        """The learner starts from the state ``path`` at ``frames``."""
        self.kept.append(positions(streams))
        self.frames, self.path = frames, path


def positions(streams: Mapping[str, Stream]) -> dict[str, int]:
    """Each game's stream position now: what a state written now holds of it."""
    return {game: stream.next_seq for game, stream in streams.items()}
