"""Statistics of learning curves over seeds (numpy only, pure functions, injected randomness).

Conventions
-----------
returns     1-D array: total reward of each finished episode of one run, in order   [return]
curve       1-D array: one value per block of episodes; x is the block index, the paper's
            "number of 100 episodes" when the block is 100 episodes
runs        2-D array (seeds × x): the curves of one configuration's runs, aligned by truncation
Interval    a point estimate and a percentile-bootstrap interval [low, high] at `level`
competence  (return − random_return) / (expert_return − random_return): 0 = the uniform-random
            policy's level, 1 = the expert's, both measured on the target task
speed-up    1 − t_config / t_bootstrap: 0.5 = the threshold is reached in half the time,
            0 = equally fast, < 0 = slower than bootstrap
censored    a run that never reaches a threshold is given the end of its curve as its time:
            a lower bound on the true time

Every comparison of two configurations resamples the seeds of each side independently (the runs
are not paired: seed s of one configuration shares nothing with seed s of another).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

Statistic = Callable[[np.ndarray, np.ndarray], float]


@dataclass(frozen=True)
class Interval:
    """A point estimate and its percentile-bootstrap confidence interval."""

    estimate: float
    low: float
    high: float

    def as_dict(self) -> dict[str, float | None]:
        """JSON form; NaN (not computable) becomes None."""
        return {k: (None if not np.isfinite(v) else float(v))
                for k, v in (("estimate", self.estimate), ("low", self.low), ("high", self.high))}


NAN_INTERVAL = Interval(float("nan"), float("nan"), float("nan"))


# ------------------------------------------------------------------------------ curves
def block_means(returns: np.ndarray | list[float], block: int) -> np.ndarray:
    """Means of consecutive complete blocks of `block` episodes; a trailing partial block is
    dropped, since it would average fewer episodes than the other points."""
    if type(block) is not int or block < 1:
        raise ValueError(f"block must be an int >= 1, got {block!r}")
    r = np.asarray(returns, dtype=float)
    n = len(r) // block
    return r[: n * block].reshape(n, block).mean(axis=1)


def smooth(x: np.ndarray | list[float], factor: float = 0.9) -> np.ndarray:
    """Exponential smoothing with damping `factor`: s_0 = x_0, s_t = f·s_{t-1} + (1 − f)·x_t.
    Causal, so the smoothed curve of a prefix is the prefix of the smoothed curve."""
    if not 0.0 <= factor < 1.0:
        raise ValueError(f"smoothing factor must be in [0, 1), got {factor!r}")
    x = np.asarray(x, dtype=float)
    out = np.empty_like(x)
    for t, value in enumerate(x):
        out[t] = value if t == 0 else factor * out[t - 1] + (1.0 - factor) * value
    return out


def competence(curve: np.ndarray, random_return: float, expert_return: float) -> np.ndarray:
    """The curve normalised between the random policy's level (0) and the expert's (1)."""
    if not expert_return > random_return:
        raise ValueError(f"expert_return ({expert_return}) must exceed random_return "
                         f"({random_return}) for competence to mean anything")
    return (np.asarray(curve, dtype=float) - random_return) / (expert_return - random_return)


def time_to_threshold(curve: np.ndarray, threshold: float) -> int | None:
    """Index of the first point with curve ≥ threshold, or None if it is never reached."""
    hits = np.flatnonzero(np.asarray(curve, dtype=float) >= threshold)
    return int(hits[0]) if hits.size else None


def speedup(t_config: float, t_bootstrap: float) -> float:
    """1 − t_config / t_bootstrap (0.5 = 50% faster, negative = slower); NaN if t_bootstrap ≤ 0."""
    return 1.0 - t_config / t_bootstrap if t_bootstrap > 0 else float("nan")


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) for X drawn from `x` and Y from `y`, ties counting 1/2 (Mann-Whitney U / (n·m))."""
    x, y = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    if not x.size or not y.size:
        raise ValueError("probability_of_improvement needs at least one value on each side")
    diff = x[:, None] - y[None, :]
    return float(np.mean((diff > 0) + 0.5 * (diff == 0)))


