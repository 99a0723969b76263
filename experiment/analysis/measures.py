"""Curves and measures of every run, at the paper's proportions (the paired tests between them are
``experiment/analysis/paired.py``'s).

Resolution (the paper's proportions, scaled to any budget)
    * Plotted curves: ``paper.CURVE_POINTS`` (500) points over the run's frame budget, each the
      mean return of the episodes that end in that 1/500 of the budget (the paper's block of 100 of
      its 50,000 episodes), smoothed exponentially with ``paper.SMOOTHING`` (0.9), as the paper
      does: a window of about 2% of the run. Raw curves are drawn beside the smoothed ones.
    * Measured curves: ``BLOCKS`` (50) blocks of 2% of the budget each, unsmoothed. Every measure
      below comes from these: a block of 2% is the paper's smoothing window, so no measure
      depends on how the figures are smoothed.
    * Runs are aligned by frames over their whole budget; none is cut to the shortest.

Measures, per run
    * AUC: mean over the 50 blocks (training return) or over the evaluation points (greedy
      success rate);
    * final: the mean over the last ``FINAL_BLOCKS`` blocks (10% of the run);
    * time to threshold: the first episode end f (at the resolution of the episodes) at which
      the mean training return of the episodes ending in the trailing window (f − 2% of the
      budget, f] reaches ``random + c · (plateau − random)``, c in ``THRESHOLDS``. ``random`` is a uniform-random
      policy's mean return on the task (held-out layouts); ``plateau`` is the best final training
      return of any configuration on the task (mean over its seeds), so the thresholds hang on no
      one expert. A run that never reaches it is *censored* (its time, the budget, is a lower
      bound); one that reaches it in the first full window is at the *floor* (its time, about one
      window, is an upper bound).

Pairing
    Runs of one seed share their layouts, action draws, replay sampling and expert, in every
    configuration, so a comparison uses the seeds both sides have, and resamples or permutes
    seeds *jointly*.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from experiment.design import paper
from experiment.analysis.load import Experiment, RunData, TaskData
from experiment.analysis.stats import smooth

BLOCKS = 50  # measured blocks per run, 2% of the budget each
ALPHA_SIM = 0.05  # the level every simulated rule is applied at
FINAL_BLOCKS = 5  # the last 10% of the run
THRESHOLDS = (0.25, 0.5, 0.75)  # competence levels for the time to threshold
VARIANCE_BLOCKS = round(paper.VARIANCE_WINDOW * BLOCKS)  # the paper's "before convergence": 40%


# ------------------------------------------------------------------------------ curves
def grid_means(frames: np.ndarray, values: np.ndarray, budget: int, points: int) -> np.ndarray:
    """Mean of ``values`` over the episodes whose end frame falls in each of ``points`` equal
    blocks of ``budget`` frames (block j holds frames (j·B/P, (j+1)·B/P]); NaN where none ends."""
    edges = budget * np.arange(1, points + 1) / points
    index = np.searchsorted(edges, np.asarray(frames, dtype=float), side="left")
    keep = index < points
    sums = np.bincount(index[keep], weights=np.asarray(values, dtype=float)[keep],
                       minlength=points)
    counts = np.bincount(index[keep], minlength=points)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def fill(x: np.ndarray) -> np.ndarray:
    """Empty blocks take the last value before them (the first value, before any)."""
    x = np.asarray(x, dtype=float).copy()
    finite = np.flatnonzero(np.isfinite(x))
    if not finite.size:
        return x
    x[: finite[0]] = x[finite[0]]
    for i in range(finite[0] + 1, len(x)):
        if not np.isfinite(x[i]):
            x[i] = x[i - 1]
    return x


def on_grid(eval_frames: np.ndarray, eval_values: np.ndarray, budget: int,
            points: int) -> np.ndarray:
    """For each block's end frame, the latest evaluation point at or before it (NaN if none)."""
    ends = np.round(budget * np.arange(1, points + 1) / points)
    if not len(eval_frames):
        return np.full(points, np.nan)
    index = np.searchsorted(np.asarray(eval_frames, dtype=float), ends, side="right") - 1
    values = np.asarray(eval_values, dtype=float)
    return np.where(index >= 0, values[np.maximum(index, 0)], np.nan)


@dataclass(frozen=True)
class Curves:
    """One configuration's runs on one task; rows are seeds, in ``seeds`` order."""

    name: str
    seeds: tuple[int, ...]
    returns: np.ndarray  # (S, BLOCKS) mean training return per 2% block          [return]
    success: np.ndarray  # (S, BLOCKS) share of training episodes reaching the goal [0, 1]
    greedy: np.ndarray  # (S, BLOCKS) greedy success at each block's end (NaN: none) [0, 1]
    raw: np.ndarray  # (S, POINTS) training return per 1/500 of the budget        [return]
    smoothed: np.ndarray  # (S, POINTS) raw smoothed with the paper's factor        [return]

    def rows(self, seeds: Sequence[int]) -> np.ndarray:
        """Row indices of ``seeds``."""
        return np.array([self.seeds.index(s) for s in seeds], dtype=int)


