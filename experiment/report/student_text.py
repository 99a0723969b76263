"""The student's outcomes as markdown (``experiment/analysis/student.py`` computes them): the
report's five-line answer, its primary tables and the rule's error rates."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from experiment.analysis.claims import ALPHA, interval_text
from experiment.runs.evaluate import wilson_interval
from experiment.analysis.paired import PairedTest, mean_difference, paired_bootstrap, sign_flip_floor
from experiment.analysis.student import (
    FELL, FLAT, PAST_TEACHER, REACHED, Comparison, StudentOutcomes, paired_outcome,
    flat_verdict, named, power, spreads,
)
from experiment.report.tables import _p, table


def _mean(values: np.ndarray, rng: np.random.Generator, resamples: int) -> str:
    i = paired_bootstrap([values], lambda v: float(np.mean(v)), rng, resamples)
    if not np.isfinite(i.estimate):
        return "n/a"
    return (f"{100 * i.estimate:.1f}% [{100 * i.low:.1f}, {100 * i.high:.1f}]"
            if np.isfinite(i.low) else f"{100 * i.estimate:.1f}%")


def _rate(k: int, n: int) -> str:
    low, high = wilson_interval(k, n)
    return f"{k}/{n} [{100 * low:.0f}, {100 * high:.0f}%]" if n else "n/a"


def _verdict(c: Comparison) -> str:
    return f"**{c.verdict}** ({interval_text(c.test.interval, 'points')}, Holm p {_p(c.p_holm)})"


def arm_rows(o: StudentOutcomes, rng: np.random.Generator, resamples: int,
             changes: dict[str, PairedTest] | None = None) -> list[list[str]]:
    """The table's rows; each arm's last-20% change test goes into ``changes`` (by arm name) so
    the answer states the same verdict as the table, from the same draws."""
    rows = []
    for name, a in o.arms.items():
        twin = o.twins.get(name)
        learning = paired_outcome(a, twin, "after", rng, resamples) if twin is not None else None
        change = mean_difference(a.change, np.zeros_like(a.change), rng, resamples)
        if changes is not None:
            changes[name] = change
        gain = a.final - a.teacher
        finite = np.isfinite(gain)
        past = (f"{np.median(a.past_teacher):,.0f} ({int(a.past_censored.sum())}/{len(a.seeds)} "
                "never)")
        rows.append([a.label, str(len(a.seeds)), _mean(a.final, rng, resamples),
                     _mean(a.after, rng, resamples),
                     _mean(a.teacher[finite], rng, resamples) if finite.any() else "n/a",
                     interval_text(mean_difference(a.final[finite], a.teacher[finite], rng,
                                                   resamples).interval, "points")
                     if finite.any() else "n/a",
                     _mean(twin.final, rng, resamples) if twin is not None else "—",
                     interval_text(learning.interval, "points") if learning else "—",
                     _rate(int(a.collapsed.sum()), len(a.seeds)), past,
                     f"{interval_text(change.interval, 'points')}: {flat_verdict(change)}"])
    return rows


def outcomes_markdown(o: StudentOutcomes, rng: np.random.Generator, resamples: int,
                      sims: int = 300, changes: dict[str, PairedTest] | None = None
                      ) -> list[str]:
    header = ["arm", "seeds", "final greedy success", "after the window", "teacher",
              "final − teacher", "frozen twin, final", "learning: after − twin's",
              f"collapses (≥{REACHED:.0%} then ≤{FELL:.0%})",
              f"frames to teacher + {100 * PAST_TEACHER:.0f} pts (median)",
              "last 20%: change"]
    lines = [f"### The student alone: {o.task}", "",
             f"Greedy success of the student's own network at the evaluator's points (the expert "
             f"never acts there). *After the window*: the {o.after_blocks} blocks that end after "
             f"the longest transfer window ({o.window:,} frames). Means over seeds with 95% "
             f"intervals; differences in percentage points.", "",
             table(header, arm_rows(o, rng, resamples, changes)), ""]
    for family, title in (("primary", "Primary: ε_T-greedy against copy expert and matched "
                                      "copy expert (Holm within the family)"),
                          ("learning", "Learning: each arm against its frozen twin (Holm within "
                                       "the family)")):
        cs = named(o, family)
        if cs:
            lines += [f"**{title}**", "", table(
                ["#", "comparison", "estimate [95% CI]", "p (raw / Holm)", "verdict"],
                [[c.key, c.what, interval_text(c.test.interval, "points"),
                  f"{_p(c.test.p)} / {_p(c.p_holm)}", f"**{c.verdict}**"] for c in cs]), ""]
    cs = named(o, "secondary")
    if cs:
        lines += ["Secondary (unadjusted; decide nothing): twin-subtracted comparisons (the "
                  "training return includes the expert's actions, so it is read here net of each "
                  "arm's twin) and the time past the teacher (negative: sooner).", "",
                  table(["#", "comparison", "estimate [95% CI]", "p (unadjusted)"],
                        [[c.key, c.what, interval_text(
                            c.test.interval, "points" if c.unit == "points" else "return"),
                          _p(c.test.p)] for c in cs]), ""]
    lines += [_rule_text(o, rng, sims), ""]
    return lines


def spread_markdown(o: StudentOutcomes, curves: dict, twins: dict) -> list[str]:  # type: ignore[type-arg]
    first_after = 50 - o.after_blocks
    def cells(c) -> list[str]:  # type: ignore[no-untyped-def]
        return [f"{v:.0f}" if np.isfinite(v) else "n/a" for v in spreads(c, first_after).values()]

    rows = [[o.arms[n].label, *cells(c)] for n, c in curves.items() if n in o.arms]
    rows += [[f"{o.twins[n].label} twin", *cells(c)] for n, c in twins.items() if n in o.twins]
    return ["Between-seed spread of the training return (SD over seeds of each run's mean), "
            "over the paper's first 40%, the whole run and after the window:", "",
            table(["arm", "first 40%", "whole run", "after the window"], rows), ""]


def _rule_text(o: StudentOutcomes, rng: np.random.Generator, sims: int) -> str:
    family = max(len(named(o, "primary")), 1)
    seeds = max((c.test.seeds for c in o.comparisons), default=0)
    if seeds < 2:
        return "_The rule's error rates: not computable (fewer than two paired seeds)._"
    floor = sign_flip_floor(seeds)
    p_half, p_one = (power(seeds, family, e, rng, sims) for e in (0.5, 1.0))
    return (f"_The rule's error rates:_ under no difference the sign-flip test is exact, so the "
            f"chance of any false call in a family is at most {ALPHA:.0%} (Holm). At {seeds} "
            f"seeds its smallest p is {floor:.2g} (Holm's strictest bound over the "
            f"{family} primary tests: {ALPHA / family:.2g}), and it calls a true shift of half "
            f"a standard deviation of the per-seed differences with probability {p_half:.0%}, "
            f"of one standard deviation {p_one:.0%} (simulated, {sims} draws, normal "
            f"differences, Bonferroni). An *undecided* row is not evidence of no difference.")


def answer_lines(o: StudentOutcomes, changes: Mapping[str, PairedTest]) -> list[str]:
    """The report's opening answer (five lines a reader can check against the tables).

    ``changes``: each arm's last-20% change test as the table computed it (``arm_rows``), so the
    plateau line and the table's last column are one verdict, not two computations."""
    arms = o.arms
    primary = named(o, "primary")
    lines = []
    for matched, title in ((False, "copy expert"),
                           (True, "copy expert with its random-action rate matched to "
                                  "ε_T-greedy's")):
        cs = [c for c in primary if c.matched == matched]
        if cs:
            lines.append(f"{len(lines) + 1}. **ε_T-greedy's student against {title}** "
                         f"({o.task}, {cs[0].test.seeds} seeds): " + "; ".join(
                             f"{arms[c.arm].label} {c.outcome}: {_verdict(c)}" for c in cs) + ".")
    learning = named(o, "learning")
    if learning:
        lines.append(f"{len(lines) + 1}. **What learning adds over the frozen twin** (after the "
                     "window): " + "; ".join(f"{arms[c.arm].label}: {_verdict(c)}"
                                             for c in learning) + ".")
    lines.append(f"{len(lines) + 1}. **Collapse rate** (≥{REACHED:.0%} then ≤{FELL:.0%}): "
                 + ", ".join(f"{a.label} {int(a.collapsed.sum())}/{len(a.seeds)}"
                             for a in arms.values()) + ".")
    lines.append(f"{len(lines) + 1}. **Plateau** (last 20%, flat if the change's interval is "
                 f"within ±{100 * FLAT:.0f} points): " + ", ".join(
                     f"{a.label} {flat_verdict(changes[name])}" for name, a in arms.items()) + ".")
    return lines


__all__: Sequence[str] = ("outcomes_markdown", "answer_lines", "spread_markdown")
