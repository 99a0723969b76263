"""Playing episodes outside training, with numpy only (no learner, no torch): the one episode
loop, and greedy evaluation of a network, one episode at a time or all together.

:func:`play_episodes` is the loop that ``demo``, a task's levels (a uniform-random and a
straight-ahead policy, ``experiment/runs/levels.py``), greedy evaluation (:func:`play`) and a fresh
greedy video (``experiment/runs/video.py``) all run: reset with ``seed`` once, then a plain reset
before each further episode, and step a policy until the episode is terminated or truncated.
Layouts are drawn from ``seed``: the same seed gives the same layouts, whatever the policy does
(the environment draws a layout only at a reset). A policy that draws random actions takes its
own generator, so the layouts and the actions are separate streams.

Greedy evaluation of a rays network plays its episodes together (:func:`play_greedy`): the
layouts are drawn first, from the same stream and in the same order as :func:`play_episodes`
draws them (``layouts_of``: the environment draws nothing else), then each step is one batched
forward over the live episodes and one vectorised step of them (``game.batch.EpisodeBatch``,
bit for bit the env's game). The episodes are exactly those of the one-at-a-time loop, which stays
as the reference (``batched=False``): same layouts, actions, outcomes, returns and lengths, so an
``eval.jsonl`` is byte-identical. The one risk is the forward: a GEMM over the live rows rounds
differently from the batch-of-one GEMV in the last bits (measured over 194,000 greedy steps of
five weight sets on three tasks: 99% of the rows, by up to 1.5e-5 on a trained network, where the
best action led by as little as 5e-6; no flip seen, but nothing rules one out), which could flip
an argmax at a near-tie. So the batched forward is ``protocol.models.forward_rows``: one call,
but for each row the same GEMV, with the same arguments, as the reference's batch of one, hence
the same bits (so ``Episode.values`` are the same too).
(A certified alternative, a GEMM with a rigorous rounding bound and the reference's forward for
the rows it cannot decide, was tried: the bound is ~2,000 times the actual differences, and
left ~40% of a trained network's rows undecided.) Pixels networks play one episode at a time.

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

from game.batch import EpisodeBatch
from game.env import CollisionAvoidanceEnv, observation_shape
from game.policy import greedy
from game.rays import DEFAULT_N_RAYS
from game.world import N_ACTIONS, Layout, Task, get_task, sample_layout
from protocol.checkpoint import CheckpointError
from protocol.models import CNNS, ArchSpec, check_params, forward, forward_rows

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


def layouts_of(task: str | Task, episodes: int, seed: int) -> list[Layout]:
    """The layouts :func:`play_episodes` plays from ``seed``: ``env.reset(seed=seed)`` starts a
    generator ``default_rng(seed)`` and each reset draws one ``sample_layout`` from it, nothing
    else (tested against the env's resets for every task); drawn here without the observations
    the resets would make."""
    rng = np.random.default_rng(seed)
    return [sample_layout(get_task(task), rng) for _ in range(episodes)]


def greedy_many(arch: ArchSpec, params: Mapping[str, np.ndarray],
                obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(actions (B,), their Q values (B,)) of a batch of ray observations: on each row what
    ``greedy_policy`` gives on that row alone, bit for bit (``forward_rows``)."""
    q = forward_rows(arch, params, obs)
    actions = q.argmax(axis=1)  # the lowest index on ties, as game.policy.greedy
    return actions, q[np.arange(len(q)), actions]


def play_greedy(arch: ArchSpec, params: Mapping[str, np.ndarray], task: str | Task, episodes: int,
                seed: int, n_rays: int = DEFAULT_N_RAYS) -> list[Episode]:
    """The greedy episodes ``play_episodes(env, greedy_policy(arch, params), episodes, seed)``
    plays, all together (module docstring), in index order. A rays network only."""
    check_params(arch, params)
    if arch.is_cnn:
        raise ValueError(f"play_greedy: rays networks only, got {arch.name}")
    layouts = layouts_of(task, episodes, seed)
    batch = EpisodeBatch(task, layouts, n_rays)
    steps: list[tuple[np.ndarray, ...]] = []  # per step: episodes, actions, rewards, Q values
    ends: dict[int, dict[str, Any]] = {}
    while len(batch.live):
        chosen, q = greedy_many(arch, params, batch.observe())
        step = batch.step(chosen)
        steps.append((step.episodes, chosen, step.rewards, q))
        for j, outcome in enumerate(step.outcomes):
            if outcome is not None:
                i = int(step.episodes[j])
                ends[i] = {"outcome": outcome, "collided_with": step.collided_with[j],
                           "steps": batch.steps, "pose": batch.poses[i]}
    which, actions, rewards, values = (np.concatenate(column) if steps else np.zeros(0)
                                       for column in zip(*steps))
    order = np.argsort(which, kind="stable")  # by episode, each in step order
    bounds = np.cumsum(np.bincount(which.astype(int), minlength=len(layouts))).tolist()
    actions, rewards, values = (column[order].tolist() for column in (actions, rewards, values))
    played = []
    for i, layout in enumerate(layouts):
        first, last = (bounds[i - 1] if i else 0), bounds[i]
        total = 0.0
        for r in rewards[first:last]:
            total += r  # summed in order from 0.0, as play_episodes does
        played.append(Episode(i, layout, tuple(actions[first:last]), tuple(rewards[first:last]),
                              tuple(values[first:last]), total, ends[i]))
    return played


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
         recorder=None, batched: bool = True,
         frames: int = 0) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """Success rate, returns, lengths and outcome counts of ``episodes`` greedy episodes of the
    network ``(arch, params)`` on layouts drawn from ``seed``; each episode goes to
    ``recorder`` (a ``game.recording.EpisodeRecorder``) if one is given. A rays network plays
    its episodes together unless ``batched`` is False (the one-at-a-time reference; the same
    episodes, see the module docstring). A recorded episode's ``frames`` is ``frames``: the
    frames the network had been trained on (an evaluation episode acts on no run's clock)."""
    if batched and not arch.is_cnn:
        played: Iterator[Episode] | list[Episode] = play_greedy(arch, params, task, episodes,
                                                                seed, n_rays)
    else:
        env = CollisionAvoidanceEnv(task, obs_mode_of(arch.name), n_rays=n_rays)
        played = play_episodes(env, greedy_policy(arch, params), episodes, seed)
    outcomes: Counter[str] = Counter()
    returns, lengths = [], []
    for episode in played:
        if recorder:  # as an evaluation episode: ε 0, every step exploiting, no Q values kept
            recorder.start(episode.index, frames, "eval", episode.layout)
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
    """:func:`play` of a checkpoint file, or of a learner state's online network; a missing one
    names what its run holds instead (``experiment/runs/candidates.py``). With ``record_dir`` (a run
    directory) every episode is recorded there as an "eval" recording."""
    from experiment.runs.candidates import load_network
    from game.recording import EpisodeRecorder

    arch, params, meta = load_network(Path(checkpoint))
    version = meta.get("version", "")  # the frames the weights were trained on, where it says
    obs_mode = obs_mode_of(arch.name)
    check_fits(arch.in_shape, obs_mode, n_rays, Path(checkpoint))
    recorder = EpisodeRecorder(record_dir, 1, task=task, obs=obs_mode, n_rays=n_rays) \
        if record_dir else None
    try:
        result = play(arch, params, task, episodes, seed, n_rays, recorder,
                      frames=int(version) if version.isdigit() else 0)
    finally:
        if recorder:
            recorder.close()
    return {"checkpoint": str(checkpoint), **result}
