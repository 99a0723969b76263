"""What a learner state holds, and how a learner takes it back; the file itself: ``learner/state.py``.

Enough for a resumed learner to go on bit for bit as if it had never stopped:

=================  =============================================================================
arrays             ``backend/*`` (online and target weights, Adam moments and steps),
                   ``replay/<game>/*`` (each game's shard), ``snapshot/<v>/*`` (the weight
                   versions a game may still ask for)
JSON               the run id, config hash and backend; frames processed, errors sent; the
                   backend's ints (n_updates); each shard's counters; the sampling generator's
                   state; each game's Stream (below); the episode log's open episodes and recent
                   outcomes; the byte length of ``episodes.jsonl`` and ``learner_metrics.jsonl``;
                   the accounting (running seconds, bytes in and out, each game's counters, the
                   last metrics line's counters), so that ``learner_metrics.jsonl`` goes on as
                   if the learner had never stopped
=================  =============================================================================

Not kept, because nothing computed depends on them: connections (the games reconnect) and
pending weight requests (the games ask again). The time the learner was down is not counted in
its seconds.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from learner.state import rng_state, set_rng_state, split
from protocol.checkpoint import CheckpointError
from protocol.messages import Weights
from protocol.models import param_shapes

if TYPE_CHECKING:
    from learner.server import LearnerServer

LOGS = ("episodes.jsonl", "learner_metrics.jsonl")


@dataclass
class Stream:
    """One game's transitions as processed: outlives its connections and a learner restart."""

    next_seq: int = 0  # [frames] transitions processed
    episode_open: bool = False  # the last one processed did not end its episode
    durable_seq: int = 0  # [frames] what Acks advertise: in the oldest state kept
    status: str = "active"  # "active" (connected or expected), "dropped" or "finished"
    since: float = field(default_factory=time.monotonic, compare=False)  # of the status


def capture(server: LearnerServer) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, JSON state) of ``server`` now; its logs are flushed and fsynced first, since
    the state records their lengths."""
    backend = server.backend.state_dict()
    arrays = {f"backend/{k}": v for k, v in backend.items() if isinstance(v, np.ndarray)}
    replay = {}
    for game, shard in server.replay.shards.items():
        shard_state = shard.state_dict()
        arrays.update({f"replay/{game}/{k}": v for k, v in shard_state.items()
                       if isinstance(v, np.ndarray)})
        replay[game] = {k: int(v) for k, v in shard_state.items() if not isinstance(v, np.ndarray)}
    for version, weights in server.snapshots.items():
        arrays.update({f"snapshot/{version}/{n}": a for n, a in weights.params.items()})
    for log in (server.episodes.file, server.metrics_file):
        if log:
            log.flush()
            os.fsync(log.fileno())
    state = {
        "run_id": server.run_id, "config_hash": server.config_hash,
        "backend": server.backend_name, "frames": server.frames,
        "errors_sent": server.errors_sent,
        "backend_ints": {k: int(v) for k, v in backend.items() if not isinstance(v, np.ndarray)},
        "replay": replay, "snapshots": sorted(server.snapshots), "rng": rng_state(server.rng),
        "streams": {game: {**asdict(stream), "since": None, "durable_seq": stream.next_seq}
                    for game, stream in server.streams.items()},
        "episodes": server.episodes.state(), "degraded": server.degraded,
        "files": {name: (server.run_dir / name).stat().st_size for name in LOGS},
        "accounting": server.accounting.state(server.channel.bytes_in, server.channel.bytes_out),
    }
    return arrays, state


def check_resumable(server: LearnerServer, path: Path, state: dict[str, Any]) -> None:
    """CheckpointError unless ``state`` belongs to this run and backend; then cut the logs back
    to their length at the state (before the learner opens them)."""
    if state.get("config_hash") != server.config_hash:
        raise CheckpointError(f"{path} belongs to a run with config hash "
                              f"{state.get('config_hash')}, not {server.config_hash}: resume "
                              "with the run's own config.json")
    if server.backend_name and state.get("backend") != server.backend_name:
        raise CheckpointError(f"{path} was written by backend {state.get('backend')!r}; "
                              f"resume with --backend {state.get('backend')}")
    for name, size in state["files"].items():
        log = server.run_dir / name
        have = log.stat().st_size if log.exists() else 0
        if have < size:
            raise CheckpointError(f"{log} is shorter ({have} bytes) than when {path} was "
                                  f"written ({size} bytes): the run directory is damaged")
        with log.open("rb+") as f:
            f.truncate(size)


def restore(server: LearnerServer, arrays: dict[str, np.ndarray], state: dict[str, Any]) -> None:
    """Put ``server`` back where ``capture`` found it (``check_resumable`` has run)."""
    server.run_id = state["run_id"]
    server.frames = int(state["frames"])
    server.errors_sent = int(state["errors_sent"])
    server.backend.load_state_dict({**split(arrays, "backend"), **state["backend_ints"]})
    for game, ints in state["replay"].items():  # shards in their order of arrival
        server.replay.shard(game).load_state_dict({**split(arrays, f"replay/{game}"), **ints})
    names = [n for n, _ in param_shapes(server.arch)]
    server.snapshots = {}
    for version in state["snapshots"]:
        params = split(arrays, f"snapshot/{version}")
        server.snapshots[version] = Weights(version=version, arch_name=server.arch.name,
                                            params={n: params[n] for n in names})
    set_rng_state(server.rng, state["rng"])
    for game, fields_ in state["streams"].items():
        server.streams[game] = stream = Stream(**{k: v for k, v in fields_.items()
                                                  if k != "since"})
        server.accounting.game(game).frames = stream.next_seq
    server.episodes.load_state(state["episodes"])
    server.degraded = bool(state["degraded"])
    if "accounting" in state:  # (states written before it was kept have none)
        server.channel.bytes_in, server.channel.bytes_out = \
            server.accounting.load_state(state["accounting"])
