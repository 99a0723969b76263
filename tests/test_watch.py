"""``watch`` (experiment/watch.py): the live window's driver choice, its whole loop on SDL's
dummy driver, and the one line it gives where there is no display."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from experiment.watch import display_driver, show
from protocol.checkpoint import save_weights
from protocol.models import ArchSpec, init_params

ROOT = Path(__file__).resolve().parents[1]


def test_the_driver_follows_the_display_and_never_picks_dummy_for_a_window() -> None:
    assert display_driver({}) is None
    assert display_driver({"SDL_VIDEODRIVER": "dummy"}) is None  # what game/render.py sets
    assert display_driver({"DISPLAY": ":0"}) == "x11"
    assert display_driver({"WAYLAND_DISPLAY": "wayland-0", "DISPLAY": ":0"}) == "wayland"
    assert display_driver({"SDL_VIDEODRIVER": "kmsdrm"}) == "kmsdrm"  # the user's choice


def checkpoint(tmp_path: Path) -> Path:
    arch = ArchSpec("dueling_mlp", (27,), 7, (16,))
    path = tmp_path / "net.safetensors"
    save_weights(path, arch, init_params(arch, np.random.default_rng(0)), {"version": "0"})
    return path


def test_the_window_loop_shows_every_frame_of_each_episode(tmp_path: Path) -> None:
    from experiment.runs.video import rollout
    from game.recording import resimulate
    from game.video import render_frames

    path = checkpoint(tmp_path)
    want = sum(sum(1 for _ in render_frames(resimulate(rollout(path, "source", seed)), hold_seconds=0.0,
                                            fps=1000, title=f"seed {seed}")) for seed in (0, 1))
    before = os.environ.get("SDL_VIDEODRIVER")
    try:
        assert show(path, "source", [0, 1], fps=1000, driver="dummy", hold_seconds=0.0) == want
        assert show(path, "source", [0, 1], fps=1000, driver="dummy", max_frames=5,
                    hold_seconds=0.0) == 5
    finally:
        if before is None:
            os.environ.pop("SDL_VIDEODRIVER", None)
        else:
            os.environ["SDL_VIDEODRIVER"] = before


def test_without_a_display_it_says_so_and_how_to_get_a_video(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY",
                                                             "SDL_VIDEODRIVER")}
    path = checkpoint(tmp_path)
    out = subprocess.run([sys.executable, str(ROOT / "launch.py"), "watch", str(path)], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: watch: no display here")
    assert f"replay --checkpoint {path} --task source" in lines[0]
