"""``launch.py replay``: watch a recorded episode, or a fresh greedy one, as an MP4 or GIF.

Three uses::

    launch.py replay RUN_DIR --episode N --out episode.mp4 [--kind eval] [--scale 1.5] [--fps 30]
    launch.py replay --checkpoint FILE --task target --seed S --out greedy.mp4
    launch.py replay RUN_DIR --list

The first re-simulates episode N of the run from its recording (``game.recording``) and checks it
reproduces; the second plays one greedy episode with a saved network (numpy only, no learner);
the third prints the recorded episodes. The output's extension picks the format (``game.video``).
Every failure the user can cause is a one-line error.
"""

from __future__ import annotations

from pathlib import Path

import click

from experiment.runs.candidates import DEFAULT_TASK_HELP, task_for
from experiment.runs.evaluate import check_fits, greedy_policy, obs_mode_of, play_episodes
from game.env import OBS_MODES, CollisionAvoidanceEnv
from game.policy import EXPLOIT
from game.rays import DEFAULT_N_RAYS
from game.recording import (
    Recording, RecordingError, find_recording, load_recordings, resimulate,
)
from game.world import N_ACTIONS, TASKS, Task
from protocol.checkpoint import CheckpointError, load_weights


def rollout(checkpoint: Path, task: str | Task, seed: int, n_rays: int = DEFAULT_N_RAYS,
            obs: str | None = None) -> Recording:
    """One greedy episode of the network in ``checkpoint`` on a layout drawn from ``seed``.

    The observation mode is the network's (pixels for the CNN, rays for the MLP); ``obs``, when
    given, must agree with it. CheckpointError when the file is missing or the network does not
    fit the game. The recording is of kind "eval", episode 0, ``frames`` = the checkpoint's
    version (the frames it was trained on) when it says so.
    """
    path = Path(checkpoint)
    arch, params, meta = load_weights(path)
    mode = obs_mode_of(arch.name)
    if obs is not None and obs != mode:
        raise CheckpointError(f"checkpoint {path} is a {mode} network ({arch.name}); it cannot "
                              f"act on {obs} observations")
    check_fits(arch.in_shape, mode, n_rays, path)
    if arch.n_actions != N_ACTIONS:
        raise CheckpointError(f"checkpoint {path} has {arch.n_actions} actions, the game "
                              f"{N_ACTIONS}")
    env = CollisionAvoidanceEnv(task, mode, n_rays=n_rays)
    episode = next(play_episodes(env, greedy_policy(arch, params), 1, seed))
    steps = len(episode.actions)
    version = meta.get("version", "0")
    return Recording(
        task=env.task, obs=mode, n_rays=n_rays, episode=0,
        frames=int(version) if version.isdigit() else 0, kind="eval", layout=episode.layout,
        actions=episode.actions, epsilon=(0.0,) * steps, branch=(EXPLOIT,) * steps,
        q_max=episode.values, outcome=episode.info["outcome"],
        collided_with=episode.info["collided_with"],
        # The recording's own sum, not the loop's running total: Python 3.12's sum compensates.
        episode_return=sum(episode.rewards, 0.0))


def _table(recordings: list[Recording]) -> str:
    lines = [f"{'kind':5s} {'episode':>8s} {'frames':>11s} {'steps':>5s}  {'outcome':20s} "
             f"{'return':>7s}"]
    for r in recordings:
        outcome = r.outcome + (f" ({r.collided_with})" if r.collided_with else "")
        # An evaluation episode is not on the run's clock: its frames are the frames its
        # weights were trained on, and 0 there means not recorded (recordings before they were).
        frames = "n/a" if r.kind == "eval" and r.frames == 0 else f"{r.frames:,d}"
        lines.append(f"{r.kind:5s} {r.episode:8d} {frames:>11s} {r.steps:5d}  {outcome:20s} "
                     f"{r.episode_return:7.0f}")
    if any(r.kind == "eval" for r in recordings):
        lines.append("frames: of a train episode, the frames acted before it; of an eval "
                     "episode, the frames its weights were trained on (n/a: not recorded)")
    return "\n".join(lines)


@click.command("replay", short_help="Render a recorded or fresh episode to a video.")
@click.argument("run_dir", required=False, type=click.Path(path_type=Path))
@click.option("--episode", type=click.IntRange(min=0),
              help="Recorded episode to watch (its index in the run; see --list).")
