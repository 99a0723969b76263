"""Paired tests between configurations: the statistic, its paired-bootstrap interval and a
test of no difference (numpy only, pure functions; the rng is always passed in).

Runs of one seed share their layouts, action draws, replay sampling and expert, in every
configuration (``experiment/analysis/measures.py``, "Pairing"), so every test here resamples or
permutes seeds *jointly*: a sign-flip test (exact up to ``EXACT_UP_TO`` seeds, Monte Carlo beyond)
for a paired difference, a label permutation for group statistics, and a paired bootstrap with the
expanded percentiles of ``interval_percentiles`` for the intervals. ``holm`` adjusts a family.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import product

import numpy as np

from experiment.analysis.stats import Interval

@dataclass(frozen=True)
class PairedTest:
    """A paired comparison: the statistic, its paired-bootstrap interval and a test of it."""

    estimate: float
    interval: Interval  # 95% percentile bootstrap, seeds resampled jointly
    p: float  # two-sided p-value of the test of no difference (see ``method``)
    seeds: int  # paired seeds used
    method: str  # "sign-flip" (exact: all 2^n patterns), "label permutation (Monte Carlo)", ...
    # The smallest p the test can give at these seeds, whatever the data (its resolution): a
    # sign-flip test's is 2 / 2^n, since the observed signs and their mirror tie. NaN: no test.
    p_floor: float = float("nan")

    @property
    def direction(self) -> int:
        return int(np.sign(self.estimate)) if np.isfinite(self.estimate) else 0


NAN_TEST = PairedTest(float("nan"), Interval(float("nan"), float("nan"), float("nan")),
                      float("nan"), 0, "none")
EXACT_UP_TO = 12  # seeds: up to 2^12 sign patterns are enumerated, beyond that sampled
DRAWS = 4096  # random relabellings of a Monte Carlo permutation test


def sign_patterns(n: int, rng: np.random.Generator, draws: int = DRAWS) -> np.ndarray:
    """(K, n) matrix of ±1: all 2^n patterns for small n, else ``draws`` random ones."""
    if n <= EXACT_UP_TO:
        return np.array(list(product((1.0, -1.0), repeat=n))).reshape(-1, n)
    return rng.choice((1.0, -1.0), size=(draws, n))


def monte_carlo_p(null: np.ndarray, observed: float) -> float:
    """Two-sided p of ``observed`` against sampled null statistics, counting the observed one
    among them, (1 + #{|null| >= |observed|}) / (1 + N), so that it is never 0."""
    hits = int(np.sum(np.abs(null) >= abs(observed) - 1e-12 * max(1.0, abs(observed))))
    return (1 + hits) / (1 + len(null))


def sign_flip_floor(seeds: int) -> float:
    """The smallest two-sided p of the sign-flip test at ``seeds`` seeds: the observed signs and
    their mirror are 2 of the 2^n patterns (sampled beyond ``EXACT_UP_TO``: 1 / (1 + draws))."""
    return 2.0 ** (1 - seeds) if seeds <= EXACT_UP_TO else max(2.0 ** (1 - seeds),
                                                                1.0 / (1 + DRAWS))


def permutation_floor(labels: int, seeds: int) -> float:
    """The smallest p of :func:`group_difference`'s label permutation with ``labels`` = G + 1
    configurations: the statistic depends only on which run of a seed carries the lone label,
    so at best 1 of the labels^seeds assignments is as extreme as the observed one (about, as
    the p is sampled: never below 1 / (1 + draws))."""
    return max(float(labels) ** -seeds, 1.0 / (1 + DRAWS))


def sign_flip_p(differences: np.ndarray, rng: np.random.Generator) -> float:
    """Two-sided p-value of the paired sign-flip test of mean ``differences`` = 0: under no
    difference the two runs of a seed are exchangeable, so each difference's sign is a coin.
    Exact (every pattern, the observed one among them) up to ``EXACT_UP_TO`` seeds."""
    d = np.asarray(differences, dtype=float)
    if d.size == 0 or not np.all(np.isfinite(d)):  # a NaN would compare false: p 0, not "none"
        return float("nan")
    observed = abs(d.mean())
    patterns = sign_patterns(d.size, rng)
    null = np.abs(patterns @ d) / d.size
    if d.size <= EXACT_UP_TO:
        return float(np.mean(null >= observed - 1e-12 * max(1.0, observed)))
    return monte_carlo_p(null, observed)


def permutation_p(values: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray],
                  rng: np.random.Generator, draws: int = DRAWS) -> float:
    """Two-sided p of no difference between the K configurations of ``values`` (K × S, columns
    paired by seed): under it the K runs of a seed are exchangeable, so their labels are
    permuted within each seed. ``statistic`` maps a (..., K, S) array to (...) statistics."""
    values = np.asarray(values, dtype=float)
    k, seeds = values.shape
    observed = float(statistic(values[None])[0])
    order = np.argsort(rng.random((draws, k, seeds)), axis=1)
    null = statistic(np.take_along_axis(values[None], order, axis=1))
    return monte_carlo_p(null, observed)


