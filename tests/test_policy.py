"""ε-greedy acting: the schedule and the branches, as pure functions."""

import numpy as np
import pytest

from game.policy import EXPLOIT, EXPLORE, EpsilonSchedule, epsilon_greedy, greedy


@pytest.mark.parametrize("frame,expected", [(0, 1.0), (250, 0.775), (500, 0.55), (1000, 0.1),
                                            (5000, 0.1), (-3, 1.0)])
def test_linear_annealing(frame, expected):
    assert EpsilonSchedule(1.0, 0.1, 1000)(frame) == pytest.approx(expected)


def test_paper_schedule_is_one_million_frames():
    schedule = EpsilonSchedule()
    assert (schedule.start, schedule.end, schedule.anneal_frames) == (1.0, 0.1, 1_000_000)
    assert schedule(500_000) == pytest.approx(0.55)


@pytest.mark.parametrize("kwargs,field", [({"start": 1.5}, "start"), ({"end": -0.1}, "end"),
                                          ({"anneal_frames": 0}, "anneal_frames")])
def test_bad_schedule_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        EpsilonSchedule(**kwargs)


def test_greedy_breaks_ties_to_the_lowest_index():
    assert greedy(np.array([1.0, 3.0, 3.0, 0.0])) == 1


def test_branch_frequencies_follow_epsilon():
    rng = np.random.default_rng(0)
    q = np.array([0, 0, 0, 0, 5.0, 0, 0])
    picks = [epsilon_greedy(0.3, lambda: q, rng) for _ in range(20_000)]
    explore = np.mean([b == EXPLORE for _, b in picks])
    assert explore == pytest.approx(0.3, abs=0.015)
    assert all(a == 4 for a, b in picks if b == EXPLOIT)
    random_actions = np.bincount([a for a, b in picks if b == EXPLORE], minlength=7)
    assert random_actions.min() > 0.8 * random_actions.mean()


def test_random_stream_does_not_depend_on_the_branch():
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(50):
        epsilon_greedy(0.0, lambda: np.zeros(7), a)  # always exploits
        epsilon_greedy(1.0, lambda: np.zeros(7), b)  # always explores
    assert a.random() == b.random()


def test_q_values_are_computed_only_when_exploiting():
    calls = []
    epsilon_greedy(1.0, lambda: calls.append(1) or np.zeros(7), np.random.default_rng(0))
    assert calls == []


# ------------------------------------------------------------------------------- ε_T-greedy
from game.policy import TRANSFER, TransferSchedule, epsilon_t_greedy, top_k  # noqa: E402


@pytest.mark.parametrize("frame,p1", [(0, 0.9), (500, 0.45), (1000, 0.0), (4000, 0.0), (250, 0.675)])
def test_transfer_probability_decays_linearly_to_zero_at_t_tran(frame, p1):
    assert TransferSchedule(0.9, 1000)(frame) == pytest.approx(p1)


def test_transfer_off_by_default():
    schedule = TransferSchedule()
    assert not schedule.enabled and schedule(0) == 0.0


def test_top_k_picks_the_best_actions_best_first():
    q = np.array([0.1, 5.0, -2.0, 3.0, 3.0, 9.0, 0.0])
    assert top_k(q, 3).tolist() == [5, 1, 3]  # 3 and 4 tie: the lower index first


@pytest.mark.parametrize("frame", [0, 500, 1000, 3000])
def test_branch_frequencies_at_points_of_the_schedule(frame):
    """p1 = β0 (1 - t/T), p2 = ε (1 - p1), p3 = (1 - ε)(1 - p1), within 4 standard errors."""
    schedule, epsilon, n = TransferSchedule(0.9, 1000), 0.4, 20_000
    rng = np.random.default_rng(frame)
    expert_q = np.array([0, 1, 2, 3, 4, 5, 6.0])  # top 3: actions 6, 5, 4
    own_q = np.array([9, 0, 0, 0, 0, 0, 0.0])
    picks = [epsilon_t_greedy(epsilon, schedule(frame), lambda: own_q, lambda: expert_q, rng)
             for _ in range(n)]
    branches = np.array([b for _, b in picks])
    p1 = schedule(frame)
    expected = {TRANSFER: p1, EXPLORE: epsilon * (1 - p1), EXPLOIT: (1 - epsilon) * (1 - p1)}
    for branch, p in expected.items():
        tolerance = 4 * np.sqrt(max(p * (1 - p), 1e-12) / n) + 1e-9
        assert abs(np.mean(branches == branch) - p) <= tolerance
    transfer_actions = [a for a, b in picks if b == TRANSFER]
    assert set(transfer_actions) <= {4, 5, 6}
    if transfer_actions:  # uniform over the top three
        counts = np.bincount(transfer_actions, minlength=7)[4:]
        assert counts.min() > 0.8 * counts.mean()
    assert all(a == 0 for a, b in picks if b == EXPLOIT)


def test_expert_is_not_consulted_without_a_transfer_phase():
    calls = []
    for _ in range(100):
        epsilon_t_greedy(0.5, 0.0, lambda: np.zeros(7), lambda: calls.append(1) or np.zeros(7),
                         np.random.default_rng(0))
    assert calls == []
