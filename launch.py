#!/usr/bin/env python
"""The command line of the project: ``python launch.py --help`` lists every command."""

from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def cli() -> None:
    """Transfer reinforcement learning for collision avoidance (Liu and Jin), split into a game
    process and a learner process."""


@cli.command()
@click.option("--task", type=click.Choice(["source", "target"]), default="source", show_default=True,
              help="Which task to play.")
@click.option("--obs", type=click.Choice(["pixels", "rays"]), default="rays", show_default=True,
              help="Observation mode.")
@click.option("--episodes", type=click.IntRange(min=1), default=5, show_default=True,
              help="Episodes to play.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of layouts and actions.")
def demo(task: str, obs: str, episodes: int, seed: int) -> None:
    """Play a few episodes with uniformly random actions and print their outcomes."""
    import numpy as np

    from game.env import CollisionAvoidanceEnv

    env = CollisionAvoidanceEnv(task, obs)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            env.reset()
        total, done, info = 0.0, False, {}
        while not done:
            _, reward, terminated, truncated, info = env.step(int(rng.integers(7)))
            total += reward
            done = terminated or truncated
        what = info["outcome"] + (f" ({info['collided_with']})" if info["collided_with"] else "")
        click.echo(f"episode {episode}: {what:20s} steps {info['steps']:4d}  return {total:8.1f}")


@cli.group()
def bench() -> None:
    """Benchmarks that print figures (medians of several runs), not pass/fail tests."""


@bench.command("env")
@click.option("--steps", type=click.IntRange(min=100), default=20_000, show_default=True,
              help="Steps per run.")
@click.option("--repeats", type=click.IntRange(min=1), default=5, show_default=True,
              help="Runs per configuration; the median is reported.")
def bench_env(steps: int, repeats: int) -> None:
    """Environment steps per second on one core, pixels and rays, source and target."""
    from benchmarks.env_speed import main

    main(steps, repeats)


if __name__ == "__main__":
    cli()
