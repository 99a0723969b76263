"""The weight schedule of PROTOCOL.md section 6 (protocol/schedule.py): table-driven cases."""

from __future__ import annotations

import pytest

from protocol.schedule import LATEST, WeightSchedule


@pytest.mark.parametrize(("period", "lag"), [(0, 0), (-5, 0), (10, -10), (10, 5), (10, 15)])
def test_impossible_schedules_are_refused(period: int, lag: int) -> None:
    with pytest.raises(ValueError, match="weight_"):
        WeightSchedule(period, lag)


@pytest.mark.parametrize(("frame", "refresh", "acting"), [
    (0, False, None), (1, False, None), (999, False, None),
    (1000, True, None),       # lag 1000: version 0 would act on; it is the initial weights
    (2000, True, 1000), (3000, True, 2000), (2500, False, 1500),
])
def test_refresh_frames_and_the_acting_version(frame: int, refresh: bool, acting: int | None) -> None:
    s = WeightSchedule(1000, 1000)
    assert s.refreshes_at(frame) is refresh
    assert s.acting_version(frame) == acting


def test_lag_zero_acts_with_the_version_asked_for_at_once() -> None:
    s = WeightSchedule(500, 0)
    assert [s.acting_version(t) for t in (500, 1000)] == [500, 1000]


@pytest.mark.parametrize(("period", "lag", "start", "asked"), [
    (1000, 1000, 0, []), (1000, 1000, 1000, []), (1000, 1000, 2000, [1000]),
    (1000, 1000, 2500, [2000]), (1000, 3000, 5000, [2000, 3000, 4000]),
    (1000, 3000, 2000, [1000]), (1000, 0, 5000, []), (100, 200, 250, [100, 200]),
])
def test_a_game_going_on_asks_again_for_what_it_waits_for(period: int, lag: int, start: int,
                                                          asked: list[int]) -> None:
    assert WeightSchedule(period, lag).asked_before(start) == asked


@pytest.mark.parametrize("start", range(0, 7001, 250))
def test_what_is_asked_again_is_what_a_game_from_zero_still_waits_for(start: int) -> None:
    """Play 0..start by the table: the versions asked for and not yet acted with."""
    s = WeightSchedule(1000, 2000)
    asked: set[int] = set()
    for t in range(1, start):
        if s.refreshes_at(t):
            asked.add(t)
            asked.discard(s.acting_version(t) or 0)
    assert s.asked_before(start) == sorted(asked)


@pytest.mark.parametrize(("version", "ok"), [(LATEST, True), (0, True), (1000, True),
                                             (3000, True), (500, False), (-2, False),
                                             (-1000, False)])
def test_requests(version: int, ok: bool) -> None:
    assert WeightSchedule(1000, 1000).is_request(version) is ok


def test_snapshots_and_what_is_kept() -> None:
    s = WeightSchedule(1000, 2000)
    assert [s.is_snapshot(v) for v in (0, 500, 1000, 4000)] == [False, False, True, True]
    assert s.oldest_kept(10_000) == 7_000


@pytest.mark.parametrize("lag", [0, 1000, 3000])
def test_every_version_a_game_waits_for_is_still_kept(lag: int) -> None:
    """The learner snapshots version v once the game has reached v; the game waits for v at
    frame v + lag, when the newest snapshot is at most v + lag: v must not be pruned yet."""
    s = WeightSchedule(1000, lag)
    for t in range(1000, 20_001, 1000):
        waited = s.acting_version(t)
        if waited is not None:
            assert waited >= s.oldest_kept(t)


@pytest.mark.parametrize(("seq", "end", "ok"), [(0, 1000, True), (0, 1001, False),
                                                (999, 1000, True), (999, 1001, False),
                                                (1000, 1050, True), (1950, 2000, True)])
def test_lockstep_messages_stay_in_one_period(seq: int, end: int, ok: bool) -> None:
    assert WeightSchedule(1000, 1000).within_period(seq, end) is ok
