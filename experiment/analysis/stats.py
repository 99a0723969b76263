"""The small statistics shared by the analysis and the figures (numpy only, pure functions).

The report's measures, paired tests and decision rules live in ``experiment/analysis/measures.py``,
``experiment/analysis/paired.py`` and ``experiment/analysis/claims.py``; their error rates are
simulated in ``experiment/analysis/simulate.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
