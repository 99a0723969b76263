"""Playing episodes outside training, with numpy only (no learner, no torch): the one episode
loop, and greedy evaluation of a network.

:func:`play_episodes` is the loop that ``demo``, a task's levels (a uniform-random and a
straight-ahead policy, ``experiment/levels.py``), greedy evaluation (:func:`play`) and a fresh
greedy replay (``experiment/replay.py``) all run: reset with ``seed`` once, then a plain reset
before each further episode, and step a policy until the episode is terminated or truncated.
Layouts are drawn from ``seed``: the same seed gives the same layouts, whatever the policy does
(the environment draws a layout only at a reset). A policy that draws random actions takes its
own generator, so the layouts and the actions are separate streams.

The checkpoint's architecture must fit the environment: a pixels network on a pixels game, a
rays network on a rays game with the same number of rays; anything else is a clear error.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from game.env import CollisionAvoidanceEnv, observation_shape
from game.policy import greedy
from game.rays import DEFAULT_N_RAYS
from game.world import N_ACTIONS, Layout
from protocol.checkpoint import CheckpointError, load_weights
from protocol.models import CNNS, ArchSpec, check_params, forward

# Layouts of a greedy evaluation unless told; a run's final one plays on its seed plus this.
EVAL_SEED = 1_000_003

#: A policy: the observation -> (the action, its Q value, or None for a policy without values).
Policy = Callable[[np.ndarray], tuple[int, float | None]]


@dataclass(frozen=True)
class Episode:
    """One finished episode of :func:`play_episodes`."""

    index: int  # 0, 1, ... in the order played
    layout: Layout  # the obstacles it was played on
    actions: tuple[int, ...]  # one per step
    rewards: tuple[float, ...]  # one per step
    values: tuple[float | None, ...]  # the Q value of each action taken (None: no values)
    episode_return: float  # the rewards summed in order from 0.0
    info: dict[str, Any]  # the last step's info: outcome, collided_with, steps, ...

    @property
    def outcome(self) -> str:
        """The outcome, with what was hit: "goal", "collision_wall", ..."""
        return self.info["outcome"] + (f"_{self.info['collided_with']}"
                                       if self.info["collided_with"] else "")


def play_episodes(env: CollisionAvoidanceEnv, policy: Policy, episodes: int,
                  seed: int) -> Iterator[Episode]:
    """``episodes`` episodes of ``policy`` on ``env``, layouts drawn from ``seed``, each yielded
    as it ends."""
    observation, _ = env.reset(seed=seed)
    for index in range(episodes):
        if index:
            observation, _ = env.reset()  # the layout stream goes on: no new seed
        layout = env.layout
        actions: list[int] = []
        rewards: list[float] = []
        values: list[float | None] = []
        total, done, info = 0.0, False, {}
        while not done:
            action, value = policy(observation)
            observation, reward, terminated, truncated, info = env.step(action)
            actions.append(action)
            rewards.append(reward)
            values.append(value)
            total += reward
            done = terminated or truncated  # a truncated episode ends here too
        yield Episode(index, layout, tuple(actions), tuple(rewards), tuple(values), total, info)


def random_policy(rng: np.random.Generator) -> Policy:
    """Uniformly random actions, one draw of ``rng`` per step."""
    return lambda _: (int(rng.integers(N_ACTIONS)), None)


def constant_policy(action: int) -> Policy:
    """Always ``action``."""
    return lambda _: (action, None)


def greedy_policy(arch: ArchSpec, params: Mapping[str, np.ndarray]) -> Policy:
    """The greedy action of the network ``(arch, params)`` and its Q value. The params are
    checked here, once; each step's forward pass is unchecked (the env's observations are the
    network's, which ``check_fits`` saw to)."""
    check_params(arch, params)

    def act(observation: np.ndarray) -> tuple[int, float | None]:
        q = forward(arch, params, observation[None])[0]
        action = greedy(q)
        return action, float(q[action])

    return act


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
         episodes: int = 100, seed: int = EVAL_SEED, n_rays: int = DEFAULT_N_RAYS,
         recorder=None) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """Success rate, returns, lengths and outcome counts of ``episodes`` greedy episodes of the
    network ``(arch, params)`` on layouts drawn from ``seed``; each episode goes to
    ``recorder`` (a ``game.recording.EpisodeRecorder``) if one is given."""
    env = CollisionAvoidanceEnv(task, obs_mode_of(arch.name), n_rays=n_rays)
    outcomes: Counter[str] = Counter()
    returns, lengths = [], []
    for episode in play_episodes(env, greedy_policy(arch, params), episodes, seed):
        if recorder:  # as an evaluation episode: ε 0, every step exploiting, no Q values kept
            recorder.start(episode.index, 0, "eval", episode.layout)
            for action, reward in zip(episode.actions, episode.rewards):
                recorder.step(action, reward, 0.0, 0)
            recorder.end(episode.info["outcome"], episode.info["collided_with"],
                         episode.episode_return)
        outcomes[episode.outcome] += 1
        returns.append(episode.episode_return)
        lengths.append(episode.info["steps"])
    return {"task": task, "episodes": episodes, "seed": seed,
            "success_rate": outcomes["goal"] / episodes if episodes else float("nan"),
            "mean_return": float(np.mean(returns)) if returns else float("nan"),
            "mean_length": float(np.mean(lengths)) if lengths else float("nan"),
            "outcomes": dict(sorted(outcomes.items()))}


def evaluate(checkpoint: Path, task: str = "source", episodes: int = 100, seed: int = EVAL_SEED,
             n_rays: int = DEFAULT_N_RAYS, record_dir: Path | None = None) -> dict[str, object]:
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
