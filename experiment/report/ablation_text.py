"""An ablation across two kept results as markdown (``experiment/analysis/ablation.py`` computes
it): a lead line per variant, the paired table with Holm-adjusted verdicts, and each side's
collapses and plateau, for ``python launch.py ablation``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from experiment.analysis.ablation import Ablation, ablation
from experiment.analysis.claims import ALPHA, interval_text
from experiment.analysis.paired import sign_flip_floor
from experiment.analysis.student import FELL, FLAT, REACHED, flat_verdict
from experiment.report.student_text import _mean, _rate
from experiment.report.tables import _p, table


def ablation_markdown(a: Ablation, rng: np.random.Generator, resamples: int,
                      command: str = "") -> str:
    family = sum(np.isfinite(c.test.p) for c in a.comparisons)
    base, variant = a.base_dir.name, a.variant_dir.name
    lines = [f"# Ablation: {variant} against {base} ({a.task})", "",
             f"Each arm of `{variant}` against the arm of `{base}` it changes, seed by seed. "
             f"Checked from the two experiment.json before any number: the same task layouts, "
             f"budget ({a.budget:,} frames), frame scale, backend, evaluation points and "
             f"transfer window, and the same expert weights for every paired seed. *After*: the "
             f"blocks that end after the longest transfer window ({a.window:,} frames). Greedy "
             f"success of the student's own network; differences in percentage points, variant "
             f"− base, 95% intervals; sign-flip tests, Holm over the {family} tests." + (
                 f" Made by `{command}`." if command else ""), ""]
    for i, p in enumerate(a.pairs):
        left_out = f"; seeds {', '.join(map(str, p.dropped))} left out (not on both sides with " \
                   "numbers)" if p.dropped else ""
        lines.append(f"- **{p.variant.label}** against **{p.base.label}** "
                     f"({len(p.base.seeds)} seeds{left_out}): " + "; ".join(
                         f"{c.outcome} **{c.verdict}** ({interval_text(c.test.interval, 'points')},"
                         f" Holm p {_p(c.p_holm)})" for c in a.of(i)) + ".")
    lines += ["", table(["#", "comparison", "estimate [95% CI]", "p (raw / Holm)", "verdict"],
                        [[c.key, c.what, interval_text(c.test.interval, "points"),
                          f"{_p(c.test.p)} / {_p(c.p_holm)}", f"**{c.verdict}**"]
                         for c in a.comparisons]), ""]
    rows = []
    for p, pair_changes in zip(a.pairs, a.changes):
        for side, change in zip((p.base, p.variant), pair_changes):
            rows.append([f"{side.label} (`{side.result}`)", str(len(side.seeds)),
                         _mean(side.final, rng, resamples), _mean(side.after, rng, resamples),
                         _rate(int(side.collapsed.sum()), len(side.seeds)),
                         f"{interval_text(change.interval, 'points')}: {flat_verdict(change)}"])
    seeds = sorted({len(p.base.seeds) for p in a.pairs})
    floors = ", ".join(f"{sign_flip_floor(n):.2g} at {n} seeds" for n in seeds)
    lines += ["Each side (unadjusted; decides nothing):", "",
              table(["arm", "seeds", "final greedy success", "after the window",
                     f"collapses (≥{REACHED:.0%} then ≤{FELL:.0%})",
                     f"last 20%: change (flat within ±{100 * FLAT:.0f} pts)"], rows), "",
              f"_The rule:_ the exact sign-flip test's smallest p is {floors}, and Holm's "
              f"strictest threshold over the {family} tests is {ALPHA / max(family, 1):.2g}; "
              f"under no difference the chance of any false call is at most {ALPHA:.0%}. An "
              f"*undecided* row is not evidence of no difference.", ""]
    return "\n".join(lines)


def write_ablation(base_dir: Path, variant_dir: Path, pairs: Sequence[tuple[str, str]],
                   out: Path, *, task: str | None = None, resamples: int = 2000, seed: int = 0,
                   command: str = "") -> Path:
    """Compare, write ``out`` (markdown) and return it."""
    rng = np.random.default_rng(seed)
    a = ablation(base_dir, variant_dir, pairs, rng, resamples, task)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(ablation_markdown(a, rng, resamples, command))
    return out


__all__: Sequence[str] = ("ablation_markdown", "write_ablation")
