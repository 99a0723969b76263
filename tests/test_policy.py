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