# Student's t, 97.5% quantile, by degrees of freedom (1 .. 30); the normal's 1.96 beyond.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def interval_percentiles(seeds: int) -> tuple[float, float]:
    """The percentiles [%] of the bootstrap distribution that make a 95% interval at ``seeds``
    seeds: Hesterberg's *expanded* percentile interval, z = sqrt(n / (n − 1)) · t(0.975, n − 1)
    in place of 1.96. The plain 2.5/97.5 percentiles are too narrow at small n (at 10 seeds
    they cover about 89% of the time; simulate.bootstrap_coverage measures both)."""
    if seeds < 2:
        return 2.5, 97.5
    t = _T975[seeds - 2] if seeds - 2 < len(_T975) else 1.96
    z = math.sqrt(seeds / (seeds - 1)) * t
    tail = 0.5 * math.erfc(z / math.sqrt(2.0))
    return 100.0 * tail, 100.0 * (1.0 - tail)


def paired_bootstrap(arrays: Sequence[np.ndarray], statistic: Callable[..., float],
                     rng: np.random.Generator, n: int = 2000) -> Interval:
    """95% expanded-percentile interval of ``statistic(*arrays)`` (:func:`interval_percentiles`),
    the seeds (first axis, shared by every array) resampled jointly; seeds where any array is
    not finite are left out."""
    arrays = [np.asarray(a, dtype=float) for a in arrays]
    keep = np.all([np.isfinite(a).reshape(len(a), -1).all(axis=1) for a in arrays], axis=0) \
        if len(arrays[0]) else np.zeros(0, dtype=bool)
    arrays = [a[keep] for a in arrays]
    seeds = len(arrays[0])
    if seeds == 0:
        return Interval(float("nan"), float("nan"), float("nan"))
    point = statistic(*arrays)
    draws = rng.integers(0, seeds, size=(n, seeds))
    values = np.array([statistic(*(a[d] for a in arrays)) for d in draws], dtype=float)
    values = values[np.isfinite(values)]
    if values.size < n / 2:
        return Interval(float(point), float("nan"), float("nan"))
    low, high = np.percentile(values, interval_percentiles(seeds))
    return Interval(float(point), float(low), float(high))


def mean_difference(x: np.ndarray, y: np.ndarray, rng: np.random.Generator,
                    n: int = 2000) -> PairedTest:
    """Paired mean of x − y over seeds (rows aligned by seed), by the sign-flip test."""
    d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    if d.size == 0:
        return NAN_TEST
    return PairedTest(float(d.mean()), paired_bootstrap([d], lambda v: float(v.mean()), rng, n),
                      sign_flip_p(d, rng), d.size,
                      "sign-flip" if d.size <= EXACT_UP_TO else "sign-flip (Monte Carlo)",
                      sign_flip_floor(d.size))


