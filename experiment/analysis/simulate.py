"""Error rates of the report's decision rules, by simulation at the seed counts used.

Each function draws synthetic experiments where the truth is known and applies the rule exactly
as ``experiment/analysis/claims.py`` does; REPORT.md prints the rates before any verdict.

    * :func:`sign_flip_rates`: the paired sign-flip test (claims 1-3, 5, 6) at α = 0.05: its
      false-positive rate with no difference (normal, heavy-tailed t3 and skewed differences) and
      its power at a true mean difference of 0.5 and 1 standard deviation of the per-seed
      differences;
    * :func:`holm_fwer`: the family-wise error of m such tests, Holm-adjusted, under the null;
    * :func:`bootstrap_coverage`: how often the 95% paired percentile-bootstrap interval of a
      mean holds the true mean;
    * :func:`permutation_rates`: the within-seed label permutation test of claims 1, 2 and 6
      (four configurations' mean against one) with skewed times, beside a sign-flip test of the
      same difference;
    * :func:`variance_rates`: the variance claims' test (4a and 4b, a sign-flip test of per-seed
      Levene contrasts) with equal spreads, and with the outer periods' spread 1.5 and 2 times
      the inner ones', at α and at α / family; and the first edition's rule (D = min(std 150k,
      std 1M) − max(std 300k, std 700k), unpaired percentile bootstrap) on the same data.

Synthetic curves for the variance rule: per configuration k and seed s, over x points,
``mean_k(t) + σ_k · (ρ·u_s(t) + sqrt(1 − ρ²)·e_ks(t))``, with u and e AR(1) in t (φ = 0.8) and
ρ = 0.5 the correlation between configurations of one seed (they share layouts and streams).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from experiment.analysis.measures import ALPHA_SIM
from experiment.analysis.paired import (
    deviations, group_difference, interval_percentiles, sign_patterns,
)


def _p_values(d: np.ndarray, patterns: np.ndarray) -> np.ndarray:
    """Sign-flip p-values of each row of ``d`` (sims × n)."""
    observed = np.abs(d.mean(axis=1))
    null = np.abs(d @ patterns.T) / d.shape[1]  # (sims, K)
    return np.mean(null >= observed[:, None] - 1e-12, axis=1)


def _draw(kind: str, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Differences with mean 0 and standard deviation 1."""
    if kind == "normal":
        return rng.standard_normal(shape)
    if kind == "t3":
        return rng.standard_t(3, shape) / np.sqrt(3.0)
    if kind == "skewed":  # lognormal(0, 1), centred and scaled
        x = rng.lognormal(0.0, 1.0, shape)
        return (x - np.exp(0.5)) / np.sqrt((np.e - 1) * np.e)
    raise ValueError(kind)


def sign_flip_rates(n: int, sims: int, rng: np.random.Generator,
                    family: int = 1) -> dict[str, float]:
    """Rates at α, and the power at the strictest Holm threshold of a family, α / family."""
    patterns = sign_patterns(n, rng)
    rates = {"smallest possible p": 2.0 / len(patterns) if n <= 12 else 1.0 / len(patterns)}
    for kind in ("normal", "t3", "skewed"):
        rates[f"false positive ({kind})"] = float(
            np.mean(_p_values(_draw(kind, rng, (sims, n)), patterns) < ALPHA_SIM))
    for effect in (0.5, 1.0):
        for kind in ("normal", "t3"):
            rates[f"power at {effect:g} sd ({kind})"] = float(
                np.mean(_p_values(_draw(kind, rng, (sims, n)) + effect, patterns) < ALPHA_SIM))
        rates[f"power at {effect:g} sd, alpha/{family} (normal)"] = float(np.mean(
            _p_values(_draw("normal", rng, (sims, n)) + effect, patterns) < ALPHA_SIM / family))
    return rates


def holm_fwer(m: int, n: int, sims: int, rng: np.random.Generator) -> dict[str, float]:
    """Family-wise error of m independent null sign-flip tests: unadjusted and Holm-adjusted."""
    patterns = sign_patterns(n, rng)
    p = np.stack([_p_values(_draw("normal", rng, (sims, n)), patterns) for _ in range(m)], axis=1)
    ordered = np.sort(p, axis=1)
    # Holm rejects anything iff the smallest p is below α / m.
    return {"unadjusted": float(np.mean((p < ALPHA_SIM).any(axis=1))),
            "Holm": float(np.mean(ordered[:, 0] < ALPHA_SIM / m))}


def bootstrap_coverage(n: int, sims: int, resamples: int, rng: np.random.Generator,
                       expanded: bool = True) -> float:
    """How often the 95% paired bootstrap interval of a mean (normal differences) holds the
    true mean: the expanded percentile interval the report uses, or the plain one."""
    d = _draw("normal", rng, (sims, n))
    draws = rng.integers(0, n, size=(resamples, n))
    means = d[:, draws].mean(axis=2)  # (sims, resamples)
    low, high = np.percentile(means, interval_percentiles(n) if expanded else (2.5, 97.5),
                              axis=1)
    return float(np.mean((low <= 0) & (0 <= high)))


