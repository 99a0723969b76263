"""An ablation read across two kept results: each variant arm against the base arm it changes,
seed by seed (issue 26, item 4: the replay share of a run).

Both sides are result directories as ``report`` writes them (``experiment.json`` and
``metrics.json``), so the comparison is made from what ``results/`` keeps, without the runs. The
pairing is sound only when a seed means the same thing on both sides: the same task, budget and
transfer window, the same seed → expert map and the same expert weights for every paired seed.
:func:`load_pairs` checks each of these and refuses, naming the first that differs.

Outcomes are the student's (``experiment/analysis/student.py``): greedy success over the last 10%
(*final*) and after the longest transfer window (*after*), per seed. The family is every
pair × {final, after}: sign-flip tests of the paired per-seed differences (variant − base), Holm
within the family, the verdict rule of the report. Collapses (with Wilson intervals) and the
flatness of the last 20% are read on each side and decide nothing.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from experiment.analysis.paired import PairedTest, holm, mean_difference
from experiment.analysis.student import Comparison

OUTCOMES = ("final", "after")


class AblationRefused(Exception):
    """The two results cannot be paired seed by seed (the message says why)."""


@dataclass(frozen=True)
class Side:
    """One arm of one result: its per-seed student outcomes (in a Pair: the paired seeds')."""

    result: str  # the result directory's name
    name: str  # the configuration
    label: str
    seeds: tuple[int, ...]
    final: np.ndarray
    after: np.ndarray
    collapsed: np.ndarray
    change: np.ndarray  # last 10% − the 10% before it

    def numbered(self) -> set[int]:
        """The seeds whose final and after are numbers."""
        ok = np.isfinite(self.final) & np.isfinite(self.after)
        return {s for s, good in zip(self.seeds, ok) if good}

    def on(self, seeds: Sequence[int]) -> Side:
        """This side on ``seeds`` only, in their order."""
        where = [self.seeds.index(s) for s in seeds]
        return replace(self, seeds=tuple(seeds), final=self.final[where],
                       after=self.after[where], collapsed=self.collapsed[where],
                       change=self.change[where])


@dataclass(frozen=True)
class Pair:
    base: Side
    variant: Side
    dropped: tuple[int, ...] = ()  # seeds of either side left out: not on both, or not finite


@dataclass(frozen=True)
class Ablation:
    task: str
    base_dir: Path
    variant_dir: Path
    budget: int
    window: int
    pairs: tuple[Pair, ...]
    comparisons: tuple[Comparison, ...]  # family "ablation", Holm-adjusted; final and after of
    # pairs[0], then of pairs[1], ...
    changes: tuple[tuple[PairedTest, PairedTest], ...]  # per pair: (base's, variant's)

    def of(self, i: int) -> tuple[Comparison, ...]:
        """The comparisons of pair ``i``."""
        return self.comparisons[len(OUTCOMES) * i:len(OUTCOMES) * (i + 1)]


def _read(directory: Path, name: str) -> dict:  # type: ignore[type-arg]
    path = Path(directory) / name
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError:
        raise AblationRefused(f"{path} does not exist: is {directory} a result directory "
                              "(written by `python launch.py report`)?") from None
    except ValueError as exc:
        raise AblationRefused(f"{path} is not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise AblationRefused(f"{path} is not a JSON object")
    return value


def _experts(spec: dict, seeds: Sequence[int]) -> dict[int, str]:  # type: ignore[type-arg]
    """seed -> the weights digest of the expert that taught it."""
    experts = spec.get("experts") or []
    if not experts:
        raise AblationRefused("experiment.json names no experts")
    digests = [(e.get("eval") or {}).get("weights_sha256") for e in experts]
    if spec.get("expert_of_seed", "seed % n") not in ("seed % n", f"seed % {len(experts)}"):
        raise AblationRefused(f"unknown seed → expert map {spec.get('expert_of_seed')!r}")
    return {s: digests[s % len(experts)] for s in seeds}


def _side(result: Path, student: dict, name: str) -> Side:  # type: ignore[type-arg]
    """Arm ``name`` of a result's student outcomes, every seed it has."""
    arms = student.get("arms", {})
    if name not in arms:
        raise AblationRefused(f"{result} has no arm {name!r} (it has: {', '.join(arms)})")
    arm = arms[name]
    try:
        def at(key: str) -> np.ndarray:
            return np.asarray([np.nan if v is None else v for v in arm[key]], dtype=float)

        return Side(Path(result).name, name, arm.get("label", name),
                    tuple(int(s) for s in arm["seeds"]), at("final"), at("after"),
                    np.asarray(arm["collapsed"], dtype=bool), at("change_last_20"))
    except KeyError as exc:
        raise AblationRefused(f"{result}/metrics.json: arm {name!r} has no {exc} (a report of "
                              "the third edition or later)") from None
    except (TypeError, ValueError) as exc:
        raise AblationRefused(f"{result}/metrics.json: arm {name!r} is malformed: {exc}") from None


def load_pairs(base_dir: Path, variant_dir: Path, pairs: Sequence[tuple[str, str]],
               task: str | None = None) -> tuple[str, int, int, list[Pair]]:
    """The paired sides of (base arm, variant arm) on ``task`` (default: the base's main task):
    returns (task, budget, window, pairs); :class:`AblationRefused` if a seed would not mean
    the same on both sides."""
    if not pairs:
        raise AblationRefused("no pair given (BASE_ARM=VARIANT_ARM)")
    specs = [_read(d, "experiment.json") for d in (base_dir, variant_dir)]
    metrics = [_read(d, "metrics.json") for d in (base_dir, variant_dir)]
    if task is None:
        task = next((t for t, v in metrics[0].get("tasks", {}).items()
                     if isinstance(v, dict) and v.get("role") == "main"), None)
        if task is None:
            raise AblationRefused(f"{base_dir} has no main task: name one with --task")
    students = []
    for d, m in zip((base_dir, variant_dir), metrics):
        t = m.get("tasks", {}).get(task)
        if not t or "student" not in t:
            raise AblationRefused(f"{d} has no student outcomes on task {task!r} (a report of "
                                  "the third edition or later)")
        students.append(t["student"])
    for key in ("budget_frames", "frame_scale", "backend", "eval_points"):
        a, b = (s.get(key) for s in specs)
        if a != b:
            raise AblationRefused(f"the two results differ in {key}: {a} against {b}")
    levels = [next((t.get("levels") for t in s.get("tasks", []) if t.get("task") == task), None)
              for s in specs]
    for key in ("layout_seed", "episodes", "straight_success_rate", "random_success_rate"):
        a, b = ((lv or {}).get(key) for lv in levels)
        if a != b:  # the task's layouts, or the task itself, differ under the same name
            raise AblationRefused(f"task {task} differs between the two results: its {key} "
                                  f"is {a} against {b}")
    try:
        windows = [int(s["window_frames"]) for s in students]
    except (KeyError, TypeError, ValueError):
        raise AblationRefused("a metrics.json has no window_frames for its student outcomes "
                              "(a report of the third edition or later)") from None
    if windows[0] != windows[1]:
        raise AblationRefused(f"the longest transfer windows differ ({windows[0]:,} against "
                              f"{windows[1]:,} frames): 'after' would not be the same blocks")
    out = []
    for base_arm, variant_arm in pairs:
        base, variant = (_side(d, st, n) for d, st, n in
                         zip((base_dir, variant_dir), students, (base_arm, variant_arm)))
        seeds = sorted(base.numbered() & variant.numbered())
        dropped = tuple(sorted((set(base.seeds) | set(variant.seeds)) - set(seeds)))
        if len(seeds) < 2:
            raise AblationRefused(f"{base_arm} and {variant_arm} share {len(seeds)} seed(s) "
                                  "with numbers on both sides; a paired test needs two")
        experts = [_experts(s, seeds) for s in specs]
        for seed in seeds:
            if experts[0][seed] != experts[1][seed] or experts[0][seed] is None:
                raise AblationRefused(f"seed {seed} learned from different experts (weights "
                                      f"{str(experts[0][seed])[:12]} against "
                                      f"{str(experts[1][seed])[:12]}): the seeds do not pair")
        out.append(Pair(base.on(seeds), variant.on(seeds), dropped))
    return task, int(specs[0]["budget_frames"]), int(windows[0]), out


def ablation(base_dir: Path, variant_dir: Path, pairs: Sequence[tuple[str, str]],
             rng: np.random.Generator, resamples: int = 2000,
             task: str | None = None) -> Ablation:
    """Every variant − base comparison on final and after, Holm within the family."""
    task, budget, window, paired = load_pairs(base_dir, variant_dir, pairs, task)
    tests, changes = [], []
    for p in paired:
        for outcome in OUTCOMES:
            test = mean_difference(getattr(p.variant, outcome), getattr(p.base, outcome), rng,
                                   resamples)
            tests.append(Comparison(f"A{len(tests) + 1}",
                                    f"{p.variant.label} − {p.base.label}: {outcome}", test,
                                    family="ablation", arm=p.variant.name, control=p.base.name,
                                    outcome=outcome))
        changes.append(tuple(mean_difference(s.change, np.zeros_like(s.change), rng, resamples)
                             for s in (p.base, p.variant)))
    adjusted = holm([c.test.p for c in tests])
    comparisons = tuple(replace(c, p_holm=p) for c, p in zip(tests, adjusted))
    return Ablation(task, Path(base_dir), Path(variant_dir), budget, window, tuple(paired),
                    comparisons, tuple(changes))  # type: ignore[arg-type]


__all__: Sequence[str] = ("Ablation", "AblationRefused", "Pair", "Side", "ablation", "load_pairs")
