"""The experiment's report, second edition: figures, metrics.json and REPORT.md.

Pipeline: ``experiment.load`` (one way of reading runs) → ``experiment.analysis`` (curves at the
paper's proportions, measures, paired tests) → ``experiment.claims`` (the paper's claims, Holm-
adjusted verdicts, sizes as bounds where censored) → ``experiment.simulate`` (the rules' error
rates at the seed counts used) → this module, which only writes. The rules are printed before
any number. The outputs go into EXP_DIR, which is otherwise only read.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from experiment import figures, paper
from experiment.analysis import (
    BLOCKS, FINAL_BLOCKS, THRESHOLDS, VARIANCE_BLOCKS, TaskAnalysis, analyse_task, auc, final,
    paired_bootstrap,
)
from experiment.claims import (
    ALPHA, Claim, family_size, interval_text, ordering_verdict, task_claims,
)
from experiment.load import Experiment, load_experiment
from experiment.simulate import error_rates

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


def _interval(d: Mapping | None, digits: int = 0, pct: bool = False) -> str:  # type: ignore[type-arg]
    if not d or d.get("estimate") is None:
        return "n/a"
    scale, unit = (100.0, "%") if pct else (1.0, "")

    def f(x: float | None) -> str:
        return "n/a" if x is None else f"{scale * x:.{digits}f}{unit}"

    return f"{f(d['estimate'])} [{f(d['low'])}, {f(d['high'])}]"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _p(x: float) -> str:
    return "n/a" if not np.isfinite(x) else "< 0.001" if x < 0.001 else f"{x:.3f}"


def _claim_value(c: Claim) -> str:
    text = interval_text(c.test.interval, c.unit)
    return f"{c.bound} {text}".strip() if c.bound and c.bound != "undetermined" else text


def claims_table(claims: Sequence[Claim], primary: bool) -> str:
    rows = []
    for c in claims:
        if c.primary != primary:
            continue
        p = f"{_p(c.test.p)} / {_p(c.p_holm)}" if primary else _p(c.test.p)
        rows.append([c.key, c.claim, c.paper, _claim_value(c), p,
                     f"**{c.verdict}**" if primary else (c.verdict + " (unadjusted)"),
                     c.size or "—", c.note or "—"])
    p_header = "p (raw / Holm)" if primary else "p (unadjusted)"
    return _table(["#", "claim", "paper", "ours: estimate [95% CI]", p_header, "direction",
                   "size", "notes"], rows) if rows else "_(none)_"


def rules_text(rates: Mapping[tuple[int, int], Mapping],  # type: ignore[type-arg]
               families: Mapping[str, int]) -> str:
    lines = [
        "## How the verdicts are decided (fixed before the numbers below)",
        "",
        f"- **Curves.** Each run is read on its whole frame budget, aligned by frames (no run is "
        f"cut to the shortest). Plotted: {paper.CURVE_POINTS} points (the paper's 500 blocks of "
        f"100 of its 50,000 episodes, here 1/500 of the budget each), smoothed with factor "
        f"{paper.SMOOTHING} as the paper does (a window of about 2% of the run); the raw curve "
        f"is drawn beside it. Measured: {BLOCKS} unsmoothed blocks of 2% of the budget (the "
        f"paper's smoothing window). No measure uses the smoothed curve.",
        f"- **Measures.** AUC: the mean over the {BLOCKS} blocks of the training return, or "
        f"over the evaluation points of the greedy success rate. Final: the last "
        f"{FINAL_BLOCKS} blocks (10%). Competence c: the training return "
        f"random + c·(plateau − random), *random* a uniform-random policy's mean return on the "
        f"task and *plateau* the best configuration's mean final training return on the task, "
        f"so thresholds depend on no single expert. Time to c: the end frame of the first "
        f"block at or above it; a run that never gets there is *censored* (its time is a lower "
        f"bound), one that gets there at the first full window is at the *floor* (an upper "
        f"bound). Time to c is read at the resolution of the episodes: the first episode end "
        f"at which the mean return of the episodes ending in the trailing 2% of the budget "
        f"reaches c. The paper says ~30% competence in its abstract and ~25% in its "
        f"conclusions; claim 1 uses 25%.",
        "- **Pairing.** Runs of one seed share their expert and their layouts (episode by "
        "episode, from a stream of their own) in every configuration, and start their action "
        "and replay streams from the same seed (these drift apart once the policies differ), so "
        "every comparison uses the seeds both sides have and resamples or permutes them "
        "jointly. Tests are conditional on the experts used; intervals resample seeds freely.",
        "- **Direction.** Each claim is a signed statistic. No-difference is tested on paired "
        "seeds: a sign-flip test of per-seed differences (exact: all 2^n sign patterns) where "
        "one configuration meets another; a permutation of the configurations' labels within "
        "each seed (4,096 draws) where the mean of several meets one (claims 1, 2, 6); a "
        "sign-flip test of per-seed Levene contrasts (mean absolute deviation from the "
        "configuration's mean curve, 150k or 1M minus the mean of 300k and 700k) for claims 4a "
        "and 4b. Sampled p-values "
        "count the observed statistic, so none is 0. The primary claims of one task form a "
        f"family with Holm-adjusted p-values: *direction reproduced* if adjusted p < {ALPHA} "
        f"with the paper's sign, *direction reversed* if < {ALPHA} with the other sign, else "
        "*inconclusive*. Secondary rows (one transfer period at a time) are shown unadjusted "
        "and decide nothing.",
        "- **Size.** Apart from the direction: the 95% paired-bootstrap interval (Hesterberg's "
        "expanded percentile interval, which keeps its coverage at small n) against the "
        "paper's figure. A speed-up with censored bootstrap runs or transfer runs at the floor "
        "is an *at least*; with censored transfer runs an *at most*; with both, undetermined. "
        "A bound cannot call a size smaller (or larger) than it can see.",
        "- **Claims 1-2 are averaged over the four transfer periods** (the paper: \"the "
        "transfer learnings on average\"); each period is a secondary row.",
        "- **Comparisons.** " + "; ".join(
            f"{task}: {m} primary tests (unadjusted, at least one false positive with "
            f"probability up to {1 - 0.95 ** m:.0%} if all were null)" for task, m in
            families.items())
        + ". Holm keeps the family-wise error at or below 5% within each task; the tasks are "
        "separate families.",
        "",
        "### Error rates of these rules, simulated at the seed counts used",
        "",
    ]
    for (seeds, _), r in sorted(rates.items()):
        sf, m = r["sign_flip"], r["family"]
        which = ", ".join(task for task, size in families.items() if size == m)
        lines += [f"**{seeds} seeds, a family of {m} tests** (the {which} task; {r['sims']} "
                  f"simulated experiments a rate; variance and permutation rules: "
                  f"{r['variance_sims']}):", ""]
        lines.append(_table(["rule", "truth", "rate"], [
            ["sign-flip, α 0.05", "no difference, normal differences",
             f"false positive {sf['false positive (normal)']:.1%}"],
            ["sign-flip, α 0.05", "no difference, heavy-tailed (t3)",
             f"false positive {sf['false positive (t3)']:.1%}"],
            ["sign-flip, α 0.05", "mean 0 but strongly skewed (lognormal) differences",
             f"rejects {sf['false positive (skewed)']:.1%} (its null is exchangeability, "
             f"which implies symmetry)"],
            ["sign-flip, α 0.05", "difference 0.5 sd / 1 sd (normal)",
             f"power {sf['power at 0.5 sd (normal)']:.0%} / {sf['power at 1 sd (normal)']:.0%}"
             f" (misses {1 - sf['power at 0.5 sd (normal)']:.0%} / "
             f"{1 - sf['power at 1 sd (normal)']:.0%})"],
            ["sign-flip, α 0.05", "difference 0.5 sd / 1 sd (t3)",
             f"power {sf['power at 0.5 sd (t3)']:.0%} / {sf['power at 1 sd (t3)']:.0%}"],
            ["sign-flip", "any", f"smallest possible p {sf['smallest possible p']:.4f}"
             + (" (above 0.05: **this seed count can never reject**)"
                if sf["smallest possible p"] >= ALPHA else "")],
            [f"sign-flip at Holm's strictest threshold 0.05/{r['family']}",
             "difference 0.5 sd / 1 sd (normal)",
             f"power {sf[f'power at 0.5 sd, alpha/{m} (normal)']:.0%} / "
             f"{sf[f'power at 1 sd, alpha/{m} (normal)']:.0%}"],
            [f"{r['family']} tests, any rejection", "all null",
             f"unadjusted {r['holm']['unadjusted']:.0%}, Holm {r['holm']['Holm']:.1%}"],
            ["label permutation within seeds (claims 1, 2, 6)",
             "no difference, skewed (lognormal) times, four configurations' mean against one",
             f"false positive {r['permutation']['false positive, skewed times (permutation)']:.1%}"
             f" (a sign-flip test of the same difference: "
             f"{r['permutation']['false positive, skewed times (sign-flip)']:.1%})"],
            ["95% paired bootstrap interval of a mean (expanded percentile)",
             "normal differences",
             f"covers {r['bootstrap_coverage']:.1%} (the plain 2.5/97.5 percentile interval: "
             f"{r['plain_percentile_coverage']:.1%}); the size verdicts rest on these intervals"],
            *[["Levene contrast, sign-flip (claims 4a, 4b)", f"outer/inner spread {v['ratio']:g}",
               (f"false positive {v['reproduced'] + v['reversed']:.1%}" if v["ratio"] == 1 else
                f"power {v['reproduced']:.0%} at 0.05, {v['reproduced_strict']:.0%} at "
                f"0.05/{m}")] for v in r["variance"]],
            *[[f"first edition's variance rule", f"outer/inner spread {v['ratio']:g}",
               f"\"reproduced\" {v['old_reproduced']:.0%}, \"not reproduced\" "
               f"{v['old_not_reproduced']:.0%}"] for v in r["variance"]],
        ]))
        lines.append("")
    return "\n".join(lines)


def experts_text(exp: Experiment, analyses: Sequence[TaskAnalysis]) -> str:
    tasks = ["source", *(ta.task.task for ta in analyses)]
    rows = []
    for k, e in enumerate(exp.experts):
        ev = e.get("eval") or {}
        seeds = [s for s in range(max((max(ta.task.seeds, default=-1) for ta in analyses),
                                      default=-1) + 1) if exp.expert_of(s) == k]
        cells = []
        for t in tasks:
            d = ev.get(t)
            cells.append("n/a" if not d else f"{100 * d['success_rate']:.0f}% "
                         f"[{100 * d['ci95'][0]:.0f}, {100 * d['ci95'][1]:.0f}]")
        rows.append([e.get("name", f"expert {k}"), str(e.get("seed", k)),
                     str(ev.get("selected_at_frame", "final")), *cells,
                     ", ".join(map(str, seeds)) or "—"])
    lines = ["## The experts and the tasks", ""]
    if rows:
        lines += [_table(["expert", "source seed", "selected at frame",
                          *[f"greedy success: {t}" for t in tasks], "teaches target seeds"],
                         rows), ""]
        for t in tasks[1:]:
            values = [e["eval"][t]["success_rate"] for e in exp.experts
                      if e.get("eval") and t in e["eval"]]
            if len(values) > 1:
                lines.append(f"- Between-expert spread on {t}: {100 * min(values):.0f}% to "
                             f"{100 * max(values):.0f}% (mean {100 * np.mean(values):.0f}%, "
                             f"std {100 * np.std(values, ddof=1):.0f} points).")
        ev = exp.experts[0].get("eval") or {}
        lines.append(f"- Greedy success on {ev.get('episodes', '?')} held-out layouts (seed "
                     f"{ev.get('layout_seed', '?')}, used by no training run and not by the "
                     f"evaluator that selected the checkpoint), 95% Wilson intervals. Target "
                     f"seed s learns from expert s mod {exp.n_experts}.")
    else:
        lines.append("experiment.json names no evaluated expert.")
    source = exp.spec.get("source_levels") or {}
    lines += ["", _table(["task", "role", "solved by driving straight", "uniform-random policy: "
                          "success / mean return", "runs"],
                         [[ta.task.task, ta.task.role,
                           _pct(ta.task.levels.get("straight_success_rate")),
                           f"{_pct(ta.task.levels.get('random_success_rate'))} / "
                           f"{ta.task.levels.get('random_return', float('nan')):.0f}",
                           f"{len(ta.task.configurations)} configurations × "
                           f"{len(ta.task.seeds)} seeds"] for ta in analyses]
                         + ([["source", "the experts' task",
                              _pct(source.get("straight_success_rate")),
                              f"{_pct(source.get('random_success_rate'))} / "
                              f"{source.get('random_return', float('nan')):.0f}", "—"]]
                            if source else [])), ""]
    return "\n".join(lines)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.0f}%"


def summary_table(rows: Sequence[Mapping]) -> str:  # type: ignore[type-arg]
    out = []
    for r in rows:
        times = r.get("times", {})
        cells = [r["label"], str(len(r["seeds"])), _interval(r["auc_return"]),
                 _interval(r["final_return"]), _interval(r.get("auc_greedy_success"), 0, True),
                 _interval(r.get("final_greedy_success"), 0, True)]
        for th in THRESHOLDS:
            t = times.get(f"{th:g}")
            at_least = "≥ " if t and 2 * t["censored"] >= len(r["seeds"]) else ""
            cells.append("n/a" if not t else f"{at_least}{t['median_frames'] / 1000:.1f}k "
                         f"(floor {t['floor']}, cens. {t['censored']})")
        out.append(cells)
    return _table(["configuration", "seeds", "AUC training return", "final training return",
                   "AUC greedy success", "final greedy success",
                   *[f"median t to {th:.0%} [frames]" for th in THRESHOLDS]], out)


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
            parts.append(f"{text}: {c.verdict} ({_claim_value(c)})")
    if "3a" in primary:
        parts.append(f"ordering of periods: {ordering_verdict(claims)}")
    if "4a" in primary:
        parts.append(f"variance ordering (150k and 1M above 300k-700k): "
                     f"{ordering_verdict(claims, ('4a', '4b'))}")
    return f"**{ta.task.task} task** — " + "; ".join(parts) + "." if parts else \
        f"**{ta.task.task} task** — nothing could be compared."


def report_markdown(exp: Experiment, analyses: Sequence[TaskAnalysis],
                    claims: Mapping[str, Sequence[Claim]], summaries: Mapping[str, list],  # type: ignore[type-arg]
                    rates: Mapping[int, Mapping], figure_files: Mapping[str, list[str]]) -> str:  # type: ignore[type-arg]
    families = {ta.task.task: family_size(claims[ta.task.task]) for ta in analyses}
    lines = [
        "# Transfer RL for collision avoidance: the experiment's report (second edition)", "",
        f"Profile **{exp.profile}** (frame scale {exp.frame_scale}: a target run's budget is "
        f"{exp.budget:,} frames), {exp.n_experts} expert(s). "
        + (f"Made by `{exp.command}` then `python launch.py report`." if exp.command else ""),
        "",
        rules_text(rates, families), "",
        "## In one paragraph", "",
        *[headline(ta, claims[ta.task.task]) + "\n" for ta in analyses],
        "Verdicts on the direction are Holm-adjusted within each task; sizes are 95% intervals "
        "and, where censoring or the resolution floor bounds them, lower or upper bounds.", "",
        experts_text(exp, analyses),
    ]
    for ta, names in ((ta, figure_files[ta.task.task]) for ta in analyses):
        task = ta.task.task
        lines += [f"## {task} task ({ta.task.role})", ""]
        lines += [f"- {note}" for note in ta.notes]
        if ta.plateau is not None and ta.random_return is not None:
            levels = ", ".join(f"{th:.0%}: {ta.random_return + th * (ta.plateau - ta.random_return):.0f}"
                               for th in THRESHOLDS)
            lines += [f"Competence levels (training return): random {ta.random_return:.0f}, "
                      f"plateau {ta.plateau:.0f} ({exp.configurations[ta.plateau_of].label}); "
                      f"{levels}. One block (the resolution) is {exp.budget / BLOCKS:,.0f} "
                      f"frames.", ""]
        lines += ["### Claims", "",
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
                      _table(["configuration", *[f"expert {k}" for k in keys]],
                             [[label, *[_pct(d.get(k)) for k in keys]] for label, d in by_expert]),
                      ""]
        lines += [f"![Fig. 6]({names[0]})", "", f"![Fig. 7]({names[1]})", "",
                  f"![Fig. 8]({names[2]})", ""]
    if exp.missing:
        lines += ["## Missing runs", "", *[f"- {m}" for m in exp.missing], ""]
    return "\n".join(lines) + "\n"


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
    if out != exp.exp_dir:
        exp = replace(exp, exp_dir=out)  # figures and files go there; the runs were read above
    rng = np.random.default_rng(seed)
    analyses = [analyse_task(exp, t) for t in exp.tasks]
    claims = {ta.task.task: task_claims(ta, exp.configurations, rng, resamples, exp.expert_of)
              for ta in analyses}
    summaries = {ta.task.task: summary(exp, ta, rng, resamples) for ta in analyses}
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
            "configurations": summaries[ta.task.task],
            "curves": {name: {"seeds": list(c.seeds),
                              "returns_blocks": np.round(c.returns, 3).tolist(),
                              "greedy_success": [[None if not np.isfinite(v) else float(v)
                                                  for v in row] for row in c.greedy]}
                       for name, c in ta.curves.items()}}
            for ta in analyses},
        "missing": list(exp.missing),
    }
    (exp.exp_dir / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    path = exp.exp_dir / "REPORT.md"
    path.write_text(report_markdown(exp, analyses, claims, summaries, rates, figure_files))
    return path
