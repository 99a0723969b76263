"""The student alone: the report's primary outcomes (issue 26), fixed before the numbers.

Under ε_T-greedy the training return is the return of the *acting* policy, which includes the
expert's actions; a copy expert starts as the expert. So the outcomes here are read on the
student's own network, from the evaluator's greedy points (the expert never acts there), and
against two controls run beside every arm: its frozen twin (the same schedule, seeds and layouts,
the student never updated: *learning = arm − twin*) and copy expert with its random-action rate
matched to ε_T-greedy's ε(1 − p(t)) (kind ``copy_matched``: the exploration confound).

Per run (G the greedy success at the 50 blocks' ends, ``experiment/analysis/measures.py``)
    * **final**: the mean of G over the last 10% of the run;
    * **after**: the mean of G over the blocks that end after the longest transfer window
      (the longest T_tran of the task's configurations), the area once no expert acts anywhere;
    * **gain over the teacher**: final − the teaching expert's own greedy success on the task
      (held-out layouts, experiment.json);
    * **collapse**: G reached ≥ 50% at an evaluation point and fell to ≤ 10% at a later one;
    * **time past the teacher**: the first evaluation frame where the student's greedy success
      is at least the teacher's + 10 points (censored at the budget: never).

Families (per task; sign-flip tests of paired per-seed differences, Holm within the family)
    * **primary**: each ε_T-greedy arm against copy expert and against matched copy expert, on
      final and on after;
    * **learning**: each arm's after against its frozen twin's.
Everything else (gains over the teacher, twin-subtracted comparisons, collapse rates with Wilson
intervals, flatness, spread, the training return with and without the twin) is reported beside
them unadjusted and decides nothing. Under no difference the sign-flip test is exact, so each
family's chance of any false positive is at most 5%; :func:`power` simulates what it can find.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from experiment.analysis.measures import (
    BLOCKS, FINAL_BLOCKS, VARIANCE_BLOCKS, Curves, TaskAnalysis, auc,
)
from experiment.analysis.claims import ALPHA, interval_text
from experiment.analysis.load import Experiment
from experiment.analysis.paired import NAN_TEST, PairedTest, holm, mean_difference, sign_flip_p
from experiment.design.spec import SCHEDULED

REACHED, FELL = 0.5, 0.1  # a collapse: greedy success >= REACHED, then <= FELL later
PAST_TEACHER = 0.10  # time past the teacher: greedy success >= the teacher's + this
FLAT = 0.05  # the last 20% is flat if its change's 95% interval lies within ±5 points
CONTROLS = ("copy_expert", "copy_matched")  # the kinds an ε_T-greedy arm is compared with


@dataclass(frozen=True)
class Comparison:
    key: str
    what: str
    test: PairedTest
    p_holm: float = float("nan")
    family: str = "primary"
    arm: str = ""  # the configuration on the left of the difference
    control: str = ""  # the one on the right ("" for a twin)
    outcome: str = ""  # "final", "after" or "return_auc"
    matched: bool = False  # the control is copy expert with ε matched (kind copy_matched)
    unit: str = "points"  # how the estimate reads: "points", "return" or "frames"

    @property
    def verdict(self) -> str:
        if not np.isfinite(self.p_holm) or self.p_holm >= ALPHA:
            return f"undecided at {self.test.seeds} seeds"
        return "higher" if self.test.estimate > 0 else "lower"


@dataclass(frozen=True)
class ArmOutcomes:
    name: str
    label: str
    seeds: tuple[int, ...]
    final: np.ndarray  # (S,) greedy success, last 10%
    after: np.ndarray  # (S,) greedy success after the longest transfer window
    teacher: np.ndarray  # (S,) the teaching expert's greedy success on the task (NaN: unknown)
    collapsed: np.ndarray  # (S,) bool
    past_teacher: np.ndarray  # (S,) frames (the budget if never)
    past_censored: np.ndarray  # (S,) bool
    change: np.ndarray  # (S,) greedy success, last 10% − the 10% before it
    return_auc: np.ndarray  # (S,) training return, mean over the run (includes the expert)


@dataclass(frozen=True)
class StudentOutcomes:
    task: str
    window: int  # [frames] the longest transfer window; "after" starts at the block past it
    after_blocks: int
    arms: Mapping[str, ArmOutcomes]
    twins: Mapping[str, ArmOutcomes]  # by the arm they are the twin of
    comparisons: tuple[Comparison, ...]


def _window(exp: Experiment, ta: TaskAnalysis) -> int:
    periods = [exp.configurations[n].transfer_period or 0 for n in ta.curves
               if exp.configurations[n].kind in SCHEDULED]
    return int(max(periods, default=0))


def _collapsed(points: np.ndarray) -> bool:
    reached = np.flatnonzero(np.asarray(points) >= REACHED)
    return bool(reached.size and (np.asarray(points)[reached[0] + 1:] <= FELL).any())


def _arm(exp: Experiment, ta: TaskAnalysis, name: str, c: Curves, first_after: int) -> ArmOutcomes:
    runs = ta.task.runs[c.name]  # a twin's own runs (``name`` is the arm it is the twin of)
    teacher = []
    for seed in c.seeds:
        entry = exp.experts[exp.expert_of(seed)] if exp.experts else {}
        found = ((entry.get("eval") or {}).get(ta.task.task) or {}).get("success_rate")
        teacher.append(np.nan if found is None else float(found))
    teacher_a = np.array(teacher, dtype=float)
    past, censored = [], []
    for seed, level in zip(c.seeds, teacher_a):
        run = runs[seed]
        hit = np.flatnonzero(run.eval_success >= level + PAST_TEACHER - 1e-12) \
            if np.isfinite(level) else np.zeros(0, dtype=int)
        past.append(float(run.eval_frames[hit[0]]) if hit.size else float(ta.budget))
        censored.append(not hit.size)
    greedy = c.greedy
    last = auc(greedy[:, -FINAL_BLOCKS:])
    return ArmOutcomes(
        name, exp.configurations[c.name].label, c.seeds, last, auc(greedy[:, first_after:]),
        teacher_a, np.array([_collapsed(runs[s].eval_success) for s in c.seeds], dtype=bool),
        np.array(past), np.array(censored, dtype=bool),
        last - auc(greedy[:, -2 * FINAL_BLOCKS:-FINAL_BLOCKS]), auc(c.returns))


def paired_outcome(a: ArmOutcomes, b: ArmOutcomes, field: str, rng: np.random.Generator,
            resamples: int, minus: tuple[ArmOutcomes, ArmOutcomes] | None = None) -> PairedTest:
    seeds = sorted(set(a.seeds) & set(b.seeds) & (set(minus[0].seeds) & set(minus[1].seeds)
                                                  if minus else set(a.seeds)))
    if not seeds:
        return NAN_TEST

    def at(o: ArmOutcomes) -> np.ndarray:
        return getattr(o, field)[[o.seeds.index(s) for s in seeds]]

    x, y = at(a), at(b)
    if minus:
        x, y = x - at(minus[0]), y - at(minus[1])
    return mean_difference(x, y, rng, resamples)


def student_outcomes(exp: Experiment, ta: TaskAnalysis, rng: np.random.Generator,
                     resamples: int) -> StudentOutcomes:
    window = _window(exp, ta)
    ends = ta.budget * np.arange(1, BLOCKS + 1) / BLOCKS
    first_after = int(np.searchsorted(ends, window, side="right"))
    first_after = min(first_after, BLOCKS - FINAL_BLOCKS)  # never less than the final 10%
    arms = {n: _arm(exp, ta, n, c, first_after) for n, c in ta.curves.items()}
    twins = {n: _arm(exp, ta, n, c, first_after) for n, c in ta.twins.items()}
    kinds = {n: exp.configurations[n].kind for n in arms}
    transfer = [n for n in arms if kinds[n] == "transfer"]
    controls = [n for n in arms if kinds[n] in CONTROLS]
    primary = [Comparison(f"P{i + 1}", f"{arms[t].label} − {arms[c].label}: {field}",
                          paired_outcome(arms[t], arms[c], field, rng, resamples), arm=t, control=c,
                          outcome=field, matched=kinds[c] == "copy_matched")
               for i, (t, c, field) in enumerate((t, c, f) for t in transfer for c in controls
                                                 for f in ("final", "after"))]
    learning = [Comparison(f"L{i + 1}", f"{arms[n].label} − its frozen twin: after",
                           paired_outcome(arms[n], twins[n], "after", rng, resamples), family="learning",
                           arm=n, outcome="after")
                for i, n in enumerate(n for n in arms if n in twins)]
    secondary = [Comparison(f"S{i + 1}", f"({arms[t].label} − twin) − ({arms[c].label} − "
                            f"twin): after", paired_outcome(arms[t], arms[c], "after", rng, resamples,
                                                     (twins[t], twins[c])), family="secondary")
                 for i, (t, c) in enumerate((t, c) for t in transfer for c in controls
                                            if t in twins and c in twins)]
    secondary += [Comparison(f"R{i + 1}", f"({arms[t].label} − twin) − ({arms[c].label} − "
                             f"twin): training-return AUC", paired_outcome(
                                 arms[t], arms[c], "return_auc", rng, resamples,
                                 (twins[t], twins[c])), family="secondary", unit="return")
                  for i, (t, c) in enumerate((t, c) for t in transfer for c in controls
                                             if t in twins and c in twins)]
    secondary += [Comparison(f"T{i + 1}", f"{arms[t].label} − {arms[c].label}: frames to the "
                             f"teacher + {100 * PAST_TEACHER:.0f} points (censored runs count "
                             "the budget: a bound)", paired_outcome(arms[t], arms[c], "past_teacher",
                                                             rng, resamples),
                             family="secondary", arm=t, control=c, unit="frames")
                  for i, (t, c) in enumerate((t, c) for t in transfer for c in controls)]
    out: list[Comparison] = []
    for family in (primary, learning):
        adjusted = holm([c.test.p for c in family])
        out += [replace(c, p_holm=p) for c, p in zip(family, adjusted)]
    return StudentOutcomes(ta.task.task, window, BLOCKS - first_after, arms, twins,
                           tuple(out + secondary))


def power(seeds: int, family: int, effect: float, rng: np.random.Generator,
          sims: int = 300) -> float:
    """The chance that the rule (sign-flip test, Holm over ``family``; conservatively
    Bonferroni) calls a paired shift of ``effect`` standard deviations of the per-seed
    differences, normal differences, at ``seeds`` seeds."""
    if seeds < 2:
        return float("nan")
    hits = sum(sign_flip_p(rng.normal(effect, 1.0, seeds), rng) < ALPHA / max(family, 1)
               for _ in range(sims))
    return hits / sims


def spread(values: np.ndarray) -> float:
    """The standard deviation over seeds of per-seed values (NaN with fewer than two)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.std(ddof=1)) if v.size > 1 else float("nan")