def spread(runs: np.ndarray, fraction: float = 2 / 3) -> float:
    """Standard deviation across seeds (ddof 1) of the curves, averaged over the first `fraction`
    of the x range (the pre-convergence part); NaN with fewer than two seeds."""
    runs = np.atleast_2d(np.asarray(runs, dtype=float))
    if runs.shape[0] < 2 or runs.shape[1] == 0:
        return float("nan")
    stop = max(1, int(np.ceil(fraction * runs.shape[1])))
    return float(np.std(runs[:, :stop], axis=0, ddof=1).mean())


# ------------------------------------------------------------------------------ bootstrap
def bootstrap_ci(source: np.ndarray | list[float] | Callable[[np.random.Generator], float],
                 rng: np.random.Generator, n: int = 2000, level: float = 0.95,
                 point: float | None = None) -> Interval:
    """Percentile bootstrap interval.

    `source` is either the values themselves (the statistic is their mean, resampled with
    replacement) or a function drawing one bootstrap replicate of any statistic from `rng`; then
    `point`, the statistic on the original data, is required. Replicates that are not finite
    (e.g. a ratio over zero) are dropped; if more than half are, the interval is NaN.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if callable(source):
        if point is None:
            raise ValueError("bootstrap_ci with a replicate function needs the point estimate")
        replicates = np.array([source(rng) for _ in range(n)], dtype=float)
    else:
        values = np.asarray(source, dtype=float).ravel()
        if not values.size:
            return NAN_INTERVAL
        point = float(values.mean()) if point is None else point
        replicates = values[rng.integers(0, values.size, size=(n, values.size))].mean(axis=1)
    finite = replicates[np.isfinite(replicates)]
    if finite.size < n / 2:
        return Interval(float(point), float("nan"), float("nan"))
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(finite, [tail, 100.0 - tail])
    return Interval(float(point), float(low), float(high))


def resample(values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The seeds (first axis) of `values` drawn with replacement."""
    return values[rng.integers(0, len(values), size=len(values))]


def two_sample_ci(x: np.ndarray, y: np.ndarray, statistic: Statistic, rng: np.random.Generator,
                  n: int = 2000, level: float = 0.95) -> Interval:
    """Interval of statistic(x, y), resampling the seeds of x and of y independently."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if not len(x) or not len(y):
        return NAN_INTERVAL
    return bootstrap_ci(lambda g: statistic(resample(x, g), resample(y, g)), rng, n, level,
                        point=statistic(x, y))


def bootstrap_band(runs: np.ndarray, rng: np.random.Generator, n: int = 2000,
                   level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Per-x percentile-bootstrap band of the mean over seeds of `runs` (seeds × x)."""
    runs = np.atleast_2d(np.asarray(runs, dtype=float))
    seeds = runs.shape[0]
    # A resample is a count of how often each seed was drawn; its mean curve is counts @ runs / S.
    counts = rng.multinomial(seeds, np.full(seeds, 1.0 / seeds), size=n)
    means = counts @ runs / seeds
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail], axis=0)
    return low, high


def verdict(interval: Interval, boundary: float) -> str:
    """'reproduced' if the whole interval lies above `boundary`, 'not reproduced' if below it,
    'inconclusive' if it straddles the boundary or cannot be computed."""
    if not (np.isfinite(interval.low) and np.isfinite(interval.high)):
        return "inconclusive"
    if interval.low > boundary:
        return "reproduced"
    if interval.high < boundary:
        return "not reproduced"
    return "inconclusive"


# ------------------------------------------------------------------------------ metrics
@dataclass(frozen=True)
class ThresholdTimes:
    """When each run of one configuration first reaches one competence threshold."""

    threshold: float  # competence level in [0, 1]
    episodes: np.ndarray  # (seeds,) episodes elapsed at the end of the first block at/above it
    frames: np.ndarray  # (seeds,) cumulative frames at that same episode
    censored: np.ndarray  # (seeds,) bool: never reached; the times above are the curve's end


