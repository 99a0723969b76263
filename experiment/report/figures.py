"""The paper's Figs. 6, 7 and 8 from already-computed curves (matplotlib, Agg backend, PNG files).

fig6  (a) training return per configuration: the raw mean over seeds at the paper's 500 points
      (faint) and its 0.9 smoothing (solid) with a 95% band over seeds; (b) greedy success at
      the evaluation points, mean over seeds with its 95% band
fig7  one panel per transfer period: its per-seed curves, raw (faint) and smoothed, and the
      baselines' means
fig8  standard deviation across seeds of the measured (2% block) training-return curves, the
      range of the variance claim shaded

The x axis is the run's frames. Colours follow the paper: 150k yellow, 300k blue, 700k green,
1M pink, copy expert red, bootstrap dark red. Nothing here decides anything; the analysis does.
"""

from __future__ import annotations

import textwrap

import warnings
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
MATCHED_COLOUR = "#7f7f7f"  # copy expert with matched exploration (grey)
SPARE_COLOURS = ("#9467bd", "#17becf", "#bcbd22", "#8c564b", "#393b79")


@dataclass(frozen=True)
class Series:
    """One configuration's curves, ready to draw."""

    name: str
    label: str
    colour: str
    kind: str
    seeds: tuple[int, ...]
    raw: np.ndarray  # (S, 500) training return per 1/500 of the budget
    smoothed: np.ndarray  # (S, 500) the same smoothed (0.9)
    blocks: np.ndarray  # (S, 50) training return per 2% block
    greedy: np.ndarray  # (S, 50) greedy success at each block's end (NaN where none)


def colour_for(kind: str, paper_transfer_period: int | None, index: int) -> str:
    """The paper's colour for a configuration; a spare one for periods the paper did not run."""
    if kind in PAPER_COLOURS:
        return PAPER_COLOURS[kind]
    if kind == "copy_matched":  # a control, not a transfer period: the paper has no colour for it
        return MATCHED_COLOUR
    if paper_transfer_period in TRANSFER_COLOURS:
        return TRANSFER_COLOURS[paper_transfer_period]
    return SPARE_COLOURS[index % len(SPARE_COLOURS)]


def band(runs: np.ndarray, rng: np.random.Generator, n: int = 1000) -> tuple[np.ndarray, ...]:
    """Mean over seeds and its 95% percentile-bootstrap band, ignoring NaN points."""
    runs = np.atleast_2d(runs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(runs, axis=0) if len(runs) else np.zeros(runs.shape[1])
    if len(runs) < 2:
        return mean, mean, mean
    draws = rng.integers(0, len(runs), size=(n, len(runs)))
    if np.isfinite(runs).all():  # the common case, and much faster than the nan* functions
        low, high = np.percentile(runs[draws].mean(axis=1), [2.5, 97.5], axis=0)
        return mean, low, high
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # points with no evaluation yet
        means = np.nanmean(runs[draws], axis=1)
        low, high = np.nanpercentile(means, [2.5, 97.5], axis=0)
    return mean, low, high


def _x(points: int, budget: int) -> np.ndarray:
    return budget * np.arange(1, points + 1) / points / 1000.0


def _no_data(ax: plt.Axes, what: str) -> None:
    ax.text(0.5, 0.5, f"no complete runs: {what}", ha="center", va="center",
            transform=ax.transAxes, fontsize=11, color="0.3")


def fit_titles(fig: plt.Figure) -> None:
    """Rewrap the figure's title and the axes' titles that are wider than the figure (Fig. 7
    with one panel is 5.8 inches wide): measured on the renderer, not guessed from a count."""
    renderer = fig.canvas.get_renderer()
    width = fig.bbox.width * 0.96
    texts = [fig._suptitle] if fig._suptitle is not None else []
    texts += [ax.title for ax in fig.axes if ax.get_visible()]
    for text in texts:
        content = text.get_text()
        for _ in range(4):  # each pass wraps to the measured ratio; a few always suffice
            extent = text.get_window_extent(renderer).width
            if not content or extent <= width:
                break
            longest = max(len(line) for line in content.splitlines())
            chars = max(10, int(longest * width / extent) - 1)
            content = "\n".join(textwrap.fill(line, chars) for line in content.splitlines())
            text.set_text(content)


def _save(fig: plt.Figure, path: Path) -> Path:
    path = Path(path)
    fit_titles(fig)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def fig6(series: Sequence[Series], budget: int, task: str, path: Path,
         rng: np.random.Generator, random_return: float | None = None) -> Path:
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13.0, 5.0))
    for s in series:
        x = _x(s.raw.shape[1], budget)
        ax.plot(x, np.mean(s.raw, axis=0), color=s.colour, linewidth=0.6, alpha=0.35,
                antialiased=False)
        mean, low, high = band(s.smoothed, rng)
        ax.fill_between(x, low, high, color=s.colour, alpha=0.15, linewidth=0)
        ax.plot(x, mean, color=s.colour, linewidth=2.0, label=f"{s.label} (n={len(s.seeds)})")
        xg = _x(s.greedy.shape[1], budget)
        mean, low, high = band(s.greedy, rng)
        bx.fill_between(xg, low, high, color=s.colour, alpha=0.15, linewidth=0)
        bx.plot(xg, mean, color=s.colour, linewidth=2.0, marker=".", markersize=3,
                label=s.label)
    if random_return is not None:
        ax.axhline(random_return, color="0.35", linestyle=":", linewidth=1.0,
                   label=f"uniform-random policy ({random_return:.0f})")
    if not series:
        _no_data(ax, "nothing to plot")
        _no_data(bx, "nothing to plot")
    ax.set_title(f"(a) training return, {task} task: mean over seeds at 500 points\n"
                 "faint: raw; solid: smoothed 0.9 as in the paper, 95% band over seeds",
                 fontsize=10)
    bx.set_title(f"(b) greedy success, {task} task: evaluation points, mean over seeds\n"
                 "with its 95% band (50 held-out layouts a point, the same at every point)",
                 fontsize=10)
    for a in (ax, bx):
        a.set_xlabel("frames (×1000)")
        a.grid(alpha=0.3)
    ax.set_ylabel("total reward per episode")
    bx.set_ylabel("greedy success rate")
    bx.set_ylim(-0.02, 1.02)
    if series:
        ax.legend(loc="lower right", fontsize=8, framealpha=0.9)
    fig.suptitle(f"Fig. 6 — learning curves per configuration ({task} task)", fontsize=12)
    return _save(fig, path)


