"""Greedy evaluation of a saved network, with numpy only (no learner, no torch).

The checkpoint's architecture must fit the environment: a pixels network on a pixels game, a
rays network on a rays game with the same number of rays; anything else is a clear error.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from game.env import CollisionAvoidanceEnv, observation_shape
from game.policy import greedy
from protocol.checkpoint import CheckpointError, load_weights
from protocol.models import q_values


def obs_mode_of(arch_name: str) -> str:
    return "pixels" if arch_name == "nature_dueling_cnn" else "rays"


def check_fits(arch_in_shape: tuple[int, ...], obs: str, n_rays: int, path: Path) -> None:
    want = observation_shape(obs, n_rays)
    if tuple(arch_in_shape) != want:
        raise CheckpointError(f"checkpoint {path} takes observations of shape {tuple(arch_in_shape)}"
                              f" but a {obs} game with {n_rays} rays gives {want}")


def evaluate(checkpoint: Path, task: str = "source", episodes: int = 100, seed: int = 1_000_003,
             n_rays: int = 24, record_dir: Path | None = None) -> dict[str, object]:
    """Success rate and returns of greedy episodes; layouts are drawn from ``seed``. With
    ``record_dir`` (a run directory) every episode is recorded there as an "eval" replay."""
    from game.recording import EpisodeRecorder

    arch, params, _ = load_weights(Path(checkpoint))
    obs_mode = obs_mode_of(arch.name)
    check_fits(arch.in_shape, obs_mode, n_rays, Path(checkpoint))
    env = CollisionAvoidanceEnv(task, obs_mode, n_rays=n_rays)
    outcomes: Counter[str] = Counter()
    returns, lengths = [], []
    recorder = EpisodeRecorder(record_dir, 1, task=task, obs=obs_mode, n_rays=n_rays) \
        if record_dir else None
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
    if recorder:
        recorder.close()
    return {"checkpoint": str(checkpoint), "task": task, "episodes": episodes, "seed": seed,
            "success_rate": outcomes["goal"] / episodes if episodes else float("nan"),
            "mean_return": float(np.mean(returns)) if returns else float("nan"),
            "mean_length": float(np.mean(lengths)) if lengths else float("nan"),
            "outcomes": dict(outcomes)}
