"""The weight schedule of PROTOCOL.md section 6, implemented once for both sides.

A run's Welcome carries two numbers: the weight period K and the lag (a multiple of K), both in
frames. In deterministic mode they fix which weights act at every frame, whatever the speed of
either process:

==============================  ==========================================================
frame t = m·K (m ≥ 1)           the game flushes, asks for version t (``GetWeights``) and, if
                                t - lag > 0, waits for version t - lag and acts with it
frames before the first wait    the initial weights (version 0) act
a game going on at ``start``    asks again for every version it asked for in the last lag
                                frames: K-multiples v with start - lag <= v < start, v > 0
the learner's snapshots         versions v > 0 with v % K == 0, taken when every game has
                                reached v; it keeps v >= newest - lag - K, older ones can no
                                longer be asked for
a GetWeights version            a multiple of K (including 0), or -1 for the latest weights
lockstep Transitions            one message never crosses a multiple of K
==============================  ==========================================================

With lag = K the learner trains on one period while the game plays the next.
"""

from __future__ import annotations

from dataclasses import dataclass

LATEST = -1  # GetWeights.version asking for the learner's latest weights (async mode)


@dataclass(frozen=True)
class WeightSchedule:
    """When weights are refreshed and which version acts (PROTOCOL.md section 6)."""

    period: int  # [frames] K: the game refreshes its weights every K frames
    lag: int     # [frames] from frame m·K the game acts with version m·K - lag; a multiple of K

    def __post_init__(self) -> None:
        if self.period < 1:
            raise ValueError(f"weight_period must be >= 1 frame, got {self.period}")
        if self.lag < 0 or self.lag % self.period:
            raise ValueError(f"weight_lag must be a multiple of weight_period {self.period} "
                             f"(>= 0), got {self.lag}")

    def refreshes_at(self, frame: int) -> bool:
        """The game refreshes its weights before acting at ``frame``."""
        return frame > 0 and frame % self.period == 0

    def acting_version(self, frame: int) -> int | None:
        """At refresh ``frame``: the version that acts from it on (the game waits for it), or
        None while the initial weights act on."""
        version = frame - self.lag
        return version if version > 0 else None

    def asked_before(self, start: int) -> list[int]:
        """The versions a game that played from 0 to ``start`` asked for and still waits for:
        a game going on at ``start`` asks for them again."""
        first = -(-(start - self.lag) // self.period) * self.period
        return [v for v in range(first, start, self.period) if v > 0]

    def is_request(self, version: int) -> bool:
        """``version`` is one a GetWeights may name."""
        return version == LATEST or (version >= 0 and version % self.period == 0)

    def is_snapshot(self, version: int) -> bool:
        """The learner keeps a snapshot of ``version`` once every game has reached it."""
        return version > 0 and version % self.period == 0

    def oldest_kept(self, newest: int) -> int:
        """With snapshot ``newest`` taken, older snapshots than this can no longer be asked for."""
        return newest - self.lag - self.period

    def within_period(self, seq: int, end: int) -> bool:
        """Transitions [seq, end) stay inside one period (lockstep messages must)."""
        return seq // self.period == (end - 1) // self.period