def fig7(transfer: Sequence[Series], baselines: Sequence[Series], budget: int, task: str,
         path: Path) -> Path:
    panels = max(1, len(transfer))
    cols = 2 if panels > 1 else 1
    rows = int(np.ceil(panels / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.8 * cols, 3.9 * rows), sharex=True,
                             sharey=True, squeeze=False)
    letters = "abcdefghijklmnopqrstuvwxyz"
    for i, ax in enumerate(axes.flat):
        if i >= len(transfer):
            if not transfer:
                _no_data(ax, "no transfer configuration")
            else:
                ax.set_visible(False)
            continue
        s = transfer[i]
        x = _x(s.smoothed.shape[1], budget)
        colours = plt.cm.viridis(np.linspace(0.0, 0.9, max(1, len(s.seeds))))
        for raw, run, seed, colour in zip(s.raw, s.smoothed, s.seeds, colours):
            ax.plot(x, raw, color=colour, linewidth=0.4, alpha=0.15, antialiased=False)
            ax.plot(x, run, color=colour, linewidth=0.9, alpha=0.85, label=f"seed {seed}")
        for b in baselines:
            ax.plot(x, np.mean(b.smoothed, axis=0), color=b.colour, linewidth=2.2,
                    linestyle="--", label=f"{b.label} (mean)")
        ax.set_title(f"({letters[i % 26]}) {s.label}", fontsize=11)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=6, ncol=3, framealpha=0.9)
    for ax in axes[-1]:
        ax.set_xlabel("frames (×1000)")
    for ax in axes[:, 0]:
        ax.set_ylabel("total reward (faint: raw; solid: smoothed 0.9)")
    fig.suptitle(f"Fig. 7 — learning curves of every seed, per transfer period ({task} task)",
                 fontsize=12)
    return _save(fig, path)


def fig8(series: Sequence[Series], budget: int, task: str, path: Path,
         variance_blocks: int) -> Path:
    fig, ax = plt.subplots(figsize=(9.5, 5.0))
    drawn = [s for s in series if len(s.seeds) >= 2]
    for s in drawn:
        x = _x(s.blocks.shape[1], budget)
        ax.plot(x, np.std(s.blocks, axis=0, ddof=1), color=s.colour, linewidth=2.0,
                label=f"{s.label} (n={len(s.seeds)})")
    if drawn:
        ax.axvspan(0, budget * variance_blocks / drawn[0].blocks.shape[1] / 1000.0, color="0.5",
                   alpha=0.1, linewidth=0, label="range of the variance claim (first 40%)")
    else:
        _no_data(ax, "needs two seeds or more")
    ax.set_title(f"Fig. 8 — standard deviation across seeds of the training return "
                 f"({task} task)\nper 2% block of the budget, unsmoothed", fontsize=11)
    ax.set_xlabel("frames (×1000)")
    ax.set_ylabel("std across seeds of total reward")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, frameon=False)
    return _save(fig, path)
