"""A picture of one run, or of several overlaid: ``launch.py plot RUN_DIR [RUN_DIR ...]``.

Top panel: the training return of every episode against the frame count at its end (faint dots)
and its moving average over a window of ``smooth`` of the run's frames (a line), so the raw
values stay visible beside the summary. Bottom panel: the evaluator's greedy success rate at each
evaluation point (``eval.jsonl``), with its 95% Wilson interval as a band. One colour per run.
Reads only the run directories' files; needs no experiment.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: files only, never a window
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiment.runs.evaluate import wilson_interval  # noqa: E402
from experiment.runs.evaluator import EVAL_LOG, read_points  # noqa: E402

COLOURS = ("#1f5fbf", "#e41a1c", "#2ca02c", "#e6b800", "#9467bd", "#17becf", "#8c564b",
           "#e377c2", "#7f7f7f", "#bcbd22")


def read_episodes(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(frame count at each episode's end, its return) from ``episodes.jsonl``."""
    path = run_dir / "episodes.jsonl"
    frames, returns = [], []
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                break
            frames.append(e["frames"])
            returns.append(e["return"])
    return np.asarray(frames, dtype=float), np.asarray(returns, dtype=float)


def moving_average(x: np.ndarray, y: np.ndarray, window: float) -> np.ndarray:
    """Mean of the y whose x lie in (x_i - window, x_i], for each i (a trailing window)."""
    if not len(x):
        return y
    csum = np.concatenate([[0.0], np.cumsum(y)])
    lo = np.searchsorted(x, x - window, side="right")
    hi = np.arange(1, len(x) + 1)
    return (csum[hi] - csum[lo]) / (hi - lo)


def plot_runs(run_dirs: list[Path], out: Path, labels: list[str] | None = None,
              smooth: float = 0.02) -> Path:
    """Draw the runs into ``out``; ValueError if a directory holds neither episodes nor points."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True,
                                      gridspec_kw={"height_ratios": [3, 2]})
    unevaluated = []  # runs without evaluation points: said in the panel, not left blank
    for i, run_dir in enumerate(run_dirs):
        label = labels[i] if labels else run_dir.name
        colour = COLOURS[i % len(COLOURS)]
        frames, returns = read_episodes(run_dir)
        points = read_points(run_dir / EVAL_LOG)
        if not len(frames) and not points:
            raise ValueError(f"{run_dir} has no episodes.jsonl and no {EVAL_LOG}: not a run "
                             "directory, or a run that has not started")
        if len(frames):
            top.scatter(frames, returns, s=2, color=colour, alpha=0.15, linewidths=0)
            window = max(smooth * frames[-1], 1.0)
            top.plot(frames, moving_average(frames, returns, window), color=colour, lw=1.6,
                     label=label)
        if not points:
            unevaluated.append(label)
        if points:
            x = np.array([p["frame"] for p in points], dtype=float)
            rate = np.array([p["success_rate"] for p in points])
            bounds = np.array([wilson_interval(round(p["success_rate"] * p["episodes"]),
                                               p["episodes"]) for p in points])
            bottom.fill_between(x, bounds[:, 0], bounds[:, 1], color=colour, alpha=0.15, lw=0)
            bottom.plot(x, rate, marker="o", ms=3, color=colour, lw=1.4,
                        label=label if not len(frames) else None)
    top.set_ylabel("training return per episode")
    top.set_title(f"dots: each episode; line: mean over a trailing {smooth:.0%} of the run")
    top.grid(alpha=0.3)
    bottom.set_ylabel("greedy success (evaluator)")
    bottom.set_ylim(-0.02, 1.02)
    bottom.set_xlabel("frames")
    bottom.grid(alpha=0.3)
    bottom.set_title("band: 95% Wilson interval of each point", fontsize=9)
    if unevaluated:
        bottom.text(0.5, 0.5, "no evaluation points: " + ", ".join(unevaluated) + "\n(no "
                    "evaluator ran beside the learner: python launch.py evaluator RUN_DIR)",
                    transform=bottom.transAxes, ha="center", va="center", fontsize=8,
                    color="0.35")
    handles = top.get_legend_handles_labels()[0] + bottom.get_legend_handles_labels()[0]
    if handles:
        top.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=150)
    plt.close(fig)
    return out
