"""The experiment's report, third edition: figures, metrics.json and REPORT.md.

Pipeline: ``experiment.analysis.load`` (one way of reading runs) → ``experiment.analysis.measures``
(curves at the paper's proportions, measures) → ``experiment.analysis.paired`` (paired tests) →
``experiment.analysis.claims`` (the paper's claims, Holm-adjusted verdicts, sizes as bounds where
censored) → ``experiment.analysis.simulate`` (the rules' error rates at the seed counts used), and
``experiment.analysis.student`` (the student alone, against frozen twins and matched exploration:
the third edition's primary outcomes, which the report puts first) → this module, which only writes.
The rules are printed before any number. The outputs go into EXP_DIR, which is otherwise only read.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from experiment.design import paper
from experiment.report import figures
from experiment.analysis.measures import (
    BLOCKS, THRESHOLDS, VARIANCE_BLOCKS, TaskAnalysis, analyse_task, auc, final,
)
from experiment.analysis.claims import Claim, family_size, ordering_verdict, task_claims
from experiment.analysis.load import Experiment, load_experiment
from experiment.analysis.paired import PairedTest, paired_bootstrap
from experiment.analysis.simulate import error_rates
from experiment.analysis.student import StudentOutcomes, as_json as student_json, student_outcomes
from experiment.report.student_text import answer_lines, outcomes_markdown, spread_markdown
from experiment.report.tables import (
    claim_value, claims_table, decidable_text, experts_text, pct, rules_text, summary_table,
    table,
)
from protocol.provenance import summary_line

FIGURES = ("fig6_mean_reward", "fig7_seeds", "fig8_std")


def figure_names(task: str, role: str) -> list[str]:
    suffix = "" if role == "main" else f"_{task}"
    return [f"{name}{suffix}.png" for name in FIGURES]


def _series(exp: Experiment, ta: TaskAnalysis) -> list[figures.Series]:
    out = []
    for i, (name, c) in enumerate(ta.curves.items()):
        conf = exp.configurations[name]
        out.append(figures.Series(name, conf.label, figures.colour_for(
            conf.kind, conf.paper_transfer_period, i), conf.kind, c.seeds, c.raw, c.smoothed,
            c.returns, c.greedy))
    return out


def draw(exp: Experiment, ta: TaskAnalysis, rng: np.random.Generator) -> list[str]:
    names = figure_names(ta.task.task, ta.task.role)
    series = _series(exp, ta)
    figures.fig6(series, exp.budget, ta.task.task, exp.exp_dir / names[0], rng,
                 ta.random_return)
    figures.fig7([s for s in series if s.kind == "transfer"],
                 [s for s in series if s.kind != "transfer"], exp.budget, ta.task.task,
                 exp.exp_dir / names[1])
    figures.fig8(series, exp.budget, ta.task.task, exp.exp_dir / names[2], VARIANCE_BLOCKS)
    return names


# ------------------------------------------------------------------------------ summaries
def summary(exp: Experiment, ta: TaskAnalysis, rng: np.random.Generator,
            resamples: int) -> list[dict]:  # type: ignore[type-arg]
    """Per configuration: AUCs and finals with 95% intervals over seeds, threshold times."""
    rows = []
    for name, c in ta.curves.items():
        def ci(values: np.ndarray) -> dict[str, float | None]:
            return paired_bootstrap([values], lambda v: float(np.mean(v)), rng,
                                    resamples).as_dict()

        row: dict[str, object] = {
            "configuration": name, "label": exp.configurations[name].label,
            "seeds": list(c.seeds),
            "auc_return": ci(auc(c.returns)), "final_return": ci(final(c.returns)),
            "final_training_success": ci(final(c.success)),
        }
        if np.isfinite(c.greedy).any():
            row["auc_greedy_success"] = ci(auc(c.greedy))
            row["final_greedy_success"] = ci(final(c.greedy))
            by_expert: dict[int, list[float]] = {}
            for seed, value in zip(c.seeds, final(c.greedy)):
                by_expert.setdefault(exp.expert_of(seed), []).append(float(value))
            row["final_greedy_success_by_expert"] = {
                str(k): float(np.mean(v)) for k, v in sorted(by_expert.items())}
        if name in ta.times:
            row["times"] = {
                f"{t.threshold:g}": {"level": t.level, "frames": t.frames.tolist(),
                                     "censored": int(t.censored.sum()),
                                     "floor": int(t.floor.sum()),
                                     "median_frames": float(np.median(t.frames))}
                for t in ta.times[name].values()}
        rows.append(row)
    return rows


def _claim_json(c: Claim) -> dict[str, object]:
    return {"key": c.key, "claim": c.claim, "paper": c.paper, "measure": c.measure,
            "estimate": c.test.interval.as_dict(), "p": c.test.p if np.isfinite(c.test.p)
            else None, "p_holm": c.p_holm if np.isfinite(c.p_holm) else None,
            "seeds": c.test.seeds, "method": c.test.method, "primary": c.primary,
            "bound": c.bound, "size": c.size, "note": c.note, "verdict": c.verdict}


def headline(ta: TaskAnalysis, claims: Sequence[Claim]) -> str:
    primary = {c.key: c for c in claims if c.primary}
    parts = []
    for key, text in (("1", "faster than bootstrap to 25% competence"),
                      ("2", "faster than bootstrap to 75% competence"),
                      ("5", "copy expert above bootstrap"),
                      ("6a", "ε_T-greedy above copy expert (training return)"),
                      ("6b", "ε_T-greedy above copy expert (greedy success)")):
        if key in primary and np.isfinite(primary[key].test.estimate):
            c = primary[key]
            parts.append(f"{text}: {c.verdict} ({claim_value(c)})")
    if "3a" in primary:
        parts.append(f"ordering of periods: {ordering_verdict(claims)}")
    if "4a" in primary:
        parts.append(f"variance ordering (150k and 1M above 300k-700k): "
                     f"{ordering_verdict(claims, ('4a', '4b'))}")
    return f"**{ta.task.task} task** — " + "; ".join(parts) + "." if parts else \
        f"**{ta.task.task} task** — nothing could be compared."


def report_markdown(exp: Experiment, analyses: Sequence[TaskAnalysis],
                    claims: Mapping[str, Sequence[Claim]], summaries: Mapping[str, list],  # type: ignore[type-arg]
                    rates: Mapping[int, Mapping], figure_files: Mapping[str, list[str]],  # type: ignore[type-arg]
                    students: Mapping[str, StudentOutcomes], rng: np.random.Generator,
                    resamples: int = 2000, sims: int = 300) -> str:
    families = {ta.task.task: family_size(claims[ta.task.task]) for ta in analyses}
    main = next((ta for ta in analyses if ta.task.role == "main"), None)
    # The task sections first (they draw from rng in the order they are printed), so the answer
    # above them can state the verdicts their tables computed.
    sections: list[str] = []
    changes: dict[str, dict[str, PairedTest]] = {}
    for ta, names in ((ta, figure_files[ta.task.task]) for ta in analyses):
        sections += task_section(exp, ta, names, claims, summaries, students, rng, resamples,
                                 sims, changes.setdefault(ta.task.task, {}))
    answer = answer_lines(students[main.task.task], changes[main.task.task]) \
        if main is not None else []
    lines = [
        "# Transfer RL for collision avoidance: the experiment's report (third edition)", "",
        *([partial_text(exp), ""] if exp.missing else []),
        *([f"## The answer, in {len(answer)} lines", "",
           "On the student alone (its greedy success; the expert never acts in it), with the "
           "rules below; each line is a row of the tables under *The student alone*.", "",
           *answer, ""] if answer else []),
        f"Profile **{exp.profile}** (frame scale {exp.frame_scale}: a target run's budget is "
        f"{exp.budget:,} frames), {exp.n_experts} expert(s). "
        + (f"Made by `{exp.command}` then `python launch.py report`." if exp.command else "")
        + (f" Computed on {summary_line(exp.spec['machine'])}; byte-identical reruns need the same "
           "kernel set (each run's machine.json)." if isinstance(exp.spec.get("machine"), dict)
           else ""),
        "",
        rules_text(rates, families), "",
        "## In one paragraph: the paper's claims (on the training return, which includes the "
        "expert's actions)", "",
        # What the seed count can decide comes before any effect (a reader who stops at the
        # first number must not take a description of two seeds for a finding).
        *[decidable_text(ta.task.task, claims[ta.task.task], rates) + "\n\n" + headline(ta, claims[ta.task.task])
          + "\n" for ta in analyses],
        "Verdicts on the direction are Holm-adjusted within each task; sizes are 95% intervals "
        "and, where censoring or the resolution floor bounds them, lower or upper bounds.", "",
        experts_text(exp, analyses),
        *sections,
    ]
    if exp.missing:
        lines += ["## Missing runs", "", *[f"- {m}" for m in exp.missing], ""]
    return "\n".join(lines) + "\n"


def task_section(exp: Experiment, ta: TaskAnalysis, names: Sequence[str],
                 claims: Mapping[str, Sequence[Claim]], summaries: Mapping[str, list],  # type: ignore[type-arg]
                 students: Mapping[str, StudentOutcomes], rng: np.random.Generator,
                 resamples: int, sims: int, changes: dict[str, PairedTest]) -> list[str]:
    """One task's section: the student's outcomes, spreads, the paper's claims, every
    configuration and the figures. Fills ``changes`` with the plateau tests of its table."""
    task = ta.task.task
    lines = [f"## {task} task ({ta.task.role})", ""]
    lines += [f"- {note}" for note in ta.notes]
    lines += outcomes_markdown(students[task], rng, resamples, sims, changes)
    lines += spread_markdown(students[task], dict(ta.curves), dict(ta.twins))
    if ta.plateau is not None and ta.random_return is not None:
        levels = ", ".join(f"{th:.0%}: {ta.random_return + th * (ta.plateau - ta.random_return):.0f}"
                           for th in THRESHOLDS)
        lines += [f"Competence levels (training return): random {ta.random_return:.0f}, "
                  f"plateau {ta.plateau:.0f} ({exp.configurations[ta.plateau_of].label}); "
                  f"{levels}. One block (the resolution) is {exp.budget / BLOCKS:,.0f} "
                  f"frames.", ""]
    lines += ["### Claims: the paper's (secondary to the student's outcomes above: on the "
              "training return, which includes the expert's actions)", "",
              "Read with: the training return is the return of the *acting* policy. Under "
              "ε_T-greedy it includes the expert's actions (β0 = 0.9 at frame 0, falling to 0 "
              "at T_tran), as in the paper's Figs. 6 and 7, so claims 1 to 3 measure the "
              "behaviour; claim 6b (greedy success) measures the student alone.", "",
              claims_table(claims[task], True), ""]
    if any(c.key.startswith("3") for c in claims[task]):
        lines += [f"Claim 3 as a whole (3a, 3b and 3c all in the paper's direction): "
                  f"**{ordering_verdict(claims[task])}**. Claim 4 as a whole (4a and 4b): "
                  f"**{ordering_verdict(claims[task], ('4a', '4b'))}**.", ""]
    lines += ["Secondary rows (each transfer period alone; unadjusted, decide nothing):", "",
              claims_table(claims[task], False), "",
              "### Every configuration", "",
              "Means over seeds with 95% bootstrap intervals; times are medians over seeds "
              "(≥: half or more of the runs censored, so the median is a lower bound).",
              "", summary_table(summaries[task]), ""]
    by_expert = [(r["label"], r["final_greedy_success_by_expert"]) for r in summaries[task]
                 if "final_greedy_success_by_expert" in r]
    if by_expert and exp.n_experts > 1:
        keys = sorted({k for _, d in by_expert for k in d}, key=int)
        lines += ["Final greedy success by the expert that taught the seed (the "
                  "between-expert spread):", "",
                  table(["configuration", *[f"expert {k}" for k in keys]],
                         [[label, *[pct(d.get(k)) for k in keys]] for label, d in by_expert]),
                  ""]
    lines += [f"![Fig. 6]({names[0]})", "", f"![Fig. 7]({names[1]})", "",
              f"![Fig. 8]({names[2]})", ""]
    return lines


def partial_text(exp: Experiment) -> str:
    """The report's first words when runs are missing: it is partial, and how much."""
    found = sum(len(runs) for t in exp.tasks for runs in t.runs.values())
    return (f"**A partial report: {len(exp.missing)} run(s) skipped, {found} read** (each skipped "
            f"run and why under *Missing runs* at the end). Every figure, test and verdict below "
            f"is from the runs read; rerun `python launch.py report` when the others are done.")


