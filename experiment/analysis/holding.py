"""Does a run hold what it learned? Figures of one evaluation curve (greedy success per point).

A curve is the evaluator's points in frame order (``eval.jsonl``: ``frame``, ``success_rate``).

* **Collapse**: the run reached ``COLLAPSE_HIGH`` (50%) greedy success at a point and fell to
  ``COLLAPSE_LOW`` (10%) or below at a later point. Counted once per run, at the first such fall
  (``collapse_frame``); a run that never reached 50% cannot collapse (it never learned).
* **Lowest after the first 90%**: the lowest point after the first point at or above
  ``HOLD_LEVEL``; None if no point reached it.
* **Late window** [``hold_from``, ``hold_to``] frames: the mean and lowest point there, and the
  share of its points at or above ``HOLD_LEVEL`` ("holds": every point there is at or above it).

Pure functions of the points: `bench stability`, `train`'s closing lines and the experiment's
per-arm collapse counts read the same definition.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

COLLAPSE_HIGH, COLLAPSE_LOW = 0.5, 0.1  # [success rate] reached, then fell to at or below
HOLD_LEVEL = 0.9  # [success rate] the level a run must hold


@dataclass(frozen=True)
class Holding:
    """What one curve did; frames in [frames], rates in [0, 1]."""

    points: int  # evaluation points read
    best: float | None  # highest success rate
    best_frame: int | None  # its first frame
    collapse_frame: int | None  # the first point at <= COLLAPSE_LOW after one at >= COLLAPSE_HIGH
    first_hold_frame: int | None  # the first point at >= HOLD_LEVEL
    lowest_after_hold: float | None  # the lowest point after first_hold_frame (None: none after)
    late_points: int  # points in the late window
    late_mean: float | None
    late_min: float | None
    late_share: float | None  # share of late points at >= HOLD_LEVEL

    @property
    def collapsed(self) -> bool:
        return self.collapse_frame is not None

    @property
    def holds(self) -> bool:
        """Every late point at or above HOLD_LEVEL (and there is at least one)."""
        return self.late_min is not None and self.late_min >= HOLD_LEVEL


def holding(curve: Iterable[Mapping], hold_from: int = 40_000,  # type: ignore[type-arg]
            hold_to: int | None = None) -> Holding:
    """The figures of `curve` (points with ``frame`` and ``success_rate``), see the module."""
    points = sorted(((int(p["frame"]), float(p["success_rate"])) for p in curve))
    best_frame, best = (None, None)
    collapse_frame = first_hold = None
    reached = False
    after_hold: list[float] = []
    for frame, rate in points:
        if best is None or rate > best:
            best_frame, best = frame, rate
        if first_hold is not None:
            after_hold.append(rate)
        elif rate >= HOLD_LEVEL:
            first_hold = frame
        if reached and collapse_frame is None and rate <= COLLAPSE_LOW:
            collapse_frame = frame
        reached = reached or rate >= COLLAPSE_HIGH
    late = [r for f, r in points if f >= hold_from and (hold_to is None or f <= hold_to)]
    return Holding(points=len(points), best=best, best_frame=best_frame,
                   collapse_frame=collapse_frame, first_hold_frame=first_hold,
                   lowest_after_hold=min(after_hold) if after_hold else None,
                   late_points=len(late), late_mean=sum(late) / len(late) if late else None,
                   late_min=min(late) if late else None,
                   late_share=sum(r >= HOLD_LEVEL for r in late) / len(late) if late else None)


def fall(fig: Holding) -> str:
    """The collapse in words, for a closing line."""
    if not fig.collapsed:
        return "no collapse"
    return (f"collapsed at frame {fig.collapse_frame:,} (it had reached {COLLAPSE_HIGH:.0%}; "
            f"<= {COLLAPSE_LOW:.0%} there)")


def over_seeds(runs: Sequence[Holding]) -> dict[str, object]:
    """The figures over runs: counts of collapses and holds, means of the late figures."""
    def mean(values: list[float]) -> float | None:
        return sum(values) / len(values) if values else None

    return {"runs": len(runs), "collapses": sum(r.collapsed for r in runs),
            "holding": sum(r.holds for r in runs),
            "late_mean": mean([r.late_mean for r in runs if r.late_mean is not None]),
            "late_min_mean": mean([r.late_min for r in runs if r.late_min is not None]),
            "late_min_worst": min((r.late_min for r in runs if r.late_min is not None),
                                  default=None),
            "lowest_after_hold_mean": mean([r.lowest_after_hold for r in runs
                                            if r.lowest_after_hold is not None]),
            "reached_hold": sum(r.first_hold_frame is not None for r in runs)}
