"""Statistics of learning curves: exact, table-driven cases of each pure function."""

from __future__ import annotations

import numpy as np
import pytest

from experiment.analysis.stats import smooth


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
