"""Statistics of learning curves: exact, table-driven cases of each pure function."""

from __future__ import annotations

import numpy as np
import pytest

from experiment.stats import (Interval, RunSet, block_means, bootstrap_band, bootstrap_ci,
                              compare, competence, probability_of_improvement, smooth, speedup,
                              spread, threshold_times, time_to_threshold, two_sample_ci, verdict)


@pytest.mark.parametrize("x, factor, expected", [
    ([0, 10, 10], 0.9, [0, 1, 1.9]),
    ([5], 0.9, [5]),
    ([], 0.9, []),
    ([1, 2, 3], 0.0, [1, 2, 3]),  # no damping: the input itself
    ([2, 4], 0.5, [2, 3]),
    ([-100, 0, 0, 0], 0.9, [-100, -90, -81, -72.9]),
])
def test_smooth_known_sequences(x: list[float], factor: float, expected: list[float]) -> None:
    np.testing.assert_allclose(smooth(x, factor), expected, atol=1e-12)


def test_smooth_is_causal_and_pure() -> None:
    x = np.array([3.0, -1.0, 4.0, 1.0, 5.0])
    full = smooth(x)
    np.testing.assert_allclose(smooth(x[:3]), full[:3])
    np.testing.assert_array_equal(x, [3.0, -1.0, 4.0, 1.0, 5.0])  # input untouched


@pytest.mark.parametrize("factor", [1.0, -0.1, 1.5])
def test_smooth_rejects_bad_factor(factor: float) -> None:
    with pytest.raises(ValueError, match="factor"):
        smooth([1.0, 2.0], factor)


@pytest.mark.parametrize("returns, block, expected", [
    ([1, 2, 3, 4, 5, 6], 2, [1.5, 3.5, 5.5]),
    ([1, 2, 3, 4, 5, 6, 7], 3, [2, 5]),  # trailing partial block dropped
    ([1, 2], 5, []),
    ([4, 8], 1, [4, 8]),
])
def test_block_means(returns: list[float], block: int, expected: list[float]) -> None:
    np.testing.assert_allclose(block_means(returns, block), expected)


@pytest.mark.parametrize("block", [0, -1, 2.0])
def test_block_means_rejects_bad_block(block: object) -> None:
    with pytest.raises(ValueError, match="block"):
        block_means([1, 2, 3], block)  # type: ignore[arg-type]


@pytest.mark.parametrize("curve, threshold, expected", [
    ([0.0, 0.1, 0.3, 0.6, 0.9], 0.25, 2),
    ([0.0, 0.1, 0.3, 0.6, 0.9], 0.6, 3),  # reaching it exactly counts
    ([0.5, 0.1, 0.9], 0.25, 0),
    ([0.0, 0.1, 0.2], 0.25, None),  # never reached
    ([0.0, 0.9, 0.1], 0.5, 1),  # the first crossing, even if it falls back
    ([], 0.5, None),
    ([np.nan, 0.7], 0.5, 1),
])
def test_time_to_threshold(curve: list[float], threshold: float, expected: int | None) -> None:
    assert time_to_threshold(np.array(curve), threshold) == expected


def test_threshold_times_in_episodes_and_frames_with_censoring() -> None:
    comp = np.array([[0.0, 0.3, 0.8], [0.0, 0.1, 0.2]])
    frames = np.array([[100, 250, 400], [90, 180, 300]])
    t = threshold_times(comp, frames, block=10, threshold=0.25)
    np.testing.assert_array_equal(t.episodes, [20, 30])  # end of block 1; censored at the end
    np.testing.assert_array_equal(t.frames, [250, 300])
    np.testing.assert_array_equal(t.censored, [False, True])


@pytest.mark.parametrize("x, y, expected", [
    ([5, 6, 7], [1, 2, 3], 1.0),  # all greater
    ([1, 2, 3], [5, 6, 7], 0.0),  # disjoint, all smaller
    ([2, 2], [2, 2, 2], 0.5),  # all equal: ties count one half
    ([1, 3], [2], 0.5),
    ([1, 2, 3], [2], 0.5),  # one below, one tie, one above
    ([10], [1, 20, 30, 40], 0.25),
])
def test_probability_of_improvement(x: list[float], y: list[float], expected: float) -> None:
    assert probability_of_improvement(np.array(x), np.array(y)) == pytest.approx(expected)


def test_probability_of_improvement_needs_both_sides() -> None:
    with pytest.raises(ValueError):
        probability_of_improvement(np.array([]), np.array([1.0]))


@pytest.mark.parametrize("value, expected", [(-905.3, 0.0), (120.4, 1.0),
                                             ((-905.3 + 120.4) / 2, 0.5), (-1930.999, -1.0)])
def test_competence_endpoints(value: float, expected: float) -> None:
    assert competence(np.array([value]), -905.3, 120.4)[0] == pytest.approx(expected)


@pytest.mark.parametrize("random_return, expert_return", [(10.0, 10.0), (5.0, -5.0)])
def test_competence_needs_expert_above_random(random_return: float, expert_return: float) -> None:
    with pytest.raises(ValueError, match="expert_return"):
        competence(np.array([0.0]), random_return, expert_return)


