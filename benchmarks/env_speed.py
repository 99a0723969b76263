"""Environment steps per second on one core, for each observation mode and task.

Random actions, with resets counted in (a reset draws a layout and renders the first frame).
Targets (issue 2): >= 10,000 steps/s with pixels, >= 20,000 steps/s with rays.
"""

from __future__ import annotations

import numpy as np

from benchmarks.common import median_rate, pin_to_one_core
from game.env import OBS_MODES, CollisionAvoidanceEnv

TARGETS = {"pixels": 10_000, "rays": 20_000}


def env_rate(task: str, obs: str, steps: int, repeats: int, seed: int = 0) -> tuple[float, list[float]]:
    env = CollisionAvoidanceEnv(task, obs)
    actions = np.random.default_rng(seed).integers(7, size=steps).tolist()

    def work() -> int:
        env.reset(seed=seed)
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return steps

    work()  # warm-up
    return median_rate(work, repeats)


def main(steps: int = 20_000, repeats: int = 5) -> list[dict[str, object]]:
    cpu = pin_to_one_core()
    print(f"env steps/s on one core (cpu {cpu}), median of {repeats} runs of {steps} steps")
    rows = []
    for obs in OBS_MODES:
        for task in ("source", "target"):
            median, rates = env_rate(task, obs, steps, repeats)
            verdict = "meets" if median >= TARGETS[obs] else "MISSES"
            print(f"  {obs:6s} {task:6s} {median:10,.0f} steps/s  (runs: "
                  f"{', '.join(f'{r:,.0f}' for r in rates)})  {verdict} target {TARGETS[obs]:,}")
            rows.append({"obs": obs, "task": task, "median": median, "runs": rates})
    return rows
