"""The small tools around a run: ``evaluate`` (greedy episodes of a saved network), ``plot``
(a run's curves) and ``demo`` (random play); added to the command line by ``launch.py``."""

from __future__ import annotations

from pathlib import Path

import click

from experiment.runs.candidates import DEFAULT_TASK_HELP, task_for
from experiment.runs.evaluate import EVAL_SEED
from experiment.options import TASK_NAMES, fail
from game.env import OBS_MODES
from game.rays import DEFAULT_N_RAYS


@click.command(short_help="Greedy episodes of a saved network: success rate.")
@click.argument("checkpoint", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--task", type=click.Choice(TASK_NAMES),
              help=f"Task to evaluate on ({DEFAULT_TASK_HELP}).")
@click.option("--episodes", type=click.IntRange(min=1), default=100, show_default=True,
              help="Greedy episodes.")
@click.option("--seed", type=click.IntRange(min=0), default=EVAL_SEED, show_default=True,
              help="Seed of the evaluation layouts.")
@click.option("--n-rays", type=click.IntRange(min=4), default=DEFAULT_N_RAYS, show_default=True,
              help="Rays, for a rays network.")
def evaluate(checkpoint, task, episodes, seed, n_rays) -> None:  # type: ignore[no-untyped-def]
    """Run greedy episodes with a saved network (or a learner state's) and print the success rate."""
    from experiment.runs.evaluate import evaluate as run_evaluate
    from protocol.checkpoint import CheckpointError

    task, why = task_for(checkpoint, task)
    try:
        result = run_evaluate(checkpoint, task=task, episodes=episodes, seed=seed, n_rays=n_rays)
    except CheckpointError as exc:
        fail(str(exc))
    click.echo(f"{result['success_rate']:.0%} success over {episodes} greedy episodes on the "
               f"{task} task{why}; mean return {result['mean_return']:.1f}, mean length "
               f"{result['mean_length']:.1f}; outcomes {result['outcomes']}")


@click.command(short_help="Plot runs' training return and evaluation success.")
@click.argument("run_dirs", nargs=-1, required=True,
                type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("curve.png"),
              show_default=True, help="Picture to write (.png, .pdf or .svg).")
@click.option("--label", "labels", multiple=True,
              help="Legend label of each run, in order (default: the directory's name).")
@click.option("--smooth", type=click.FloatRange(0.001, 0.5), default=0.02, show_default=True,
              help="Width of the training-return smoothing window, as a fraction of the run's "
                   "frames.")
def plot(run_dirs: tuple[Path, ...], out: Path, labels: tuple[str, ...], smooth: float) -> None:
    """Training return (per episode and smoothed) and evaluation success against frames, for one
    run or several overlaid."""
    from experiment.report.curves import plot_runs

    if labels and len(labels) != len(run_dirs):
        raise click.UsageError(f"{len(labels)} --label for {len(run_dirs)} run directories")
    try:
        plot_runs(list(run_dirs), out, list(labels) or None, smooth)
    except ValueError as exc:
        fail(str(exc))
    click.echo(f"wrote {out}")
    from experiment.runs.evaluator import EVAL_LOG, read_points

    for run_dir in run_dirs:
        if not read_points(run_dir / EVAL_LOG):
            click.echo(f"note: {run_dir} has no evaluation points, so its success panel is "
                       f"empty: start `python launch.py evaluator {run_dir}` beside its learner "
                       f"(train does), or evaluate a checkpoint with `python launch.py evaluate`",
                       err=True)


@click.command(short_help="Play a few episodes with random actions.")
@click.option("--task", type=click.Choice(TASK_NAMES), default="source", show_default=True,
              help="Which task to play.")
@click.option("--obs", type=click.Choice(OBS_MODES), default="rays", show_default=True,
              help="Observation mode.")
@click.option("--episodes", type=click.IntRange(min=1), default=5, show_default=True,
              help="Episodes to play.")
@click.option("--seed", type=click.IntRange(min=0, max=2**63 - 1), default=0, show_default=True,
              help="Seed of layouts and actions.")
def demo(task: str, obs: str, episodes: int, seed: int) -> None:
    """Play a few episodes with uniformly random actions and print their outcomes."""
    import numpy as np

    from experiment.runs.evaluate import play_episodes, random_policy
    from game.env import CollisionAvoidanceEnv

    env = CollisionAvoidanceEnv(task, obs)
    for episode in play_episodes(env, random_policy(np.random.default_rng(seed)), episodes, seed):
        info = episode.info
        what = info["outcome"] + (f" ({info['collided_with']})" if info["collided_with"] else "")
        click.echo(f"episode {episode.index}: {what:20s} steps {info['steps']:4d}  return "
                   f"{episode.episode_return:8.1f}")
    click.echo(NO_WINDOW, err=True)


# demo draws nothing: game/render.py runs pygame on SDL's dummy video driver (headless, always),
# so a newcomer who expects a window is told why there is none and how to see an agent drive.
NO_WINDOW = ("demo: no window: the game draws off-screen (pygame on SDL's dummy video driver), "
             "so these are random actions, in words. To watch an agent drive, live where there "
             "is a display: python launch.py watch RUN_DIR/checkpoints/best.safetensors; or "
             "write a video: python launch.py replay --checkpoint "
             "RUN_DIR/checkpoints/best.safetensors --task source --out agent.mp4 (or a recorded "
             "episode: python launch.py replay RUN_DIR --list)")
