"""``watch``: an agent driving, live, in a window.

Each episode is one greedy rollout of the checkpoint (``experiment/runs/video.py``'s ``rollout``, on
a layout drawn from its seed), drawn frame by frame as the videos draw it (``game/video.py``'s
``render_frames``: the scene, the path so far, the step, the Q value, the outcome) and shown at
``fps`` in a pygame window. Closing the window or Esc stops it.

A window needs a display. The game itself always draws off-screen (``game/render.py`` sets SDL's
dummy video driver unless the environment names one), so this command picks a real driver
before pygame is loaded: ``SDL_VIDEODRIVER`` as the user set it, else wayland or x11 by
``WAYLAND_DISPLAY`` / ``DISPLAY``. With no display it says so in one line and gives the command
that writes the same episode to a video file instead. ``show`` takes any SDL driver, so the
tests run the whole loop on the dummy one.
"""

from __future__ import annotations

import os
from pathlib import Path

import click

from experiment.options import TASK_NAMES, fail


def display_driver(environ: dict[str, str] | None = None) -> str | None:
    """The SDL video driver a window can use here, or None when there is no display."""
    environ = dict(os.environ if environ is None else environ)
    chosen = environ.get("SDL_VIDEODRIVER")
    if chosen and chosen != "dummy":
        return chosen
    if environ.get("WAYLAND_DISPLAY"):
        return "wayland"
    if environ.get("DISPLAY"):
        return "x11"
    return None


def show(checkpoint: Path, task: str, seeds: list[int], fps: float, driver: str,
         max_frames: int | None = None, hold_seconds: float = 1.0) -> int:
    """Play one greedy episode per seed in a window on SDL ``driver``, each end held for
    ``hold_seconds``; the frames shown."""
    os.environ["SDL_VIDEODRIVER"] = driver  # SDL reads it when the display starts, below
    import pygame

    from experiment.runs.video import rollout
    from game.recording import resimulate
    from game.video import render_frames

    pygame.display.quit()  # a display the off-screen renderer started uses the dummy driver
    pygame.display.init()
    try:
        clock, screen, shown = pygame.time.Clock(), None, 0
        for seed in seeds:
            episode = resimulate(rollout(checkpoint, task, seed))
            for frame in render_frames(episode, hold_seconds=hold_seconds, fps=fps,
                                       title=f"seed {seed}"):
                if screen is None:
                    screen = pygame.display.set_mode((frame.shape[1], frame.shape[0]))
                    pygame.display.set_caption(f"watch {checkpoint} on {task}")
                for event in pygame.event.get():
                    if event.type == pygame.QUIT or (event.type == pygame.KEYDOWN
                                                     and event.key == pygame.K_ESCAPE):
                        return shown
                screen.blit(pygame.surfarray.make_surface(frame.swapaxes(0, 1)), (0, 0))
                pygame.display.flip()
                shown += 1
                if max_frames is not None and shown >= max_frames:
                    return shown
                clock.tick(fps)
        return shown
    finally:
        pygame.display.quit()


@click.command(short_help="An agent driving, live, in a window.")
@click.argument("checkpoint", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--task", type=click.Choice(TASK_NAMES), default="source",
              show_default=True, help="Which task to drive on.")
@click.option("--episodes", type=click.IntRange(min=1), default=3, show_default=True,
              help="Episodes, one layout each (seeds 0, 1, ...).")
@click.option("--fps", type=click.FloatRange(min=1, max=240), default=30, show_default=True)
def watch(checkpoint: Path, task: str, episodes: int, fps: float) -> None:
    """Greedy episodes of CHECKPOINT shown live in a window (needs a display; without one,
    says so and how to write a video instead)."""
    from protocol.checkpoint import CheckpointError

    driver = display_driver()
    if driver is None:
        fail(f"watch: no display here (neither DISPLAY nor WAYLAND_DISPLAY is set), so no "
             f"window can open; write the same episode to a video instead: python launch.py "
             f"replay --checkpoint {checkpoint} --task {task} --seed 0 --out agent.mp4")
    try:
        shown = show(checkpoint, task, list(range(episodes)), fps, driver)
    except CheckpointError as exc:
        fail(f"watch: {exc}")
    except Exception as exc:  # noqa: BLE001  (SDL's own errors: no such driver, display gone)
        fail(f"watch: could not open a window on SDL's {driver} driver: {exc}")
    click.echo(f"watch: showed {shown} frames of {episodes} episode(s)")
