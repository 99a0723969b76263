"""The paper's claims, each decided by a stated rule on paired seeds.

Rules (written in REPORT.md before any number; their error rates are simulated by
``experiment/analysis/simulate.py`` at the seed counts used)
    * **Direction.** Every claim is a signed statistic whose sign the paper predicts. It is tested
      against "no difference" by a paired test: a sign-flip test of per-seed differences (exact,
      all 2^n sign patterns) where one configuration meets another, a permutation of the labels
      within each seed where the mean of several meets one (claims 1, 2, 6), and a sign-flip
      test of per-seed Levene contrasts for the variance claim (4). The claims of one task form a family, and their p-values are Holm-adjusted:
      "direction reproduced" if the adjusted p is below 0.05 and the sign is the paper's,
      "direction reversed" if it is below 0.05 and the sign is the other, else "inconclusive".
      Rows marked *secondary* (each transfer period on its own) are shown with unadjusted p and
      decide nothing.
    * **Size.** Reported apart from the direction, as the statistic's 95% paired-bootstrap
      interval against the paper's figure where the paper gives one: "consistent" if the
      interval holds it, else "larger" or "smaller" with the ratio. A statistic that censoring or
      the resolution floor makes a bound is reported as "at least" or "at most", never as a
      precise figure, and a bound cannot call a size smaller (or larger) than it can see.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from experiment.design import paper
from experiment.analysis.measures import BLOCKS, VARIANCE_BLOCKS, TaskAnalysis, auc
from experiment.analysis.paired import (
    NAN_TEST, PairedTest, group_difference, holm, mean_difference, paired_bootstrap, speedup_test,
    spread, variance_test,
)
from experiment.analysis.stats import Interval

ALPHA = 0.05


@dataclass(frozen=True)
class Claim:
    """One claim of the paper on one task, what we measured and the verdict."""

    key: str  # "1", "3a", "6b", "6b·300k" ...
    claim: str  # the claim in a few words
    paper: str  # the paper's figure or words
    measure: str  # what the statistic is
    test: PairedTest
    expected: int  # +1 if the paper predicts a positive statistic
    primary: bool  # in the Holm family
    bound: str = ""  # "", "at least", "at most" or "undetermined"
    size: str = ""  # the size against the paper's figure
    note: str = ""  # censoring, floors, seeds
    unit: str = "return"  # how the statistic reads: "pct" (a fraction), "return" or "log"
    p_holm: float = float("nan")
    verdict: str = "inconclusive"


def _direction(test: PairedTest, expected: int, p: float) -> str:
    if not np.isfinite(p) or p >= ALPHA or test.direction == 0:
        return "inconclusive"
    return "direction reproduced" if test.direction == expected else "direction reversed"


def _fmt(x: float, unit: str) -> str:
    if not np.isfinite(x):
        return "n/a"
    return {"pct": f"{100 * x:+.0f}%", "points": f"{100 * x:+.1f} pts", "log": f"{x:+.2f}",
            "ratio": f"{x:.2f}"}.get(unit, f"{x:+.0f}")


def interval_text(i: Interval, unit: str = "return") -> str:
    """``estimate [low, high]`` in ``unit``: "pct" (fraction as %), "points" (fraction as
    percentage points), "log", "ratio" or "return"."""
    if not np.isfinite(i.estimate):
        return "n/a"
    if not (np.isfinite(i.low) and np.isfinite(i.high)):
        return f"{_fmt(i.estimate, unit)} [n/a]"
    return f"{_fmt(i.estimate, unit)} [{_fmt(i.low, unit)}, {_fmt(i.high, unit)}]"


def size_against(test: PairedTest, figure: float, bound: str, ceiling: float | None = None) -> str:
    """The statistic's size against the paper's ``figure`` (both speed-ups, fractions)."""
    i = test.interval
    if not (np.isfinite(i.low) and np.isfinite(i.high)):
        return "size not computable"
    ratio = f"{test.estimate / figure:.1f}× it"
    touches = (f"; the interval reaches the measurable ceiling {ceiling:.0%}"
               if ceiling is not None and i.high >= ceiling - 1e-9 else "")
    if bound == "undetermined":
        return f"size undetermined (censored on both sides){touches}"
    if bound == "at least":
        if i.low > figure:
            return f"at least {i.low:.0%}: larger than the paper's {figure:.0%}{touches}"
        return (f"at least {test.estimate:.0%} (a lower bound): whether smaller than the paper's "
                f"{figure:.0%} cannot be told{touches}")
    if bound == "at most":
        if i.high < figure:
            return f"at most {i.high:.0%}: smaller than the paper's {figure:.0%}"
        return (f"at most {test.estimate:.0%} (an upper bound): whether larger than the paper's "
                f"{figure:.0%} cannot be told")
    if i.low <= figure <= i.high:
        return f"consistent with the paper's {figure:.0%} ({ratio}){touches}"
    return f"{'larger' if i.low > figure else 'smaller'} than the paper's {figure:.0%} ({ratio}){touches}"


def _transfer(ta: TaskAnalysis, exp_configurations) -> list:  # type: ignore[no-untyped-def]
    found = [exp_configurations[n] for n in ta.curves if exp_configurations[n].kind == "transfer"]
    return sorted(found, key=lambda c: c.paper_transfer_period or 0)


def _named(ta: TaskAnalysis, exp_configurations, kind: str) -> str | None:  # type: ignore[no-untyped-def]
    return next((n for n in ta.curves if exp_configurations[n].kind == kind), None)


def _speed_claims(ta: TaskAnalysis, configurations, rng: np.random.Generator,  # type: ignore[no-untyped-def]
                  resamples: int, expert_of: Callable[[int], int]) -> list[Claim]:
    claims = []
    boot = _named(ta, configurations, "bootstrap")
    transfer = _transfer(ta, configurations)
    block = ta.budget / BLOCKS
    for key, threshold in (("1", 0.25), ("2", 0.75)):
        figure = paper.PAPER_SPEEDUP[threshold]
        text = (f"ε_T-greedy, averaged over transfer periods, reaches {threshold:.0%} competence "
                f"faster than bootstrap")
        wording = f"~{figure:.0%} faster at ~{threshold:.0%} competence (on average)"
        measure = ("speed-up 1 − mean t(transfer) / mean t(bootstrap), t the frames to the "
                   "threshold, transfer's t averaged over its periods per seed")
        if boot is None or not transfer or not ta.times:
            claims.append(Claim(key, text, wording, measure, NAN_TEST, +1, True,
                                note="not computable (no bootstrap or transfer runs, or no levels)"))
            continue
        names = [c.name for c in transfer]
        seeds = ta.common_seeds([boot, *names])
        if not seeds:
            claims.append(Claim(key, text, wording, measure, NAN_TEST, +1, True,
                                note="no seed has both bootstrap and every transfer period"))
            continue

        def rows(name: str, field: str) -> np.ndarray:
            times = ta.times[name][threshold]
            return getattr(times, field)[ta.curves[name].rows(seeds)]

        t_boot = rows(boot, "frames")
        t_tr = np.array([rows(n, "frames") for n in names])  # (periods × seeds)
        censored_boot = int(rows(boot, "censored").sum())
        floor_boot = int(rows(boot, "floor").sum())
        floor_tr = int(sum(rows(n, "floor").sum() for n in names))
        censored_tr = int(sum(rows(n, "censored").sum() for n in names))
        bound = _bound(censored_boot + floor_tr, censored_tr + floor_boot)
        ceiling = 1.0 - block / float(t_boot.mean())
        test = speedup_test(t_tr, t_boot, rng, resamples)
        per_expert = _per_expert(seeds, expert_of, lambda g: 1.0 - t_tr[:, g].mean()
                                 / t_boot[g].mean(), "pct")
        note = (f"{len(seeds)} seeds; bootstrap censored {censored_boot}/{len(seeds)}, at the "
                f"floor {floor_boot}/{len(seeds)}; transfer runs at the floor "
                f"{floor_tr}/{len(seeds) * len(names)}, censored "
                f"{censored_tr}/{len(seeds) * len(names)}; threshold "
                f"{ta.times[boot][threshold].level:.0f}; {_speed_reading(test)}{per_expert}")
        alt = figure / (1 + figure)
        size = (f"{size_against(test, figure, bound, ceiling)}; reading the paper's ~{figure:.0%} "
                f"as a speed increase instead (a {alt:.0%} time cut): "
                f"{size_against(test, alt, bound)}")
        claims.append(Claim(key, text, wording, measure, test, +1, True, bound, size, note,
                            unit="pct"))
        for c in transfer:
            t_c = rows(c.name, "frames")
            b = _bound(censored_boot + int(rows(c.name, "floor").sum()),
                       int(rows(c.name, "censored").sum()) + floor_boot)
            t = speedup_test(t_c, t_boot, rng, resamples)
            claims.append(Claim(f"{key}·{c.label.split()[-1]}", f"{c.label} against bootstrap",
                                wording, "speed-up", t, +1, False, b,
                                size_against(t, figure, b, ceiling),
                                f"floor {int(rows(c.name, 'floor').sum())}/{len(seeds)}, "
                                f"censored {int(rows(c.name, 'censored').sum())}/{len(seeds)}",
                                unit="pct"))
    return claims


def _speed_reading(test: PairedTest) -> str:
    """The same speed-up read as a speed increase, t_bootstrap / t_transfer − 1."""
    s = test.estimate
    if not np.isfinite(s) or s >= 1:
        return "as a speed increase: n/a"
    return f"as a speed increase (t_boot / t_transfer − 1): {s / (1 - s):+.0%}"


def _per_expert(seeds: Sequence[int], expert_of: Callable[[int], int],
                statistic: Callable[[np.ndarray], float], unit: str) -> str:
    """The statistic on the seeds of each expert (index arrays into ``seeds``)."""
    groups: dict[int, list[int]] = {}
    for i, seed in enumerate(seeds):
        groups.setdefault(expert_of(seed), []).append(i)
    if len(groups) < 2:
        return ""
    parts = []
    for k, idx in sorted(groups.items()):
        value = statistic(np.array(idx))
        parts.append(f"expert {k} ({len(idx)} seeds) {_fmt(value, unit)}")
    return "; by expert: " + ", ".join(parts)


def _wins(x: np.ndarray, y: np.ndarray) -> str:
    """How many paired seeds favour x (ties half): the paired probability of improvement."""
    wins = float(np.sum(x > y) + 0.5 * np.sum(x == y))
    return f"better in {wins:g} of {len(x)} seeds"


def _bound(toward_larger: int, toward_smaller: int) -> str:
    """Censored bootstrap runs and transfer runs at the floor make the true speed-up larger than
    measured; censored transfer runs and bootstrap runs at the floor make it smaller."""
    if toward_larger and toward_smaller:
        return "undetermined"
    return "at least" if toward_larger else "at most" if toward_smaller else ""


def _auc_rows(ta: TaskAnalysis, names: Sequence[str], seeds: Sequence[int],
              what: str = "returns") -> list[np.ndarray]:
    return [auc(getattr(ta.curves[n], what)[ta.curves[n].rows(seeds)]) for n in names]


def _the_four_periods(ta: TaskAnalysis, configurations) -> list[str]:  # type: ignore[no-untyped-def]
    """The names of the paper's four transfer periods' configurations in period order, or []
    unless all four have runs on the task."""
    by_period = {c.paper_transfer_period: c.name for c in _transfer(ta, configurations)}
    periods = list(paper.TRANSFER_PERIODS.values())
    return [by_period[p] for p in periods] if all(p in by_period for p in periods) else []


def _ordering_claims(ta: TaskAnalysis, configurations, rng: np.random.Generator,  # type: ignore[no-untyped-def]
                     resamples: int) -> list[Claim]:
    names = _the_four_periods(ta, configurations)
    if not names:
        return []
    seeds = ta.common_seeds(names)
    a150, a300, a700, a1m = _auc_rows(ta, names, seeds)
    claims = []
    for key, text, hi, lo in (("3a", "T_tran 300k learns faster than 150k", a300, a150),
                              ("3b", "T_tran 700k learns faster than 300k", a700, a300),
                              ("3c", "T_tran 1M learns slower than 700k", a700, a1m)):
        test = mean_difference(hi, lo, rng, resamples)
        claims.append(Claim(key, text, "longer periods faster up to 700k; 1M slower",
                            "paired difference of the area under the training-return curve "
                            "(mean return over the 50 blocks)", test, +1, True,
                            note=f"{len(seeds)} seeds; {_wins(hi, lo)}"))
    return claims


def _variance_claim(ta: TaskAnalysis, configurations, rng: np.random.Generator,  # type: ignore[no-untyped-def]
                    resamples: int) -> list[Claim]:
    names = _the_four_periods(ta, configurations)
    if not names:
        return []
    seeds = ta.common_seeds(names)
    groups = [ta.curves[n].returns[ta.curves[n].rows(seeds), :VARIANCE_BLOCKS] for n in names]
    spreads = ", ".join(f"{configurations[n].label.split()[-1]} {spread(g):.0f}"
                        for n, g in zip(names, groups)) if len(seeds) >= 2 else "n/a"
    claims = []
    for key, outer, label in (("4a", 0, "150k"), ("4b", 3, "1M")):
        test = variance_test(groups, outer=(outer,), inner=(1, 2), rng=rng, n=resamples) \
            if len(seeds) >= 2 else NAN_TEST
        claims.append(Claim(
            key, f"spread across seeds is larger for {label} than for 300k and 700k",
            "std(300k), std(700k) < std(150k), std(1M) before convergence",
            f"Levene contrast: per seed, the mean absolute deviation of the {label} run from its "
            f"configuration's mean curve minus the mean of the 300k and 700k runs', over the "
            f"first {VARIANCE_BLOCKS} blocks (40%, the paper's 0–200 of 500); mean over seeds",
            test, +1, True, note=f"{len(seeds)} seeds; std across seeds: {spreads}"))
    return claims


def _baseline_claims(ta: TaskAnalysis, configurations, rng: np.random.Generator,  # type: ignore[no-untyped-def]
                     resamples: int, expert_of: Callable[[int], int]) -> list[Claim]:
    boot = _named(ta, configurations, "bootstrap")
    copy = _named(ta, configurations, "copy_expert")
    transfer = _transfer(ta, configurations)
    claims = []
    if boot and copy:
        seeds = ta.common_seeds([boot, copy])
        a_copy, a_boot = _auc_rows(ta, [copy, boot], seeds)
        test = mean_difference(a_copy, a_boot, rng, resamples)
        size = ""
        if ta.random_return is not None:
            above = [a_copy - ta.random_return, a_boot - ta.random_return]
            ratio = paired_bootstrap(above, lambda x, y: float(x.mean() / y.mean())
                                     if y.mean() > 0 else float("nan"), rng, resamples)
            size = f"AUC above the random policy's, copy / bootstrap: {interval_text(ratio, 'ratio')}"
        claims.append(Claim("5", "copy expert learns faster than bootstrap",
                            "copy expert above bootstrap", "paired difference of the area under "
                            "the training-return curve", test, +1, True, size=size,
                            note=f"{len(seeds)} seeds; {_wins(a_copy, a_boot)}"))
    if copy and transfer:
        names = [c.name for c in transfer]
        for key, what, label in (("6a", "returns", "training return"),
                                 ("6b", "greedy", "greedy success")):
            unit = "points" if what == "greedy" else "return"
            text = f"ε_T-greedy, averaged over periods, beats copy expert ({label})"
            wording = "\"still faster than the baselines\""
            every = ta.common_seeds([copy, *names])
            rows = _auc_rows(ta, [copy, *names], every, what)
            finite = np.all([np.isfinite(r) for r in rows], axis=0) if every else np.zeros(0)
            seeds = tuple(s for s, ok in zip(every, finite) if ok)
            if not seeds:
                claims.append(Claim(key, text, wording, "n/a", NAN_TEST, +1, True, unit=unit,
                                    note="no evaluation points" if every else "no seeds"))
                continue
            rows = [r[finite.astype(bool)] for r in rows]
            dropped = (f"; {len(every) - len(seeds)} seed(s) without evaluation points left out"
                       if len(seeds) < len(every) else "")
            mean_transfer = np.mean(rows[1:], axis=0)
            test = group_difference(np.array(rows[1:]), rows[0], rng, resamples)
            measure = (f"paired difference of the area under the {label} curve, transfer "
                       f"averaged over its periods, minus copy expert")
            per_expert = _per_expert(seeds, expert_of,
                                     lambda g: float((mean_transfer[g] - rows[0][g]).mean()), unit)
            claims.append(Claim(key, text, wording, measure, test, +1, True, unit=unit,
                                note=f"{len(seeds)} seeds; {_wins(mean_transfer, rows[0])}"
                                     f"{dropped}{per_expert}"))
            for c, row in zip(transfer, rows[1:]):
                t = mean_difference(row, rows[0], rng, resamples)
                literal = (" (the paper's sentence is about the longest period)"
                           if c.paper_transfer_period == max(paper.TRANSFER_PERIODS.values())
                           else "")
                claims.append(Claim(f"{key}·{c.label.split()[-1]}", f"{c.label} against copy "
                                    f"expert ({label}){literal}", "", "paired AUC difference", t,
                                    +1, False, unit=unit, note=_wins(row, rows[0])))
    return claims


def task_claims(ta: TaskAnalysis, configurations, rng: np.random.Generator,  # type: ignore[no-untyped-def]
                resamples: int = 2000,
                expert_of: Callable[[int], int] = lambda seed: 0) -> list[Claim]:
    """Every claim that ``ta``'s configurations allow, with Holm-adjusted verdicts."""
    claims = (_speed_claims(ta, configurations, rng, resamples, expert_of)
              + _ordering_claims(ta, configurations, rng, resamples)
              + _variance_claim(ta, configurations, rng, resamples)
              + _baseline_claims(ta, configurations, rng, resamples, expert_of))
    primary = [c for c in claims if c.primary]
    adjusted = holm([c.test.p for c in primary])
    p_of = {id(c): p for c, p in zip(primary, adjusted)}
    out = []
    for c in claims:
        p = p_of.get(id(c), c.test.p)
        out.append(Claim(**{**c.__dict__, "p_holm": p,
                            "verdict": _direction(c.test, c.expected, p)}))
    return out


def family_size(claims: Sequence[Claim]) -> int:
    return sum(1 for c in claims if c.primary and np.isfinite(c.test.p))


def ordering_verdict(claims: Sequence[Claim], keys: Sequence[str] = ("3a", "3b", "3c")) -> str:
    """A compound claim as a whole (claim 3: 3a-3c; claim 4: 4a, 4b): reproduced if all its
    parts are, reversed if any is, else inconclusive."""
    parts = [c.verdict for c in claims if c.key in keys]
    if not parts:
        return "not computable"
    if all(v == "direction reproduced" for v in parts):
        return "direction reproduced"
    return "direction reversed" if "direction reversed" in parts else "inconclusive"
