"""Greedy evaluation of a network, with numpy only (no learner, no torch).

The checkpoint's architecture must fit the environment: a pixels network on a pixels game, a
rays network on a rays game with the same number of rays; anything else is a clear error.
Layouts are drawn from ``seed``: the same seed gives the same layouts, whatever the network does
(the environment draws a layout only at a reset).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from game.env import CollisionAvoidanceEnv, observation_shape
from game.policy import greedy
from protocol.checkpoint import CheckpointError, load_weights
from protocol.models import CNNS, ArchSpec, q_values


def obs_mode_of(arch_name: str) -> str:
    return "pixels" if arch_name in CNNS else "rays"


def check_fits(arch_in_shape: tuple[int, ...], obs: str, n_rays: int, path: Path) -> None:
    want = observation_shape(obs, n_rays)
    if tuple(arch_in_shape) != want:
        raise CheckpointError(f"checkpoint {path} takes observations of shape {tuple(arch_in_shape)}"
                              f" but a {obs} game with {n_rays} rays gives {want}")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% at z = 1.96); (nan, nan) at n 0.
    Unlike the normal approximation it stays inside [0, 1] and is not degenerate at 0 or n."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def play(arch: ArchSpec, params: Mapping[str, np.ndarray], task: str = "source",
         episodes: int = 100, seed: int = 1_000_003, n_rays: int = 24,
         recorder=None) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """Success rate, returns, lengths and outcome counts of ``episodes`` greedy episodes of the
    network ``(arch, params)`` on layouts drawn from ``seed``; each episode goes to
    ``recorder`` (a ``game.recording.EpisodeRecorder``) if one is given."""
    obs_mode = obs_mode_of(arch.name)
    env = CollisionAvoidanceEnv(task, obs_mode, n_rays=n_rays)
    outcomes: Counter[str] = Counter()
    returns, lengths = [], []
    obs, _ = env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            obs, _ = env.reset()
        if recorder:
            recorder.start(episode, 0, "eval", env.layout)
        total, done, info = 0.0, False, {}
        while not done:
            action = greedy(q_values(arch, params, obs[None])[0])
            obs, reward, terminated, truncated, info = env.step(action)
            total += reward
            done = terminated or truncated
            if recorder:
                recorder.step(action, reward, 0.0, 0)
        if recorder:
            recorder.end(info["outcome"], info["collided_with"], total)
        outcomes[info["outcome"] + (f"_{info['collided_with']}" if info["collided_with"] else "")] += 1
        returns.append(total)
        lengths.append(info["steps"])
    return {"task": task, "episodes": episodes, "seed": seed,
            "success_rate": outcomes["goal"] / episodes if episodes else float("nan"),
            "mean_return": float(np.mean(returns)) if returns else float("nan"),
            "mean_length": float(np.mean(lengths)) if lengths else float("nan"),
            "outcomes": dict(sorted(outcomes.items()))}


def evaluate(checkpoint: Path, task: str = "source", episodes: int = 100, seed: int = 1_000_003,
             n_rays: int = 24, record_dir: Path | None = None) -> dict[str, object]:
    """:func:`play` of a checkpoint file. With ``record_dir`` (a run directory) every episode is
    recorded there as an "eval" replay."""
    from game.recording import EpisodeRecorder

    arch, params, _ = load_weights(Path(checkpoint))
    obs_mode = obs_mode_of(arch.name)
    check_fits(arch.in_shape, obs_mode, n_rays, Path(checkpoint))
    recorder = EpisodeRecorder(record_dir, 1, task=task, obs=obs_mode, n_rays=n_rays) \
        if record_dir else None
    try:
        result = play(arch, params, task, episodes, seed, n_rays, recorder)
    finally:
        if recorder:
            recorder.close()
    return {"checkpoint": str(checkpoint), **result}
