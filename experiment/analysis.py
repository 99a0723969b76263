"""Curves and measures of every run, at the paper's proportions, and paired tests between them.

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
    * time to threshold: the end frame of the first block whose mean training return reaches
      ``random + c · (plateau − random)``, c in ``THRESHOLDS``. ``random`` is a uniform-random
      policy's mean return on the task (held-out layouts); ``plateau`` is the best final training
      return of any configuration on the task (mean over its seeds), so the thresholds hang on no
      one expert. A run that never reaches it is *censored* (its time, the budget, is a lower
      bound); one that reaches it in the first block is at the *floor* (its time, one block, is an
      upper bound).

Pairing
    Runs of one seed share their layouts, action draws, replay sampling and expert, in every
    configuration, so a comparison uses the seeds both sides have, and resamples or permutes
    seeds *jointly*.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from itertools import product

import numpy as np

from experiment import paper
from experiment.load import Experiment, RunData, TaskData
from experiment.stats import Interval, smooth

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
    frames: np.ndarray  # (S,) end frame of the first block at or above it (budget if never)
    censored: np.ndarray  # (S,) bool: never reached; the time is a lower bound
    floor: np.ndarray  # (S,) bool: reached in the first block; the time is an upper bound


def threshold_times(returns: np.ndarray, level: float, threshold: float, budget: int) -> Times:
    hit = returns >= level
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), returns.shape[1] - 1)
    frames = budget * (first + 1) / returns.shape[1]
    return Times(threshold, level, frames, ~hit.any(axis=1), hit.any(axis=1) & (first == 0))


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
    curves: Mapping[str, Curves]  # configurations with at least one complete run
    random_return: float | None  # [return]
    plateau: float | None  # [return] best final training return, mean over seeds
    plateau_of: str | None  # the configuration that has it
    times: Mapping[str, Mapping[float, Times]]  # configuration -> threshold -> times
    notes: tuple[str, ...]

    def common_seeds(self, names: Sequence[str]) -> tuple[int, ...]:
        """The seeds every one of ``names`` has a complete run of."""
        if not names or any(n not in self.curves for n in names):
            return ()
        return tuple(sorted(set.intersection(*(set(self.curves[n].seeds) for n in names))))


def analyse_task(exp: Experiment, task: TaskData) -> TaskAnalysis:
    notes = []
    curves = {name: curves_of(name, task.runs[name], exp.budget)
              for name in task.configurations if task.runs.get(name)}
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
            times[name] = {th: threshold_times(c.returns, random_return
                                               + th * (plateau - random_return), th, exp.budget)
                           for th in THRESHOLDS}
    return TaskAnalysis(task, exp.budget, curves, random_return, plateau, plateau_of, times,
                        tuple(notes))


# ------------------------------------------------------------------------------ paired tests
@dataclass(frozen=True)
class PairedTest:
    """A paired comparison: the statistic, its paired-bootstrap interval and an exact test."""

    estimate: float
    interval: Interval  # 95% percentile bootstrap, seeds resampled jointly
    p: float  # two-sided p-value of the sign-flip (or permutation) test of no difference
    seeds: int  # paired seeds used
    method: str  # "sign-flip" (exact, all 2^n patterns), "sign-flip (Monte Carlo)", ...

    @property
    def direction(self) -> int:
        return int(np.sign(self.estimate)) if np.isfinite(self.estimate) else 0


NAN_TEST = PairedTest(float("nan"), Interval(float("nan"), float("nan"), float("nan")), float("nan"), 0,
                "none")
EXACT_UP_TO = 12  # seeds: up to 2^12 sign patterns are enumerated, beyond that sampled


def sign_patterns(n: int, rng: np.random.Generator, draws: int = 4096) -> np.ndarray:
    """(K, n) matrix of ±1: all 2^n patterns for small n, else ``draws`` random ones."""
    if n <= EXACT_UP_TO:
        return np.array(list(product((1.0, -1.0), repeat=n))).reshape(-1, n)
    return rng.choice((1.0, -1.0), size=(draws, n))


def sign_flip_p(differences: np.ndarray, rng: np.random.Generator) -> float:
    """Two-sided p-value of the paired sign-flip test of mean ``differences`` = 0: under no
    difference the two runs of a seed are exchangeable, so each difference's sign is a coin."""
    d = np.asarray(differences, dtype=float)
    if d.size == 0:
        return float("nan")
    observed = abs(d.mean())
    null = np.abs(sign_patterns(d.size, rng) @ d) / d.size
    return float(np.mean(null >= observed - 1e-12 * max(1.0, observed)))


def paired_bootstrap(arrays: Sequence[np.ndarray], statistic: Callable[..., float],
                     rng: np.random.Generator, n: int = 2000) -> Interval:
    """Percentile interval of ``statistic(*arrays)``, the seeds (first axis, shared by every
    array) resampled jointly."""
    seeds = len(arrays[0])
    point = statistic(*arrays)
    if seeds == 0:
        return Interval(float("nan"), float("nan"), float("nan"))
    draws = rng.integers(0, seeds, size=(n, seeds))
    values = np.array([statistic(*(a[d] for a in arrays)) for d in draws], dtype=float)
    values = values[np.isfinite(values)]
    if values.size < n / 2:
        return Interval(float(point), float("nan"), float("nan"))
    low, high = np.percentile(values, [2.5, 97.5])
    return Interval(float(point), float(low), float(high))


