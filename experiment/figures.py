"""The paper's Figs. 6, 7 and 8 from already-computed curves (matplotlib, Agg backend, PNG files).

fig6_mean_reward  mean smoothed total reward per configuration with its 95% bootstrap band
fig7_seeds        one panel per transfer period: its per-seed curves and the baselines' means
fig8_std          standard deviation across seeds of the smoothed curves, per configuration

The x axis is the block index, in units of `block` episodes (the paper's "×100 episodes").
Colours follow the paper: 150k yellow, 300k blue, 700k green, 1M pink, copy expert red,
bootstrap dark red. Nothing here computes statistics; `experiment.report` does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: files only, never a window
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

DPI = 150
PAPER_COLOURS = {"bootstrap": "#8b0000", "copy_expert": "#e41a1c"}
TRANSFER_COLOURS = {150_000: "#e6b800", 300_000: "#1f5fbf", 700_000: "#2ca02c",
                    1_000_000: "#e377c2"}  # keyed by the paper's transfer period [frames]
SPARE_COLOURS = ("#9467bd", "#17becf", "#7f7f7f", "#bcbd22", "#8c564b")


@dataclass(frozen=True)
class CurveSet:
    """One configuration's curves, ready to draw; every array has one value per block."""

    name: str  # configuration name, e.g. "transfer_300k"
    label: str  # legend label, e.g. "T_tran 300k"
    colour: str  # matplotlib colour
    runs: np.ndarray  # (seeds × x) smoothed total reward of each run   [return]
    seeds: tuple[int, ...]  # seed of each row of runs
    mean: np.ndarray  # (x,) mean over seeds                             [return]
    low: np.ndarray  # (x,) lower end of the 95% bootstrap band           [return]
    high: np.ndarray  # (x,) upper end                                    [return]
    std: np.ndarray  # (x,) standard deviation across seeds (ddof 1)      [return]


def colour_for(kind: str, paper_transfer_period: int | None, index: int) -> str:
    """The paper's colour for a configuration; a spare one for periods the paper did not run."""
    if kind in PAPER_COLOURS:
        return PAPER_COLOURS[kind]
    if paper_transfer_period in TRANSFER_COLOURS:
        return TRANSFER_COLOURS[paper_transfer_period]
    return SPARE_COLOURS[index % len(SPARE_COLOURS)]


def _x_label(block: int) -> str:
    return f"episodes (×{block})"


def _no_data(ax: plt.Axes, what: str) -> None:
    ax.text(0.5, 0.5, f"no complete runs: {what}", ha="center", va="center",
            transform=ax.transAxes, fontsize=11, color="0.3")


def _save(fig: plt.Figure, path: Path) -> Path:
    path = Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def fig6_mean_reward(curves: Sequence[CurveSet], block: int, path: Path,
                     levels: tuple[float, float] | None = None) -> Path:
    """Fig. 6: mean smoothed total reward per configuration vs episodes/block, with bands;
    `levels` (random, expert return) are drawn as dotted reference lines when known."""
    fig, ax = plt.subplots(figsize=(8.0, 5.0))
    for c in curves:
        x = np.arange(len(c.mean))
        ax.fill_between(x, c.low, c.high, color=c.colour, alpha=0.18, linewidth=0)
        ax.plot(x, c.mean, color=c.colour, linewidth=2.0, label=f"{c.label} (n={len(c.seeds)})")
    if levels is not None:
        for value, text, style in zip(levels, ("random policy", "expert"), (":", "-.")):
            ax.axhline(value, color="0.35", linestyle=style, linewidth=1.0,
                       label=f"{text} level ({value:.0f})")
    if not curves:
        _no_data(ax, "nothing to plot")
    ax.set_title("Fig. 6 — mean learning curve per configuration (target task)\n"
                 "smoothed total reward, mean over seeds, 95% bootstrap band", fontsize=11)
    ax.set_xlabel(_x_label(block))
    ax.set_ylabel("total reward per episode (smoothed)")
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(loc="best", fontsize=9, framealpha=0.9)
    return _save(fig, path)


def fig7_seeds(transfer: Sequence[CurveSet], baselines: Sequence[CurveSet], block: int,
               path: Path) -> Path:
    """Fig. 7: one panel per transfer configuration with its per-seed curves (one colour per
    seed) and the baselines' mean curves (red: copy expert, dark red: bootstrap)."""
    panels = max(1, len(transfer))
    cols = 2 if panels > 1 else 1
    rows = int(np.ceil(panels / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 3.8 * rows), sharex=True,
                             sharey=True, squeeze=False)
    letters = "abcdefghijklmnopqrstuvwxyz"
    for i, ax in enumerate(axes.flat):
        if i >= len(transfer):
            if not transfer:
                _no_data(ax, "no transfer configuration")
            else:
                ax.set_visible(False)
            continue
        c = transfer[i]
        seed_colours = plt.cm.viridis(np.linspace(0.0, 0.9, max(1, len(c.seeds))))
        for run, seed, colour in zip(c.runs, c.seeds, seed_colours):
            ax.plot(np.arange(len(run)), run, color=colour, linewidth=1.0, alpha=0.85,
                    label=f"seed {seed}")
        for b in baselines:
            ax.plot(np.arange(len(b.mean)), b.mean, color=b.colour, linewidth=2.2,
                    linestyle="--", label=f"{b.label} (mean)")
        ax.set_title(f"({letters[i % 26]}) {c.label}", fontsize=11)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=7, ncol=2, framealpha=0.9)
    for ax in axes[-1]:
        ax.set_xlabel(_x_label(block))
    for ax in axes[:, 0]:
        ax.set_ylabel("total reward (smoothed)")
    fig.suptitle("Fig. 7 — learning curves of every seed, per transfer period", fontsize=12)
    return _save(fig, path)


def fig8_std(curves: Sequence[CurveSet], block: int, path: Path,
             variance_stop: int | None = None) -> Path:
    """Fig. 8: standard deviation across seeds of the smoothed curves vs episodes/block;
    `variance_stop` marks the end of the range averaged for the variance claim."""
    fig, ax = plt.subplots(figsize=(9.5, 5.0))
    drawn = [c for c in curves if len(c.seeds) >= 2]
    for c in drawn:
        ax.plot(np.arange(len(c.std)), c.std, color=c.colour, linewidth=2.0,
                label=f"{c.label} (n={len(c.seeds)})")
    if variance_stop is not None and drawn:
        ax.axvspan(-0.5, variance_stop - 0.5, color="0.5", alpha=0.08, linewidth=0,
                   label="range averaged for the variance claim")
    if not drawn:
        _no_data(ax, "needs two seeds or more")
    ax.set_title("Fig. 8 — standard deviation across seeds of the smoothed learning curves",
                 fontsize=11)
    ax.set_xlabel(_x_label(block))
    ax.set_ylabel("std across seeds of total reward (smoothed)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    if drawn:
        # Outside the axes: the peaks of the std curves sit wherever learning is fastest.
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, frameon=False)
    return _save(fig, path)