class ReportRefused(Exception):
    """Writing the report would replace a report of more runs with one of fewer."""


def complete_runs(metrics: Mapping) -> int:  # type: ignore[type-arg]
    """How many complete runs a metrics.json (second edition) was computed from; 0 if unknown."""
    try:
        return sum(len(c["seeds"]) for t in metrics["tasks"].values()
                   for c in t["configurations"])
    except (KeyError, TypeError, AttributeError):
        return 0


def write_report(exp_dir: Path, *, resamples: int = 2000, seed: int = 0, sims: int = 2000,
                 variance_sims: int = 300, draw_figures: bool = True,
                 out_dir: Path | None = None, force: bool = False) -> Path:
    """Analyse ``exp_dir`` and write its figures (unless not ``draw_figures``: most of the
    time a report takes), metrics.json and REPORT.md into ``out_dir`` (default: ``exp_dir``);
    returns REPORT.md.

    A report is never silently replaced by one of fewer complete runs (say, ``report`` pointed
    at a kept result directory, which holds experiment.json but not the runs): that raises
    :class:`ReportRefused` before anything is written, unless ``force``."""
    exp = load_experiment(Path(exp_dir))
    out = Path(out_dir) if out_dir is not None else exp.exp_dir
    found = sum(len(runs) for t in exp.tasks for runs in t.runs.values())
    existing = out / "metrics.json"
    if existing.is_file() and not force:
        try:
            before = complete_runs(json.loads(existing.read_text()))
        except ValueError:
            before = 0
        if before > found:
            raise ReportRefused(
                f"{existing} is a report of {before} complete runs and {exp.exp_dir} gives "
                f"{found}: not replacing it (is this a kept result rather than an experiment "
                f"directory with its runs?). Write elsewhere with --out DIR, or --force.")
    out.mkdir(parents=True, exist_ok=True)
    if out.resolve() != exp.exp_dir.resolve():
        # A report written elsewhere (a kept result) carries the experiment's manifest: the
        # command, experts and levels it was made from (what `ablation` checks seeds against).
        manifest = exp.exp_dir / "experiment.json"
        if manifest.is_file():
            (out / "experiment.json").write_bytes(manifest.read_bytes())
        exp = replace(exp, exp_dir=out)  # figures and files go there; the runs were read above
    rng = np.random.default_rng(seed)
    analyses = [analyse_task(exp, t) for t in exp.tasks]
    claims = {ta.task.task: task_claims(ta, exp.configurations, rng, resamples, exp.expert_of)
              for ta in analyses}
    summaries = {ta.task.task: summary(exp, ta, rng, resamples) for ta in analyses}
    students = {ta.task.task: student_outcomes(exp, ta, rng, resamples) for ta in analyses}
    figure_files = {ta.task.task: draw(exp, ta, rng) if draw_figures
                    else figure_names(ta.task.task, ta.task.role) for ta in analyses}
    rates: dict[tuple[int, int], dict] = {}  # type: ignore[type-arg]
    for ta in analyses:
        n = max((c.test.seeds for c in claims[ta.task.task] if c.primary), default=0)
        key = (n, family_size(claims[ta.task.task]) or 1)
        if n >= 2 and key not in rates:
            rates[key] = error_rates(n, VARIANCE_BLOCKS, key[1], rng, sims, variance_sims,
                                     min(resamples, 500))
    metrics = {
        "edition": 2, "profile": exp.profile, "frame_scale": exp.frame_scale,
        "budget_frames": exp.budget, "blocks": BLOCKS, "points": paper.CURVE_POINTS,
        "smoothing": paper.SMOOTHING, "resamples": resamples, "seed": seed,
        "error_rates": [v for _, v in sorted(rates.items())],
        "tasks": {ta.task.task: {
            "role": ta.task.role, "levels": dict(ta.task.levels), "plateau": ta.plateau,
            "plateau_of": ta.plateau_of, "notes": list(ta.notes),
            "claims": [_claim_json(c) for c in claims[ta.task.task]],
            "student": student_json(students[ta.task.task]),
            "configurations": summaries[ta.task.task],
            "curves": {name: {"seeds": list(c.seeds),
                              "returns_blocks": np.round(c.returns, 3).tolist(),
                              "greedy_success": [[None if not np.isfinite(v) else float(v)
                                                  for v in row] for row in c.greedy]}
                       for name, c in [*ta.curves.items(),
                                       *((c.name, c) for c in ta.twins.values())]}}
            for ta in analyses},
        "missing": list(exp.missing),
    }
    (exp.exp_dir / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    path = exp.exp_dir / "REPORT.md"
    path.write_text(report_markdown(exp, analyses, claims, summaries, rates, figure_files,
                                    students, rng, resamples, min(sims, 300)))
    return path