@pytest.mark.parametrize("t_config, t_bootstrap, expected", [
    (50, 100, 0.5),  # half the time: 50% faster
    (100, 100, 0.0),
    (150, 100, -0.5),  # slower is negative
    (0, 100, 1.0),
])
def test_speedup_sign_convention(t_config: float, t_bootstrap: float, expected: float) -> None:
    assert speedup(t_config, t_bootstrap) == pytest.approx(expected)


def test_speedup_of_zero_bootstrap_time_is_nan() -> None:
    assert np.isnan(speedup(10, 0))


def test_bootstrap_ci_contains_mean_and_shrinks_with_data() -> None:
    data = np.random.default_rng(1).normal(3.0, 1.0, size=400)
    small = bootstrap_ci(data[:10], np.random.default_rng(0))
    large = bootstrap_ci(data, np.random.default_rng(0))
    for interval, values in ((small, data[:10]), (large, data)):
        assert interval.estimate == pytest.approx(values.mean())
        assert interval.low < interval.estimate < interval.high
    assert large.high - large.low < (small.high - small.low) / 3


def test_bootstrap_ci_is_reproducible_and_takes_a_replicate_function() -> None:
    data = np.arange(10.0)
    assert bootstrap_ci(data, np.random.default_rng(5)) == bootstrap_ci(data, np.random.default_rng(5))
    fixed = bootstrap_ci(lambda g: 2.0, np.random.default_rng(0), n=50, point=2.0)
    assert fixed == Interval(2.0, 2.0, 2.0)
    with pytest.raises(ValueError, match="point"):
        bootstrap_ci(lambda g: 1.0, np.random.default_rng(0))
    assert np.isnan(bootstrap_ci(np.array([]), np.random.default_rng(0)).estimate)


def test_two_sample_ci_of_a_clear_difference() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.normal(10, 1, 8), rng.normal(0, 1, 8)
    d = two_sample_ci(x, y, lambda a, b: a.mean() - b.mean(), np.random.default_rng(1))
    assert d.estimate == pytest.approx(x.mean() - y.mean())
    assert 0 < d.low < d.estimate < d.high


def test_bootstrap_band_brackets_the_mean_curve() -> None:
    runs = np.array([[0.0, 1.0, 2.0], [2.0, 3.0, 4.0], [1.0, 2.0, 3.0]])
    low, high = bootstrap_band(runs, np.random.default_rng(0))
    mean = runs.mean(axis=0)
    assert np.all(low <= mean) and np.all(mean <= high)
    assert np.all(low >= runs.min(axis=0)) and np.all(high <= runs.max(axis=0))


def test_spread_over_the_first_fraction() -> None:
    runs = np.array([[0.0, 0.0, 0.0], [2.0, 4.0, 100.0]])
    # std (ddof 1) per x: sqrt(2), 2·sqrt(2), 50·sqrt(2); the first 2/3 is x = 0, 1.
    assert spread(runs, 2 / 3) == pytest.approx(1.5 * np.sqrt(2))
    assert spread(runs, 1.0) == pytest.approx(53 / 3 * np.sqrt(2))
    assert np.isnan(spread(runs[:1]))


@pytest.mark.parametrize("interval, expected", [
    (Interval(0.5, 0.3, 0.7), "reproduced"),
    (Interval(0.1, 0.0, 0.2), "not reproduced"),
    (Interval(0.3, 0.2, 0.4), "inconclusive"),  # straddles the boundary 0.25
    (Interval(0.3, float("nan"), float("nan")), "inconclusive"),
])
def test_verdict_against_a_boundary(interval: Interval, expected: str) -> None:
    assert verdict(interval, 0.25) == expected


def test_compare_faster_configuration() -> None:
    x = np.arange(6.0)
    fast = np.stack([-900 + 1000 / (1 + np.exp(-(x - 1.5 - s / 10))) for s in range(3)])
    slow = np.stack([-900 + 1000 / (1 + np.exp(-(x - 4.5 - s / 10))) for s in range(3)])
    frames = np.tile((x + 1) * 100, (3, 1))

    def runset(curves: np.ndarray) -> RunSet:
        comp = competence(curves, -900.0, 100.0)
        return RunSet(curves, curves[:, 0], curves[:, -1],
                      {0.5: threshold_times(comp, frames, 1, 0.5)})

    cmp = compare(runset(fast), runset(slow), np.random.default_rng(0), -900.0, n=300)
    sp = cmp.speedups[0]
    assert sp.episodes.estimate == pytest.approx(1 - 3 / 6)  # first at index 2 vs 5: 3 vs 6 blocks
    assert sp.frames.estimate == pytest.approx(1 - 300 / 600)
    assert sp.censored == sp.censored_bootstrap == 0
    assert cmp.area_difference.low > 0 and cmp.auc_ratio is not None and cmp.auc_ratio.low > 1
    assert cmp.jumpstart.estimate > 0
    assert cmp.probability_of_improvement.estimate == 1.0  # every fast final above every slow one
