"""What the evaluator costs training: ``train`` with evaluation on and off, alternating.

Each pair runs the same quick-profile config twice, once with ``eval.period`` as the profile has
it (a point every 2,500 frames, 50 greedy episodes) and once with 0, in alternating order so that
machine noise hits both alike. Measured per run: the training frames/s after ``warmup`` frames
(from ``learner_metrics.jsonl``, as ``bench pipeline`` does) and the wall time until ``train``
returns, which includes the evaluator's catching up after the last frame. The figures are
medians over pairs of the per-pair ratios (on / off). Target (issue 11): frames/s cost <= 10%.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

from experiment.config import RunConfig, quick_profile, with_overrides
from learner.backends import DEFAULT_BACKEND


def one_run(config: RunConfig, warmup: int, backend: str) -> tuple[float, float, int]:
    """(frames/s after warmup, wall seconds, evaluation points) of one ``train``."""
    from experiment.run import train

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
