"""A learner state as explicit parts (learner/resume.py): captured, written as JSON and arrays,
and restored into a fresh learner's parts, without a socket or a server."""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np

from learner.accounting import Accounting
from learner.backends import make_backend
from learner.config import DQNConfig
from learner.metrics import EpisodeLog
from learner.sharded import ShardedReplay
from learner.resume import Durability, Parts, capture, restore
from learner.sessions import Stream
from protocol.messages import EnvSpec, Weights
from protocol.messages import arch_for

SPEC = EnvSpec(task="t", obs_mode="rays", obs_shape=(3,), frame_shape=(3,), obs_dtype="float32",
               n_actions=5, stack=1)
ARCH = arch_for(SPEC, (8,))


def fresh(run_dir: Path, seed: int) -> Parts:
    backend = make_backend("numpy-dqn", ARCH, DQNConfig(batch_size=4), seed, "cpu")
    (run_dir / "learner_metrics.jsonl").touch()
    return Parts(arch=ARCH, run_id=f"run-{seed}", config_hash="h", backend_name="numpy-dqn",
                 frames=0, errors_sent=0, degraded=False, bytes_in=0, bytes_out=0,
                 snapshots={0: Weights(version=0, arch_name=ARCH.name, params=backend.params())},
                 streams={}, backend=backend,
                 replay=ShardedReplay(40, 2, SPEC.frame_shape, np.dtype("float32"), 1),
                 rng=np.random.default_rng(seed), episodes=EpisodeLog(run_dir / "episodes.jsonl"),
                 accounting=Accounting(4))


def played(run_dir: Path) -> Parts:
    """Parts of a learner that has taken 12 transitions of two games and 3 updates."""
    parts = fresh(run_dir, 0)
    rng = np.random.default_rng(1)
    for game in ("b", "a"):  # in order of arrival, not sorted
        shard = parts.replay.shard(game)
        shard.add_first(rng.random(3, np.float32))
        for t in range(6):
            shard.add_step(int(t % 5), -1.0, False, t == 5, rng.random(3, np.float32))
        parts.streams[game] = Stream(next_seq=6, episode_open=False, status="active")
        parts.accounting.game(game).served_version = 0
    for _ in range(3):
        parts.backend.update(parts.replay.sample(4, parts.rng))
    parts.snapshots[10] = Weights(version=10, arch_name=ARCH.name, params=parts.backend.params())
    parts.frames, parts.errors_sent, parts.degraded = 12, 2, True
    parts.bytes_in, parts.bytes_out = 1234, 567
    return parts


def test_what_is_captured_is_restored(tmp_path: Path) -> None:
    before = played(tmp_path)
    arrays, state = capture(before, tmp_path, [before.episodes.file])
    state = json.loads(json.dumps(state))  # as the state file keeps it
    after = fresh(tmp_path, 5)
    streams = after.streams
    restore(after, arrays, state)
    assert after.streams is streams  # filled in place: the learner's own table
    assert list(after.streams) == ["b", "a"] and list(after.replay.shards) == ["b", "a"]
    assert after.streams["a"] == Stream(next_seq=6, durable_seq=6, status="active")
    assert (after.run_id, after.frames, after.errors_sent, after.degraded) == ("run-0", 12, 2, True)
    assert (after.bytes_in, after.bytes_out) == (1234, 567)
    assert sorted(after.snapshots) == [0, 10]
    again, state_again = capture(after, tmp_path, [after.episodes.file])
    state_again = json.loads(json.dumps(state_again))
    # Running seconds go on from the state's (the time between is not the learner's).
    assert state_again["accounting"].pop("seconds") >= state["accounting"].pop("seconds")
    assert state_again == state
    assert arrays.keys() == again.keys()
    assert all(np.array_equal(arrays[k], again[k]) for k in arrays)
    # The same sampling stream and the same weights go on.
    assert np.array_equal(before.rng.random(4), after.rng.random(4))
    b1, b2 = before.replay.sample(4, before.rng), after.replay.sample(4, after.rng)
    assert np.array_equal(b1.obs, b2.obs) and np.array_equal(b1.actions, b2.actions)


def test_acks_advertise_the_oldest_kept_state() -> None:
    streams = {"a": Stream(next_seq=0)}
    durable = Durability(deque(maxlen=2))
    assert not durable.due(0, 100) and durable.due(100, 100) and not durable.due(100, 0)
    for frames in (100, 200, 200, 300):  # 200 twice: the same file, written again
        streams["a"].next_seq = frames
        durable.wrote(Path(f"state-{frames}"), frames, streams)
    assert list(durable.kept) == [{"a": 200}, {"a": 300}]
    assert streams["a"].durable_seq == 200 and durable.path == Path("state-300")
    assert not durable.due(399, 100) and durable.due(400, 100)