def mean_difference(x: np.ndarray, y: np.ndarray, rng: np.random.Generator,
                    n: int = 2000) -> PairedTest:
    """Paired mean of x − y over seeds (rows aligned by seed)."""
    d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    if d.size == 0:
        return NAN_TEST
    return PairedTest(float(d.mean()), paired_bootstrap([d], lambda v: float(v.mean()), rng, n),
                sign_flip_p(d, rng), d.size,
                "sign-flip" if d.size <= EXACT_UP_TO else "sign-flip (Monte Carlo)")


def speedup_test(config_times: np.ndarray, bootstrap_times: np.ndarray,
                 rng: np.random.Generator, n: int = 2000) -> PairedTest:
    """Speed-up 1 − mean t_config / mean t_bootstrap, paired by seed; tested through the
    paired difference t_bootstrap − t_config (the speed-up is 0 exactly when it is)."""
    c, b = np.asarray(config_times, dtype=float), np.asarray(bootstrap_times, dtype=float)
    if c.size == 0:
        return NAN_TEST

    def speedup(x: np.ndarray, y: np.ndarray) -> float:
        return 1.0 - x.mean() / y.mean() if y.mean() > 0 else float("nan")

    return PairedTest(speedup(c, b), paired_bootstrap([c, b], speedup, rng, n),
                sign_flip_p(b - c, rng), c.size,
                "sign-flip" if c.size <= EXACT_UP_TO else "sign-flip (Monte Carlo)")


def spread(curves: np.ndarray) -> float:
    """Standard deviation across seeds (ddof 1), averaged over the points: NaN under 2 seeds."""
    if len(curves) < 2:
        return float("nan")
    return float(np.std(curves, axis=0, ddof=1).mean())


def _log_ratio(spreads: np.ndarray, outer: Sequence[int], inner: Sequence[int]) -> np.ndarray:
    """log(mean of the ``outer`` spreads / mean of the ``inner`` ones), along the last axis."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.log(spreads[..., list(outer)].mean(axis=-1)
                      / spreads[..., list(inner)].mean(axis=-1))


def variance_statistic(groups: Sequence[np.ndarray], outer: Sequence[int],
                       inner: Sequence[int]) -> float:
    """log of (mean spread of the ``outer`` groups / mean spread of the ``inner`` ones)."""
    return float(_log_ratio(np.array([spread(g) for g in groups]), outer, inner))


def variance_test(groups: Sequence[np.ndarray], outer: Sequence[int], inner: Sequence[int],
                  rng: np.random.Generator, permutations: int = 2000) -> PairedTest:
    """Are the ``outer`` configurations' runs more spread across seeds than the ``inner`` ones?

    ``groups`` are (S × x) curves of each configuration, rows paired by seed. The statistic is
    :func:`variance_statistic`. The test permutes, within each seed, which configuration a
    *centred* curve (its configuration's mean curve subtracted, which leaves its spread as it
    is) belongs to: with equal spreads the centred curves of a seed are exchangeable, whatever
    the configurations' means. The interval resamples seeds jointly."""
    centred = np.stack([np.asarray(g, dtype=float) - np.asarray(g, dtype=float).mean(axis=0)
                        for g in groups])  # (K, S, x)
    k, seeds = centred.shape[:2]
    if seeds < 2:
        return NAN_TEST
    observed = float(_log_ratio(np.std(centred, axis=1, ddof=1).mean(axis=-1), outer, inner))
    null = permuted_statistics(centred, outer, inner, rng, permutations)
    p = float(np.mean(np.abs(null) >= abs(observed) - 1e-12))
    interval = paired_bootstrap([np.asarray(g, dtype=float) for g in groups],
                                lambda *g: variance_statistic(g, outer, inner), rng, permutations)
    return PairedTest(observed, interval, p, seeds, "permutation of centred curves within seeds")


def permuted_statistics(centred: np.ndarray, outer: Sequence[int], inner: Sequence[int],
                        rng: np.random.Generator, permutations: int) -> np.ndarray:
    """The variance statistic of ``permutations`` random within-seed relabellings of
    ``centred`` (K × S × x), in chunks to bound memory."""
    k, seeds, x = centred.shape
    out = []
    for start in range(0, permutations, 256):
        p = min(256, permutations - start)
        order = np.argsort(rng.random((p, k, seeds)), axis=1)  # a permutation of configs per seed
        shuffled = np.take_along_axis(centred[None], order[..., None], axis=1)  # (p, K, S, x)
        spreads = np.std(shuffled, axis=2, ddof=1).mean(axis=-1)  # (p, K)
        out.append(_log_ratio(spreads, outer, inner))
    return np.concatenate(out)


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm-adjusted p-values (family-wise error at any level α: reject where adjusted < α)."""
    p = np.asarray(p_values, dtype=float)
    order = np.argsort(np.where(np.isfinite(p), p, np.inf))
    adjusted = np.full(len(p), np.nan)
    running = 0.0
    m = int(np.isfinite(p).sum())
    for rank, i in enumerate(order):
        if not np.isfinite(p[i]):
            continue
        running = max(running, min(1.0, (m - rank) * p[i]))
        adjusted[i] = running
    return adjusted.tolist()