def threshold_times(competences: np.ndarray, block_end_frames: np.ndarray, block: int,
                    threshold: float) -> ThresholdTimes:
    """Times to `threshold` of each run; `competences` and `block_end_frames` are (seeds × x),
    the latter the cumulative frames at the last episode of each block."""
    episodes, frames, censored = [], [], []
    for curve, block_frames in zip(np.atleast_2d(competences), np.atleast_2d(block_end_frames)):
        hit = time_to_threshold(curve, threshold)
        # The block's mean is known once its last episode ends, so block k counts as k+1 blocks.
        k = len(curve) - 1 if hit is None else hit
        episodes.append((k + 1) * block)
        frames.append(block_frames[k])
        censored.append(hit is None)
    return ThresholdTimes(threshold, np.array(episodes, dtype=float),
                          np.array(frames, dtype=float), np.array(censored, dtype=bool))


@dataclass(frozen=True)
class RunSet:
    """The per-seed numbers of one configuration that the comparisons use."""

    curves: np.ndarray  # (seeds × x) smoothed total reward per block            [return]
    first_block: np.ndarray  # (seeds,) mean return over the first block            [return]
    final: np.ndarray  # (seeds,) mean return over the last 10% of aligned episodes [return]
    times: Mapping[float, ThresholdTimes]  # per competence threshold; empty without levels


@dataclass(frozen=True)
class SpeedUp:
    """Speed-up over bootstrap in reaching one competence threshold."""

    threshold: float  # competence level
    episodes: Interval  # 1 − mean t_config / mean t_bootstrap, t in episodes
    frames: Interval  # the same with t in frames
    censored: int  # runs of the configuration that never reached the threshold
    censored_bootstrap: int  # runs of bootstrap that never reached it
    runs: int  # runs of the configuration
    runs_bootstrap: int  # runs of bootstrap


@dataclass(frozen=True)
class Comparison:
    """One configuration against bootstrap; every interval resamples both sides' seeds."""

    jumpstart: Interval  # first-block mean return, config − bootstrap            [return]
    area_difference: Interval  # mean over x of the mean curves, config − bootstrap [return]
    auc_ratio: Interval | None  # AUC of (mean curve − random_return), config / bootstrap
    speedups: tuple[SpeedUp, ...]  # one per competence threshold; empty without levels
    probability_of_improvement: Interval  # P(final of a config seed > final of a bootstrap seed)


def area_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over x of a's mean curve minus b's: the area between the curves per unit of x."""
    return float(a.mean() - b.mean())


def compare(config: RunSet, bootstrap: RunSet, rng: np.random.Generator,
            random_return: float | None, n: int = 2000, level: float = 0.95) -> Comparison:
    """All metrics of `config` against `bootstrap` (curves must share their x range)."""
    def ci(x: np.ndarray, y: np.ndarray, statistic: Statistic) -> Interval:
        return two_sample_ci(x, y, statistic, rng, n, level)

    def auc_ratio(a: np.ndarray, b: np.ndarray) -> float:
        # Equal x ranges, so the ratio of areas is the ratio of mean heights above random.
        below = b.mean() - random_return
        return float((a.mean() - random_return) / below) if below > 0 else float("nan")

    speedups = []
    for threshold, tc in config.times.items():
        tb = bootstrap.times[threshold]
        speedups.append(SpeedUp(
            threshold,
            ci(tc.episodes, tb.episodes, lambda a, b: speedup(a.mean(), b.mean())),
            ci(tc.frames, tb.frames, lambda a, b: speedup(a.mean(), b.mean())),
            int(tc.censored.sum()), int(tb.censored.sum()), len(tc.censored), len(tb.censored)))
    return Comparison(
        jumpstart=ci(config.first_block, bootstrap.first_block, lambda a, b: a.mean() - b.mean()),
        area_difference=ci(config.curves, bootstrap.curves, area_difference),
        auc_ratio=None if random_return is None else ci(config.curves, bootstrap.curves, auc_ratio),
        speedups=tuple(speedups),
        probability_of_improvement=ci(config.final, bootstrap.final, probability_of_improvement))
