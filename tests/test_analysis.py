"""The analysis's curves, measures and paired tests, and the simulated error rates of the rules."""

from __future__ import annotations

import numpy as np
import pytest

from experiment.analysis.measures import auc, episode_time, fill, grid_means, on_grid
from experiment.analysis.claims import PairedTest, size_against
from experiment.analysis.paired import (
    group_difference, holm, mean_difference, sign_flip_p, speedup_test, variance_test,
)
from experiment.analysis.simulate import error_rates, holm_fwer, sign_flip_rates, variance_rates
from experiment.analysis.stats import Interval


def test_grid_means_put_each_episode_in_the_block_where_it_ends() -> None:
    # budget 100 in 4 blocks: (0, 25], (25, 50], (50, 75], (75, 100]
    frames = np.array([10, 25, 30, 90, 100])
    values = np.array([1.0, 3.0, 5.0, 7.0, 9.0])
    np.testing.assert_allclose(grid_means(frames, values, 100, 4), [2.0, 5.0, np.nan, 8.0])
    np.testing.assert_allclose(fill(grid_means(frames, values, 100, 4)), [2.0, 5.0, 5.0, 8.0])
    np.testing.assert_allclose(fill(np.array([np.nan, np.nan, 3.0, np.nan])), [3, 3, 3, 3])


def test_evaluation_points_are_read_at_each_blocks_end() -> None:
    # points at frames 30 and 60 of a 100-frame budget read in 4 blocks (ends 25, 50, 75, 100)
    np.testing.assert_allclose(on_grid(np.array([30.0, 60.0]), np.array([0.2, 0.8]), 100, 4),
                               [np.nan, 0.2, 0.8, 0.8])
    assert np.isnan(on_grid(np.array([]), np.array([]), 100, 4)).all()


def test_times_to_threshold_at_the_resolution_of_episodes() -> None:
    # window 20 frames: trailing means at episode ends 20, 30, 40, 50 of a 100-frame budget
    frames = np.array([10.0, 20.0, 30.0, 40.0, 50.0])
    returns = np.array([0.0, 0.0, 10.0, 10.0, 10.0])
    assert episode_time(frames, returns, 9.9, 20.0, 100) == (40.0, False, False)
    assert episode_time(frames, returns, 4.0, 20.0, 100) == (30.0, False, False)
    assert episode_time(frames, returns, -1.0, 20.0, 100) == (20.0, False, True)  # the floor
    assert episode_time(frames, returns, 11.0, 20.0, 100) == (100.0, True, False)  # censored
    assert episode_time(frames[:1], returns[:1], 0.0, 20.0, 100) == (100.0, True, False)


def test_auc_ignores_points_with_no_value() -> None:
    np.testing.assert_allclose(auc(np.array([[1.0, np.nan, 3.0], [np.nan] * 3])), [2.0, np.nan])


@pytest.mark.parametrize("n", [5, 10])
def test_sign_flip_p_is_exact(n: int) -> None:
    rng = np.random.default_rng(0)
    assert sign_flip_p(np.ones(n), rng) == pytest.approx(2 / 2 ** n)  # all one sign
    assert sign_flip_p(np.zeros(n), rng) == 1.0
    d = np.array([3.0, -1.0, 2.0, 2.0, -0.5])
    # brute force: share of the 32 sign patterns with |mean| at least the observed one
    patterns = np.array([[(-1) ** ((k >> i) & 1) for i in range(5)] for k in range(32)])
    expected = np.mean(np.abs(patterns @ d) >= abs(d.sum()) - 1e-12)
    assert sign_flip_p(d, rng) == pytest.approx(expected)


def test_paired_tests_see_what_pairing_removes() -> None:
    rng = np.random.default_rng(1)
    seed_effect = rng.normal(0, 100.0, 10)  # seeds differ a lot; the configurations by +5
    x, y = seed_effect + 5.0 + rng.normal(0, 1.0, 10), seed_effect + rng.normal(0, 1.0, 10)
    test = mean_difference(x, y, rng)
    assert test.p < 0.01 and test.interval.low > 0 and test.seeds == 10
    # time to threshold: half the bootstrap's time is a speed-up of 50%
    speed = speedup_test(np.full(10, 500.0), np.full(10, 1_000.0), rng)
    assert speed.estimate == pytest.approx(0.5) and speed.p == pytest.approx(2 / 1024)


