"""Pipeline efficiency of ``train``: end-to-end frames/s over the slower stage's standalone rate.

* game alone: the real game process (acting with numpy weights, stepping, encoding, sending)
  against a null learner that acks at once and serves the same weights for every version;
* learner alone: the real learner ingest (replay inserts, episode metrics, one update every
  ``train_period`` frames, weight snapshots) fed with recorded Transitions messages, no socket;
* end to end: ``train`` on the profile (quick, or pixels with the paper's network); frames/s
  over the part of the run after ``warmup`` frames (so that start-up and the update-free first
  frames do not count).

Targets: efficiency >= 0.9 (issue 3; issue 13 for pixels); the game alone >= 3 x the learner
alone (issue 13: the game never limits a run).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiment.design.config import PROFILES, RunConfig, with_overrides
from experiment.runs.run import free_endpoint

ROOT = Path(__file__).resolve().parents[1]


def null_learner(endpoint: str, config_json: str) -> None:
    """Acks everything at once and answers every GetWeights with the initial weights."""
    from experiment.design.config import from_dict
    from game.config import env_spec
    from protocol.messages import (
        Ack, Bye, GetWeights, Hello, Transitions, Weights, WeightsMsg, Welcome, arch_for,
    )
    from protocol.models import init_params
    from protocol.transport import LearnerChannel

    config = from_dict(RunConfig, json.loads(config_json))
    arch = arch_for(env_spec(config.env), config.learner.dqn.hidden, config.learner.dqn.network)
    params = init_params(arch, np.random.default_rng(0))
    channel = LearnerChannel(endpoint)
    big = 1 << 40
    while True:
        if not channel.poll(60):
            return
        identity, msg = channel.recv()
        if isinstance(msg, Hello):
            channel.send(identity, Welcome(run_id="null", arch=arch,
                                           weights=Weights(version=0, arch_name=arch.name, params=params),
                                           weight_period=config.acting.weight_period,
                                           weight_lag=config.acting.weight_lag, credit=big))
        elif isinstance(msg, Transitions):
            channel.send(identity, Ack(next_seq=msg.seq + len(msg.actions), credit=big,
                                       durable_seq=msg.seq + len(msg.actions)))
        elif isinstance(msg, GetWeights):
            version = max(msg.version, 0)
            channel.send(identity, WeightsMsg(weights=Weights(version=version, arch_name=arch.name,
                                                              params=params)))
        elif isinstance(msg, Bye):
            channel.send(identity, Ack(next_seq=msg.frames, credit=msg.frames,
                                       durable_seq=msg.frames))
            return


def game_alone(config: RunConfig, frames: int) -> float:
    from experiment.design.config import to_dict
    from experiment.runs.run import run_game

    endpoint = free_endpoint()
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r});"
            f"from benchmarks.pipeline import null_learner;"
            f"null_learner({endpoint!r}, {json.dumps(to_dict(config))!r})")
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        summary = run_game(with_overrides(config, total_frames=frames), endpoint, progress=False)
    finally:
        proc.wait(timeout=60)
    return summary["frames"] / summary["seconds"]


def learner_alone(config: RunConfig, frames: int, warmup: int) -> float:
    """Learner ingest rate [frames/s] after ``warmup`` frames, from recorded game messages."""
    import torch

    from game.config import env_spec
    from learner.backends import make_backend
    from learner.server import LearnerServer
    from learner.sessions import Session, Stream
    from protocol.messages import arch_for

    torch.set_num_threads(1)
    batches = record_batches(config, warmup + frames)
    spec = env_spec(config.env)
    arch = arch_for(spec, config.learner.dqn.hidden, config.learner.dqn.network)
    with tempfile.TemporaryDirectory() as tmp:
        backend = make_backend("torch-dqn", arch, config.learner.dqn, seed=0, device="cpu")
        server = LearnerServer(config.learner, spec, arch, backend, seed=0, config_hash="x",
                               run_dir=Path(tmp), endpoint=free_endpoint(),
                               weight_period=config.acting.weight_period,
                               weight_lag=config.acting.weight_lag, progress=False)
        stream = server.streams.setdefault("g", Stream())
        session = Session(b"g", "g", server.replay.shard("g"), stream)
        start = None
        for batch in batches:
            if start is None and batch.seq >= warmup:
                start = time.perf_counter()
            server.ingest(session, batch)
        elapsed = time.perf_counter() - (start or time.perf_counter())
        server.channel.close()
        server.episodes.close()
    return frames / elapsed


def record_batches(config: RunConfig, frames: int) -> list:  # type: ignore[type-arg]
    """The Transitions messages a game sends in ``frames`` frames of random play."""
    from game.config import env_spec
    from game.env import CollisionAvoidanceEnv
    from game.outbox import Outbox
    from protocol.messages import OUTCOME_CODE

    env = CollisionAvoidanceEnv(config.env.task, config.env.obs, n_rays=config.env.n_rays)
    outbox = Outbox(env_spec(config.env), "game-0")  # GameClient's default game id
    sent: list = []  # type: ignore[type-arg]
    obs, _ = env.reset(seed=0)
    outbox.start_episode(obs)
    rng = np.random.default_rng(0)
    for t in range(frames):
        action = int(rng.integers(7))
        obs, reward, terminated, truncated, info = env.step(action)
        outbox.record(action, reward, terminated, truncated, 1, 1.0,
                      OUTCOME_CODE[(info["outcome"], info["collided_with"])], obs)
        if terminated or truncated:
            obs, _ = env.reset()
            outbox.start_episode(obs)
        if len(outbox) >= config.acting.send_batch:
            sent.append(outbox.take(t + 1 - len(outbox)))
    if len(outbox):
        sent.append(outbox.take(frames - len(outbox)))
    return sent


def end_to_end(config: RunConfig, warmup: int) -> float:
    from experiment.runs.run import train

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        train(with_overrides(config, **{"eval.final_episodes": 0}), run_dir, device="cpu", progress=False,
              evaluate_after=False)
        rows = [json.loads(line) for line in (run_dir / "learner_metrics.jsonl").open()]
    first = next(r for r in rows if r["frames"] >= warmup)
    last = rows[-1]
    return (last["frames"] - first["frames"]) / (last["seconds"] - first["seconds"])


def main(frames: int = 30_000, repeats: int = 3, profile: str = "quick") -> dict[str, float]:
    config = PROFILES[profile]()
    # Past the first updates: the quick profile starts at 1,000 frames, pixels at 5,000.
    warmup = config.learner.learning_starts + 4_000
    if frames <= warmup + 1_000:
        raise ValueError(f"--frames must exceed {warmup + 1_000:,} for the {profile} profile "
                         f"(its measured part starts at frame {warmup:,})")
    print(f"pipeline efficiency, {profile} profile ({config.env.obs}, "
          f"{config.learner.dqn.network} network), {frames:,} frames, median of {repeats}; "
          "learner-alone and end-to-end runs alternate so that machine noise hits both alike")
    # The game at its final ε acts with the network on 90% of its steps: its slowest, late in
    # a run (at ε 1 it would hardly run the network at all).
    from dataclasses import replace

    from game.policy import EpsilonSchedule

    final = config.acting.epsilon.end
    late = replace(config, acting=replace(config.acting, epsilon=EpsilonSchedule(final, final, 1)))
    game = statistics.median(game_alone(late, frames) for _ in range(repeats))
    print(f"  game alone     {game:10,.0f} frames/s (at ε {final}, acting with the network)")
    learners, e2es, ratios = [], [], []
    for _ in range(repeats):
        learners.append(learner_alone(config, frames - warmup, warmup))
        e2es.append(end_to_end(with_overrides(config, total_frames=frames), warmup))
        ratios.append(e2es[-1] / min(game, learners[-1]))
    learner, e2e, efficiency = (statistics.median(x) for x in (learners, e2es, ratios))
    print(f"  learner alone  {learner:10,.0f} frames/s (one update every "
          f"{config.learner.train_period} frames; runs: {', '.join(f'{r:,.0f}' for r in learners)})")
    print(f"  end to end     {e2e:10,.0f} frames/s (runs: {', '.join(f'{r:,.0f}' for r in e2es)})")
    verdict = "meets" if efficiency >= 0.9 else "MISSES"
    print(f"  efficiency     {efficiency:10.2f}  (per pair: {', '.join(f'{r:.2f}' for r in ratios)})"
          f"  {verdict} target 0.9")
    headroom = game / learner
    verdict = "meets" if headroom >= 3 else "MISSES"
    print(f"  game / learner {headroom:10.2f}  (the game acting with the network against the "
          f"learner at its update period)  {verdict} target 3")
    return {"game": game, "learner": learner, "end_to_end": e2e, "efficiency": efficiency,
            "game_over_learner": headroom}
