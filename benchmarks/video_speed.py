"""``launch.py bench video``: seconds to render a recorded episode into video frames, and to
render and encode it to MP4 (``game/video.py``), medians of several repeats. The episode is made
here, not recorded: :func:`benchmark_recording` drives the agent in a circle for as many steps as
asked, with every part of the overlay drawn."""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from game.recording import Recording, resimulate
from game.video import render_frames, write_video
from game.world import TASKS, Layout


def benchmark_recording(steps: int = 300) -> Recording:
    """A ``steps``-step episode that survives to its step limit: the agent circles near its start.

    Action 0 turns on a circle of radius v / (2 sin(ω / 2)) ≈ 14 px, clear of walls and of the
    obstacle; branches and ε vary so that every part of the overlay is drawn.
    """
    task = dataclasses.replace(TASKS["source"], name="benchmark", step_limit=steps)
    rng = np.random.default_rng(0)
    return Recording(
        task=task, obs="rays", n_rays=24, episode=1230, frames=456_789, kind="train",
        layout=Layout(np.array([[200.0, 200.0, 30.0]])), actions=(0,) * steps,
        epsilon=tuple(np.linspace(0.5, 0.4, steps).tolist()),
        branch=tuple(rng.integers(3, size=steps).tolist()),
        q_max=tuple(rng.normal(10.0, 3.0, size=steps).tolist()), outcome="timeout",
        collided_with=None, episode_return=-float(steps))


def benchmark(steps: int = 300, repeats: int = 3) -> dict[str, float]:
    """Seconds to render a ``steps``-step episode, and to render and encode it to MP4 (medians)."""
    episode = resimulate(benchmark_recording(steps))
    render_s, total_s, size = [], [], 0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "benchmark.mp4"
        for _ in range(repeats):
            started = time.perf_counter()
            frames = sum(1 for _ in render_frames(episode))
            render_s.append(time.perf_counter() - started)
            started = time.perf_counter()
            write_video(render_frames(episode), out)
            total_s.append(time.perf_counter() - started)
            size = out.stat().st_size
    return {"steps": steps, "frames": frames, "repeats": repeats,
            "render_seconds": statistics.median(render_s),
            "render_encode_seconds": statistics.median(total_s),
            "mp4_bytes": size}