def group_difference(group: np.ndarray, other: np.ndarray, rng: np.random.Generator,
                     n: int = 2000) -> PairedTest:
    """Mean over seeds of (the mean of ``group``'s configurations − ``other``), ``group`` (G × S)
    and ``other`` (S,) paired by seed. With G = 1 this is :func:`mean_difference`; with more, the
    difference of a mean of G runs and one run is not symmetric under no difference, so the test
    permutes all G + 1 labels within each seed instead of flipping signs."""
    group = np.atleast_2d(np.asarray(group, dtype=float))
    other = np.asarray(other, dtype=float)
    if len(group) == 1:
        return mean_difference(group[0], other, rng, n)
    if other.size == 0:
        return NAN_TEST
    values = np.vstack([other[None], group])  # label 0: other

    def statistic(v: np.ndarray) -> np.ndarray:
        return (v[..., 1:, :].mean(axis=-2) - v[..., 0, :]).mean(axis=-1)

    estimate = float(statistic(values[None])[0])
    interval = paired_bootstrap([group.T, other], lambda g, o: float((g.mean(axis=1) - o).mean()),
                                rng, n)
    return PairedTest(estimate, interval, permutation_p(values, statistic, rng), other.size,
                      "label permutation within seeds (Monte Carlo)",
                      permutation_floor(len(values), other.size))


def speedup_test(config_times: np.ndarray, bootstrap_times: np.ndarray,
                 rng: np.random.Generator, n: int = 2000) -> PairedTest:
    """Speed-up 1 − mean t_config / mean t_bootstrap, paired by seed. ``config_times`` is (S,)
    or (G × S) for G configurations averaged per seed; the test is that of the paired difference
    t_bootstrap − t_config (the speed-up is 0 exactly when it is), by :func:`group_difference`."""
    c = np.atleast_2d(np.asarray(config_times, dtype=float))
    b = np.asarray(bootstrap_times, dtype=float)
    if b.size == 0:
        return NAN_TEST

    def speedup(x: np.ndarray, y: np.ndarray) -> float:
        return 1.0 - x.mean() / y.mean() if y.mean() > 0 else float("nan")

    difference = group_difference(c, b, rng, n)  # mean(config) − bootstrap: negative if faster
    return PairedTest(speedup(c.mean(axis=0), b),
                      paired_bootstrap([c.mean(axis=0), b], speedup, rng, n), difference.p,
                      b.size, difference.method, difference.p_floor)


def spread(curves: np.ndarray) -> float:
    """Standard deviation across seeds (ddof 1), averaged over the points: NaN under 2 seeds."""
    if len(curves) < 2:
        return float("nan")
    return float(np.std(curves, axis=0, ddof=1).mean())


def deviations(groups: Sequence[np.ndarray]) -> np.ndarray:
    """(K × S) mean absolute deviation of each run from its configuration's mean curve (over
    seeds), averaged over the points: each run's share of its configuration's spread."""
    return np.stack([np.abs(np.asarray(g, dtype=float) - np.asarray(g, dtype=float).mean(axis=0))
                     .mean(axis=1) for g in groups])


def variance_test(groups: Sequence[np.ndarray], outer: Sequence[int], inner: Sequence[int],
                  rng: np.random.Generator, n: int = 2000) -> PairedTest:
    """Are the ``outer`` configurations' runs more spread across seeds than the ``inner`` ones?

    ``groups`` are (S × x) curves of each configuration, rows paired by seed. A Levene-type
    contrast: each run's mean absolute deviation from its configuration's mean curve; per seed,
    the mean over ``outer`` minus the mean over ``inner`` (in return units); the test is a
    sign-flip test of these per-seed contrasts (with equal spreads the outer and inner runs of a
    seed are exchangeable, so swapping them flips the contrast's sign). The statistic reported
    is their mean; its interval resamples seeds."""
    seeds = len(groups[0]) if len(groups) else 0
    if seeds < 2:
        return NAN_TEST
    z = deviations(groups)
    contrast = z[list(outer)].mean(axis=0) - z[list(inner)].mean(axis=0)
    test = mean_difference(contrast, np.zeros(seeds), rng, n)
    return PairedTest(test.estimate, test.interval, test.p, seeds,
                      "sign-flip of per-seed Levene contrasts", test.p_floor)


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