def curves_of(name: str, runs: Mapping[int, RunData], budget: int,
              points: int = paper.CURVE_POINTS) -> Curves:
    seeds = tuple(sorted(runs))
    block = [fill(grid_means(runs[s].frames, runs[s].returns, budget, BLOCKS)) for s in seeds]
    success = [fill(grid_means(runs[s].frames, runs[s].success, budget, BLOCKS)) for s in seeds]
    greedy = [on_grid(runs[s].eval_frames, runs[s].eval_success, budget, BLOCKS) for s in seeds]
    raw = [fill(grid_means(runs[s].frames, runs[s].returns, budget, points)) for s in seeds]
    shape = (0, BLOCKS)
    return Curves(name, seeds, np.array(block).reshape(-1, BLOCKS) if seeds else np.zeros(shape),
                  np.array(success).reshape(-1, BLOCKS) if seeds else np.zeros(shape),
                  np.array(greedy).reshape(-1, BLOCKS) if seeds else np.zeros(shape),
                  np.array(raw).reshape(-1, points) if seeds else np.zeros((0, points)),
                  np.array([smooth(r, paper.SMOOTHING) for r in raw]).reshape(-1, points)
                  if seeds else np.zeros((0, points)))


# ------------------------------------------------------------------------------ measures
@dataclass(frozen=True)
class Times:
    """When each run of one configuration first reaches one competence threshold."""

    threshold: float
    level: float  # [return] the threshold as a training return
    frames: np.ndarray  # (S,) the episode end where it is first reached (budget if never)
    censored: np.ndarray  # (S,) bool: never reached; the time is a lower bound
    floor: np.ndarray  # (S,) bool: reached at the first full window; the time is an upper bound


def episode_time(frames: np.ndarray, returns: np.ndarray, level: float, window: float,
                 budget: int) -> tuple[float, bool, bool]:
    """(time, censored, floor) of one run at the resolution of its episodes: the first episode
    end f >= ``window`` at which the mean return of the episodes ending in (f − window, f]
    reaches ``level``. Censored: never (time = budget); floor: at the first full window."""
    frames = np.asarray(frames, dtype=float)
    returns = np.asarray(returns, dtype=float)
    ends = np.flatnonzero(frames >= window)
    if not ends.size:
        return float(budget), True, False
    total = np.concatenate([[0.0], np.cumsum(returns)])
    start = np.searchsorted(frames, frames[ends] - window, side="right")
    means = (total[ends + 1] - total[start]) / (ends + 1 - start)
    hit = np.flatnonzero(means >= level)
    if not hit.size:
        return float(budget), True, False
    return float(frames[ends[hit[0]]]), False, bool(hit[0] == 0)


def run_times(runs: Sequence[RunData], level: float, threshold: float, budget: int) -> Times:
    """:func:`episode_time` of each run, the window 2% of the budget (one block)."""
    found = [episode_time(r.frames, r.returns, level, budget / BLOCKS, budget) for r in runs]
    return Times(threshold, level, np.array([f[0] for f in found], dtype=float),
                 np.array([f[1] for f in found], dtype=bool),
                 np.array([f[2] for f in found], dtype=bool))


def auc(values: np.ndarray) -> np.ndarray:
    """Mean over the finite points of each row (NaN for a row with none)."""
    values = np.asarray(values, dtype=float)
    if not values.size:
        return np.zeros(len(values))
    finite = np.isfinite(values)
    counts = finite.sum(axis=1)
    sums = np.where(finite, values, 0.0).sum(axis=1)
    return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def final(values: np.ndarray) -> np.ndarray:
    return auc(values[:, -FINAL_BLOCKS:])


@dataclass(frozen=True)
class TaskAnalysis:
    """Everything measured on one task."""

    task: TaskData
    budget: int
    curves: Mapping[str, Curves]  # learning configurations with at least one complete run
    random_return: float | None  # [return]
    plateau: float | None  # [return] best final training return, mean over seeds
    plateau_of: str | None  # the configuration that has it
    times: Mapping[str, Mapping[float, Times]]  # configuration -> threshold -> times
    notes: tuple[str, ...]
    # Frozen twins (issue 26), by the configuration they are the twin of: kept out of ``curves``
    # (and so out of the plateau, the paper's claims and the figures), read by
    # experiment/analysis/student.py.
    twins: Mapping[str, Curves] = field(default_factory=dict)

    def common_seeds(self, names: Sequence[str]) -> tuple[int, ...]:
        """The seeds every one of ``names`` has a complete run of."""
        if not names or any(n not in self.curves for n in names):
            return ()
        return tuple(sorted(set.intersection(*(set(self.curves[n].seeds) for n in names))))


def analyse_task(exp: Experiment, task: TaskData) -> TaskAnalysis:
    notes = []
    twin_of = {name: exp.configurations[name].twin_of for name in task.configurations}
    curves = {name: curves_of(name, task.runs[name], exp.budget)
              for name in task.configurations if task.runs.get(name) and not twin_of[name]}
    twins = {twin_of[name]: curves_of(name, task.runs[name], exp.budget)
             for name in task.configurations if task.runs.get(name) and twin_of[name]}
    random_return = task.levels.get("random_return")
    finals = {name: float(final(c.returns).mean()) for name, c in curves.items()}
    plateau_of = max(finals, key=finals.get) if finals else None  # type: ignore[arg-type]
    plateau = finals[plateau_of] if plateau_of else None
    times: dict[str, dict[float, Times]] = {}
    if random_return is None:
        notes.append(f"{task.task}: no random-policy level in experiment.json: no time to "
                     "threshold is computed.")
    elif plateau is None or not plateau > random_return:
        notes.append(f"{task.task}: no configuration ends above the random policy's level: no "
                     "time to threshold is computed.")
    else:
        for name, c in curves.items():
            runs = [task.runs[name][seed] for seed in c.seeds]
            times[name] = {th: run_times(runs, random_return + th * (plateau - random_return),
                                         th, exp.budget) for th in THRESHOLDS}
    return TaskAnalysis(task, exp.budget, curves, random_return, plateau, plateau_of, times,
                        tuple(notes), twins)