def test_holm_adjusts_in_order() -> None:
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03, 0.5]), [0.04, 0.09, 0.09, 0.5])
    adjusted = holm([0.02, float("nan")])
    assert adjusted[0] == pytest.approx(0.02) and np.isnan(adjusted[1])


def test_variance_test_finds_a_real_difference_and_is_blind_to_means() -> None:
    rng = np.random.default_rng(2)
    base = rng.normal(0, 1.0, (10, 20))
    # same spread, very different means: no difference in spread to find
    equal = [base + 100.0 * k + rng.normal(0, 1.0, (10, 20)) for k in range(4)]
    wide = [equal[0] * 3.0, equal[1], equal[2], equal[3] * 3.0]
    assert variance_test(equal, (0, 3), (1, 2), rng, 500).p > 0.05
    found = variance_test(wide, (0, 3), (1, 2), rng, 500)
    assert found.p < 0.01 and found.estimate > 0


def test_a_bound_is_never_sized_as_precise() -> None:
    test = PairedTest(0.8, Interval(0.8, 0.7, 0.875), 0.002, 10, "sign-flip")
    assert size_against(test, 0.5, "").startswith("larger than the paper's 50%")
    assert size_against(test, 0.5, "at least").startswith("at least 70%: larger")
    low = PairedTest(0.3, Interval(0.3, 0.2, 0.4), 0.002, 10, "sign-flip")
    assert "cannot be told" in size_against(low, 0.5, "at least")  # a lower bound below 50%
    assert "ceiling" in size_against(test, 0.5, "at least", ceiling=0.875)
    assert "undetermined" in size_against(test, 0.5, "undetermined")


def test_simulated_error_rates_of_the_rules() -> None:
    rng = np.random.default_rng(3)
    rates = sign_flip_rates(10, 2000, rng, family=10)
    assert 0.03 < rates["false positive (normal)"] < 0.07
    assert 0.03 < rates["false positive (t3)"] < 0.07
    assert rates["power at 1 sd (normal)"] > 0.6
    assert rates["power at 1 sd, alpha/10 (normal)"] < rates["power at 1 sd (normal)"]
    assert sign_flip_rates(5, 500, rng)["false positive (normal)"] == 0.0  # p >= 1/16 always
    fwer = holm_fwer(9, 10, 2000, rng)
    assert fwer["unadjusted"] > 0.25 and fwer["Holm"] < 0.07
    equal, _, wide = variance_rates(10, 20, 100, 300, rng)
    assert equal.reproduced + equal.reversed < 0.12
    assert wide.reproduced > 0.8
    # the first edition's rule calls equal spreads "not reproduced" far more often than 5%
    assert equal.old_not_reproduced > 0.1
    summary = error_rates(10, 20, 9, rng, sims=200, variance_sims=10, permutations=100)
    assert set(summary) >= {"sign_flip", "holm", "bootstrap_coverage", "variance"}


def test_the_mean_of_several_against_one_permutes_labels_within_seeds() -> None:
    rng = np.random.default_rng(4)
    seeds = rng.normal(0, 50.0, 10)
    group = np.array([seeds + 10.0 + rng.normal(0, 1, 10) for _ in range(4)])
    test = group_difference(group, seeds + rng.normal(0, 1, 10), rng)
    assert test.estimate == pytest.approx(10.0, abs=1.5) and "permutation" in test.method
    # a sampled p counts the observed statistic: never 0, at least 1 / (draws + 1)
    assert 0 < test.p <= 2 / 4097
    same = group_difference(group[:, :], group[0], rng)
    assert same.p > 0.05


def test_the_expanded_percentile_interval_keeps_its_coverage_at_ten_seeds() -> None:
    from experiment.analysis.paired import interval_percentiles
    from experiment.analysis.simulate import bootstrap_coverage

    low, high = interval_percentiles(10)  # z = sqrt(10/9) * t(0.975, 9) = 2.384
    assert low == pytest.approx(0.856, abs=0.01) and high == pytest.approx(100 - low)
    assert interval_percentiles(1000) == pytest.approx((2.5, 97.5), abs=0.01)
    rng = np.random.default_rng(5)
    expanded = bootstrap_coverage(10, 2000, 500, rng)
    plain = bootstrap_coverage(10, 2000, 500, rng, expanded=False)
    assert expanded > 0.92 and plain < 0.92