def spreads(c: Curves, first_after: int) -> dict[str, float]:
    """Between-seed SD of each run's mean training return: over the first 40% (the paper's
    "before convergence"), the whole run, and after the longest transfer window."""
    return {"first_40": spread(auc(c.returns[:, :VARIANCE_BLOCKS])),
            "whole": spread(auc(c.returns)), "after": spread(auc(c.returns[:, first_after:]))}


def flat_verdict(test: PairedTest) -> str:
    """Whether the last 20% is flat: the change (last 10% − the 10% before) within ±FLAT."""
    i = test.interval
    if not (np.isfinite(i.low) and np.isfinite(i.high)):
        return "n/a"
    if -FLAT <= i.low and i.high <= FLAT:
        return "flat"
    if i.low > 0:
        return "still rising"
    if i.high < 0:
        return "falling"
    return "not shown flat"


def as_json(o: StudentOutcomes) -> dict[str, object]:
    def arm(a: ArmOutcomes) -> dict[str, object]:
        return {"label": a.label, "seeds": list(a.seeds), "final": a.final.tolist(),
                "after": a.after.tolist(), "teacher": [None if not np.isfinite(t) else t
                                                       for t in a.teacher.tolist()],
                "collapsed": a.collapsed.tolist(), "past_teacher_frames": a.past_teacher.tolist(),
                "past_teacher_censored": a.past_censored.tolist(), "change_last_20": a.change.tolist(),
                "return_auc": a.return_auc.tolist()}

    return {"window_frames": o.window, "after_blocks": o.after_blocks,
            "arms": {n: arm(a) for n, a in o.arms.items()},
            "twins": {n: arm(a) for n, a in o.twins.items()},
            "comparisons": [{"key": c.key, "what": c.what, "family": c.family,
                             "estimate": c.test.interval.as_dict(),
                             "p": c.test.p if np.isfinite(c.test.p) else None,
                             "p_holm": c.p_holm if np.isfinite(c.p_holm) else None,
                             "seeds": c.test.seeds, "method": c.test.method,
                             "verdict": c.verdict if c.family != "secondary" else "unadjusted"}
                            for c in o.comparisons]}


def interval_points(test: PairedTest) -> str:
    return interval_text(test.interval, "points")


def named(o: StudentOutcomes, family: str) -> Sequence[Comparison]:
    return [c for c in o.comparisons if c.family == family]
