"""What the evaluator costs: ``train`` with evaluation on and off, alternating; and (``--point``)
the CPU seconds of one evaluation point, one episode at a time against in batches.

Each pair runs the same quick-profile config twice, once with ``eval.period`` as the profile has
it (a point every 2,500 frames, 50 greedy episodes) and once with 0, in alternating order so that
machine noise hits both alike. Measured per run: the training frames/s after ``warmup`` frames
(from ``learner_metrics.jsonl``, as ``bench pipeline`` does) and the wall time until ``train``
returns, which includes the evaluator's catching up after the last frame. The figures are
medians over pairs of the per-pair ratios (on / off). Target (issue 11): frames/s cost <= 10%.

``point_main`` plays one evaluation point of the quick profile (``eval.episodes`` greedy episodes
on the layouts of ``eval.layout_seed``) on the source and the target task with a rays network,
the one-at-a-time reference (``play(batched=False)``) and the batched path in alternating order,
and prints ``time.process_time`` seconds per point (medians), their ratio (target, issue 25:
<= 1/4), whether the two results are identical (they must be), and what a plain GEMM over the
played observations would have rounded differently from the batch-of-one forward (the reason the
batched path uses ``forward_rows``). The network is ``--checkpoint`` or, by default,
``benchmarks/steering_net.py``'s (made in about a second; greedy play like a partly trained
run's); the output says which.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

from experiment.design.config import RunConfig, quick_profile, with_overrides
from learner.backends import DEFAULT_BACKEND

POINT_TASKS = ("source", "target")


def one_run(config: RunConfig, warmup: int, backend: str) -> tuple[float, float, int]:
    """(frames/s after warmup, wall seconds, evaluation points) of one ``train``."""
    from experiment.runs.run import train

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        started = time.perf_counter()
        train(config, run_dir, device="cpu", backend=backend, progress=False, evaluate_after=False)
        wall = time.perf_counter() - started
        rows = [json.loads(line) for line in (run_dir / "learner_metrics.jsonl").open()]
        points = sum(1 for _ in (run_dir / "eval.jsonl").open()) \
            if (run_dir / "eval.jsonl").is_file() else 0
    first = next(r for r in rows if r["frames"] >= warmup)
    last = rows[-1]
    return (last["frames"] - first["frames"]) / (last["seconds"] - first["seconds"]), wall, points


def main(frames: int = 30_000, repeats: int = 3, backend: str = DEFAULT_BACKEND) -> dict[str, float]:
    base = with_overrides(quick_profile(), total_frames=frames, **{"eval.final_episodes": 0})
    period, episodes = base.eval.period, base.eval.episodes
    off = with_overrides(base, **{"eval.period": 0})
    warmup = 5_000
    print(f"evaluation cost, quick profile (rays, {backend}), {frames:,} frames, {repeats} pairs; "
          f"on: a point every {period:,} frames of {episodes} greedy episodes; on and off "
          "alternate")
    rows = []
    for i in range(repeats):
        order = [("on", base), ("off", off)] if i % 2 == 0 else [("off", off), ("on", base)]
        got = {name: one_run(config, warmup, backend) for name, config in order}
        rows.append(got)
        print(f"  pair {i + 1}: on {got['on'][0]:,.0f} frames/s, {got['on'][1]:.1f} s wall, "
              f"{got['on'][2]} points | off {got['off'][0]:,.0f} frames/s, {got['off'][1]:.1f} s")
    speed = statistics.median(r["on"][0] / r["off"][0] for r in rows)
    wall = statistics.median(r["on"][1] / r["off"][1] for r in rows)
    verdict = "meets" if speed >= 0.9 else "MISSES"
    print(f"  training frames/s, on / off: {speed:.3f} (cost {1 - speed:+.1%})  {verdict} target "
          f"<= 10%")
    print(f"  wall time to the end of train, on / off: {wall:.3f}")
    return {"speed_ratio": speed, "wall_ratio": wall}


def point_main(checkpoint: Path | None = None, repeats: int = 7) -> dict[str, float]:
    """CPU seconds per evaluation point, one at a time against in batches (module docstring);
    returns the ratio (new / old) per task."""
    import numpy as np

    from benchmarks.common import cpu_model
    from benchmarks.steering_net import ARCH, steering_params
    from experiment.runs.evaluate import check_fits, obs_mode_of, play
    from protocol.checkpoint import load_weights

    config = quick_profile()
    episodes, seed, n_rays = config.eval.episodes, config.eval.layout_seed, config.env.n_rays
    if checkpoint is None:
        arch, params = ARCH, steering_params(0)
        used = "benchmarks/steering_net.py seed 0 (random hidden layers, head fitted to a heuristic)"
    else:
        arch, params, meta = load_weights(checkpoint)
        check_fits(arch.in_shape, obs_mode_of(arch.name), n_rays, checkpoint)
        used = f"{checkpoint} ({meta.get('version', '?')} frames)"
    print(f"CPU seconds per evaluation point (time.process_time), quick profile: {episodes} greedy "
          f"episodes, layout seed {seed}; CPU: {cpu_model()}")
    print(f"  network: {arch.name} {arch.hidden}, {used}")
    ratios = {}
    for task in POINT_TASKS:
        seconds: dict[bool, list[float]] = {False: [], True: []}
        results = {}
        for i in range(repeats):
            for batched in ((False, True) if i % 2 == 0 else (True, False)):
                started = time.process_time()
                results[batched] = play(arch, params, task, episodes, seed, n_rays,
                                        batched=batched)
                seconds[batched].append(time.process_time() - started)
        old, new = statistics.median(seconds[False]), statistics.median(seconds[True])
        ratios[task] = new / old
        same = json.dumps(results[False]) == json.dumps(results[True])
        verdict = "meets" if ratios[task] <= 0.25 else "MISSES"
        print(f"  {task:7s} one at a time {old:.4f} s, in batches {new:.4f} s per point: "
              f"ratio {ratios[task]:.3f} ({verdict} target <= 0.25); results identical: {same}; "
              f"success {results[True]['success_rate']:.2f}, mean length "
              f"{results[True]['mean_length']:.1f}")
        if not same:
            raise AssertionError(f"{task}: the batched point differs from the reference: "
                                 f"{results[True]} against {results[False]}")
        print("          " + rounding_line(arch, params, task, episodes, seed, n_rays, np))
    return ratios


def rounding_line(arch, params, task, episodes, seed, n_rays, np) -> str:  # type: ignore[no-untyped-def]
    """How a plain GEMM over the observations of the reference's episodes rounds against the
    batch-of-one forward, and how ``forward_rows`` does (it must not differ)."""
    from experiment.runs.evaluate import greedy_policy, play_episodes
    from game.env import CollisionAvoidanceEnv
    from protocol.models import forward, forward_rows

    seen = []
    act = greedy_policy(arch, params)

    def watching(observation):  # type: ignore[no-untyped-def]
        seen.append(observation)
        return act(observation)

    env = CollisionAvoidanceEnv(task, "rays", n_rays=n_rays)
    for _ in play_episodes(env, watching, episodes, seed):
        pass
    obs = np.array(seen)
    one = np.concatenate([forward(arch, params, row[None]) for row in obs])
    gemm = np.concatenate([forward(arch, params, obs[i:i + episodes])
                           for i in range(0, len(obs), episodes)])
    rows = forward_rows(arch, params, obs)
    ordered = np.sort(one, axis=1)
    return (f"over its {len(obs)} observations, a GEMM in blocks of {episodes} rows against "
            f"the batch-of-one forward: {int((gemm != one).any(axis=1).sum())} rows differ, max "
            f"|dQ| {float(np.abs(gemm - one).max()):.2e}, {int((gemm.argmax(1) != one.argmax(1)).sum())} "
            f"argmax flips, smallest lead {float((ordered[:, -1] - ordered[:, -2]).min()):.1e}; "
            f"forward_rows: {int((rows != one).any(axis=1).sum())} rows differ")