@click.option("--kind", type=click.Choice(["train", "eval"]),
              help="Training or evaluation episodes of the run (default: train; with --list, "
                   "both unless given).")
@click.option("--list", "list_only", is_flag=True,
              help="Print the run's recorded episodes instead of rendering one.")
@click.option("--checkpoint", type=click.Path(dir_okay=False, path_type=Path),
              help="Play a fresh greedy episode with this network instead of a recorded one.")
@click.option("--task", type=click.Choice(sorted(TASKS)),
              help=f"Task of the fresh episode (with --checkpoint; {DEFAULT_TASK_HELP}).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the fresh episode's layout (with --checkpoint).")
@click.option("--obs", type=click.Choice(OBS_MODES),
              help="Observation mode the network must take (default: the checkpoint's own).")
@click.option("--n-rays", type=click.IntRange(min=4), default=DEFAULT_N_RAYS, show_default=True,
              help="Rays, for a rays network (with --checkpoint).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path),
              help="Video file to write: .mp4 (H.264), .webm (VP9) or .gif.")
@click.option("--scale", type=click.FloatRange(min=1.0, max=8.0), default=1.0, show_default=True,
              help="Size of the video relative to the 400x400 window (at most 8: 3200x3200).")
@click.option("--fps", type=click.IntRange(min=1, max=120), default=30, show_default=True,
              help="Frames (steps) per second.")
@click.option("--hold", type=click.FloatRange(min=0.0, max=60.0), default=1.0, show_default=True,
              help="Seconds the last frame, with the outcome, is held.")
def replay(run_dir: Path | None, episode: int | None, kind: str | None, list_only: bool,
           checkpoint: Path | None, task: str | None, seed: int, obs: str | None, n_rays: int,
           out: Path | None, scale: float, fps: int, hold: float) -> None:
    """Render an episode to a video: a recorded one of RUN_DIR (re-simulated exactly), or a fresh
    greedy one with --checkpoint. With --list, print RUN_DIR's recorded episodes."""
    if (run_dir is None) == (checkpoint is None):
        raise click.UsageError("give either RUN_DIR (a recorded episode) or --checkpoint FILE "
                               "(a fresh greedy episode)")
    try:
        if list_only:
            if run_dir is None:
                raise click.UsageError("--list needs RUN_DIR")
            recordings = [r for r in load_recordings(run_dir) if kind in (None, r.kind)]
            if not recordings:
                raise click.ClickException(f"no {kind + ' ' if kind else ''}episodes were "
                                           f"recorded in {run_dir}")
            click.echo(_table(recordings))
            return
        from game.video import VIDEO_SUFFIXES

        if out is None:
            raise click.UsageError("--out FILE (.mp4, .webm or .gif) is needed")
        if out.suffix.lower() not in VIDEO_SUFFIXES:
            raise click.UsageError(f"--out {out}: use a .mp4, .webm or .gif file")
        if run_dir is not None:
            if episode is None:
                raise click.UsageError("--episode N is needed with RUN_DIR (see --list)")
            recording = find_recording(run_dir, episode, kind or "train")
        else:
            if episode is not None:
                raise click.UsageError("--episode is for a recorded episode of RUN_DIR")
            task, why = task_for(checkpoint, task)
            recording = rollout(checkpoint, task, seed, n_rays=n_rays, obs=obs)
        from game.video import render_frames, write_video  # pygame only once there is work

        # A fresh episode says what played it: the layout's seed and the checkpoint.
        title, source = (f"greedy, seed {seed}", _short(checkpoint.name)) if checkpoint \
            else (None, None)
        frames = write_video(render_frames(resimulate(recording), scale=scale, hold_seconds=hold,
                                           fps=fps, title=title, source=source), out, fps=fps)
    except (RecordingError, CheckpointError) as exc:
        raise click.ClickException(str(exc)) from None
    outcome = recording.outcome + (f" ({recording.collided_with})" if recording.collided_with
                                   else "")
    what = (f"a fresh greedy episode of {checkpoint} (trained {recording.frames:,} frames), "
            f"layout seed {seed}, {task} task{why}" if checkpoint else
            f"{recording.kind} episode {recording.episode}")
    click.echo(f"{out}: {what}, {recording.steps} steps, {outcome}, return "
               f"{recording.episode_return:.0f} ({frames} frames)")


def _short(name: str, limit: int = 22) -> str:
    """A file name that fits the panel beside the step count."""
    return name if len(name) <= limit else name[:limit - 1] + "…"