def _ar1(rng: np.random.Generator, shape: tuple[int, ...], phi: float = 0.8) -> np.ndarray:
    e = rng.standard_normal(shape)
    out = np.empty(shape)
    out[..., 0] = e[..., 0]
    for t in range(1, shape[-1]):
        out[..., t] = phi * out[..., t - 1] + np.sqrt(1 - phi * phi) * e[..., t]
    return out


def _curves(rng: np.random.Generator, seeds: int, points: int, sigmas: np.ndarray,
            rho: float = 0.5) -> np.ndarray:
    """(K, S, x) synthetic curves; configurations differ in mean and in spread ``sigmas``."""
    k = len(sigmas)
    means = np.linspace(0.0, 3.0, k)[:, None, None] + np.linspace(-2.0, 2.0, points)
    shared = _ar1(rng, (1, seeds, points))
    own = _ar1(rng, (k, seeds, points))
    return means + sigmas[:, None, None] * (rho * shared + np.sqrt(1 - rho * rho) * own)


def _old_rule(groups: np.ndarray, rng: np.random.Generator, resamples: int) -> str:
    """The first edition's variance verdict on (K=4, S, x) curves: D = min(std 150k, std 1M) −
    max(std 300k, std 700k), each configuration's seeds resampled on their own."""
    seeds = groups.shape[1]
    spreads = np.stack([np.std(g[rng.integers(0, seeds, (resamples, seeds))], axis=1,
                               ddof=1).mean(axis=-1) for g in groups])  # (4, R)
    d = np.minimum(spreads[0], spreads[3]) - np.maximum(spreads[1], spreads[2])
    low, high = np.percentile(d, [2.5, 97.5])
    return "reproduced" if low > 0 else "not reproduced" if high < 0 else "inconclusive"


@dataclass(frozen=True)
class VarianceRates:
    ratio: float  # true spread of 150k and 1M / that of 300k and 700k
    reproduced: float  # share of simulated experiments the new rule calls "reproduced" at α
    reversed: float  # ... "reversed" at α
    reproduced_strict: float  # ... "reproduced" at Holm's strictest threshold α / family
    old_reproduced: float  # the first edition's rule: "reproduced"
    old_not_reproduced: float  # ... "not reproduced"


def variance_rates(seeds: int, points: int, sims: int, resamples: int,
                   rng: np.random.Generator, family: int = 1,
                   ratios: tuple[float, ...] = (1.0, 1.5, 2.0)) -> list[VarianceRates]:
    """Claim 4a's rule (a sign-flip test of per-seed Levene contrasts of 150k against 300k and
    700k; 4b is the same with 1M) and the first edition's rule on the same curves."""
    patterns = sign_patterns(seeds, rng)
    out = []
    for ratio in ratios:
        sigmas = np.array([ratio, 1.0, 1.0, ratio])
        contrasts, old = [], {"reproduced": 0, "not reproduced": 0, "inconclusive": 0}
        for _ in range(sims):
            g = _curves(rng, seeds, points, sigmas)
            z = deviations(list(g))
            contrasts.append(z[0] - z[[1, 2]].mean(axis=0))  # claim 4a; 4b is its mirror
            old[_old_rule(g, rng, resamples)] += 1
        d = np.array(contrasts)
        p = _p_values(d, patterns)
        up = d.mean(axis=1) > 0
        out.append(VarianceRates(ratio, float(np.mean((p < ALPHA_SIM) & up)),
                                 float(np.mean((p < ALPHA_SIM) & ~up)),
                                 float(np.mean((p < ALPHA_SIM / family) & up)),
                                 old["reproduced"] / sims, old["not reproduced"] / sims))
    return out


def permutation_rates(seeds: int, sims: int, rng: np.random.Generator) -> dict[str, float]:
    """False positives of claims 1-2's test (the mean of four configurations' times against
    bootstrap's, labels permuted within seeds) with all five exchangeable, for skewed times;
    and of a sign-flip test of the same difference, which assumes it symmetric."""
    patterns = sign_patterns(seeds, rng)
    found = {"permutation": 0, "sign-flip": 0}
    for _ in range(sims):
        times = rng.lognormal(0.0, 1.0, (5, seeds))
        found["permutation"] += group_difference(times[1:], times[0], rng, 10).p < ALPHA_SIM
        d = times[1:].mean(axis=0) - times[0]
        found["sign-flip"] += _p_values(d[None], patterns)[0] < ALPHA_SIM
    return {f"false positive, skewed times ({k})": v / sims for k, v in found.items()}


def error_rates(seeds: int, points: int, family: int, rng: np.random.Generator,
                sims: int = 2000, variance_sims: int = 300,
                permutations: int = 500) -> dict[str, object]:
    """Every rate REPORT.md states, for ``seeds`` paired seeds and a family of ``family`` tests."""
    family = max(1, family)
    return {"seeds": seeds, "sims": sims, "variance_sims": variance_sims, "family": family,
            "sign_flip": sign_flip_rates(seeds, sims, rng, family),
            "permutation": permutation_rates(seeds, max(50, variance_sims), rng),
            "holm": holm_fwer(family, seeds, sims, rng),
            "bootstrap_coverage": bootstrap_coverage(seeds, sims, 1000, rng),
            "plain_percentile_coverage": bootstrap_coverage(seeds, sims, 1000, rng, False),
            "variance": [r.__dict__ for r in variance_rates(seeds, points, variance_sims,
                                                            permutations, rng, family)]}
