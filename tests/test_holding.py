"""experiment.analysis.holding: collapses, the lowest point after the first 90%, the late window."""

from __future__ import annotations

import pytest

from experiment.analysis.holding import holding, over_seeds


def curve(rates: list[float], step: int = 2_500) -> list[dict]:
    return [{"frame": step * (i + 1), "success_rate": r} for i, r in enumerate(rates)]


@pytest.mark.parametrize("rates, collapse_frame", [
    ([0.0, 0.5, 0.1, 1.0], 7_500),      # exactly 50%, then exactly 10%: a collapse
    ([0.0, 0.49, 0.0, 1.0], None),     # never reached 50%: no collapse
    ([0.6, 0.11, 0.6, 0.11], None),    # never down to 10%
    ([0.9, 0.0, 1.0, 0.0], 5_000),     # counted once, at the first fall
])
def test_a_collapse_is_a_fall_to_10_after_50(rates: list[float], collapse_frame) -> None:
    assert holding(curve(rates)).collapse_frame == collapse_frame


def test_lowest_after_the_first_90_and_the_late_window() -> None:
    fig = holding(curve([0.2, 0.95, 0.3, 0.9, 1.0, 0.8]), hold_from=10_000, hold_to=12_500)
    assert fig.first_hold_frame == 5_000 and fig.lowest_after_hold == 0.3
    assert (fig.late_points, fig.late_min, fig.late_share) == (2, 0.9, 1.0)
    assert fig.holds and fig.best == 1.0 and fig.best_frame == 12_500
    never = holding(curve([0.2, 0.5]))
    assert never.first_hold_frame is None and never.lowest_after_hold is None
    assert never.late_points == 0 and not never.holds
    seeds = over_seeds([fig, never, holding(curve([0.6, 0.0]))])
    assert (seeds["runs"], seeds["collapses"], seeds["holding"], seeds["reached_hold"]) == (3, 1, 1, 1)
