"""The report's tables and text blocks, as markdown: the claims, the decision rules and their
simulated error rates, the experts, the per-configuration summaries (pure functions of the
analysis; ``experiment/report/write.py`` puts them in order)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from experiment.design import paper
from experiment.analysis.measures import BLOCKS, FINAL_BLOCKS, THRESHOLDS, TaskAnalysis
from experiment.analysis.claims import ALPHA, Claim, interval_text
from experiment.analysis.load import Experiment

def _interval(d: Mapping | None, digits: int = 0, pct: bool = False) -> str:  # type: ignore[type-arg]
    if not d or d.get("estimate") is None:
        return "n/a"
    scale, unit = (100.0, "%") if pct else (1.0, "")

    def f(x: float | None) -> str:
        return "n/a" if x is None else f"{scale * x:.{digits}f}{unit}"

    return f"{f(d['estimate'])} [{f(d['low'])}, {f(d['high'])}]"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _p(x: float) -> str:
    return "n/a" if not np.isfinite(x) else "< 0.001" if x < 0.001 else f"{x:.3f}"


def claim_value(c: Claim) -> str:
    text = interval_text(c.test.interval, c.unit)
    return f"{c.bound} {text}".strip() if c.bound and c.bound != "undetermined" else text


def claims_table(claims: Sequence[Claim], primary: bool) -> str:
    rows = []
    for c in claims:
        if c.primary != primary:
            continue
        p = f"{_p(c.test.p)} / {_p(c.p_holm)}" if primary else _p(c.test.p)
        rows.append([c.key, c.claim, c.paper, claim_value(c), p,
                     f"**{c.verdict}**" if primary else (c.verdict + " (unadjusted)"),
                     c.size or "—", c.note or "—"])
    p_header = "p (raw / Holm)" if primary else "p (unadjusted)"
    return table(["#", "claim", "paper", "ours: estimate [95% CI]", p_header, "direction",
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
    ]
    lines += (["### Error rates of these rules, simulated at the seed counts used", ""] if rates
              else ["- **Error rates.** Not simulated: no task has two paired seeds, the fewest "
                    "at which a paired test or an interval exists.", ""])
    for (seeds, _), r in sorted(rates.items()):
        sf, m = r["sign_flip"], r["family"]
        which = ", ".join(task for task, size in families.items() if size == m)
        lines += [f"**{seeds} seeds, a family of {m} tests** (the {which} task; {r['sims']} "
                  f"simulated experiments a rate; variance and permutation rules: "
                  f"{r['variance_sims']}):", ""]
        lines.append(table(["rule", "truth", "rate"], [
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
        lines += [table(["expert", "source seed", "selected at frame",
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
    lines += ["", table(["task", "role", "solved by driving straight", "uniform-random policy: "
                          "success / mean return", "runs"],
                         [[ta.task.task, ta.task.role,
                           pct(ta.task.levels.get("straight_success_rate")),
                           f"{pct(ta.task.levels.get('random_success_rate'))} / "
                           f"{ta.task.levels.get('random_return', float('nan')):.0f}",
                           f"{len(ta.task.configurations)} configurations × "
                           f"{len(ta.task.seeds)} seeds"] for ta in analyses]
                         + ([["source", "the experts' task",
                              pct(source.get("straight_success_rate")),
                              f"{pct(source.get('random_success_rate'))} / "
                              f"{source.get('random_return', float('nan')):.0f}", "—"]]
                            if source else [])), ""]
    return "\n".join(lines)


def pct(x: float | None) -> str:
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
    return table(["configuration", "seeds", "AUC training return", "final training return",
                   "AUC greedy success", "final greedy success",
                   *[f"median t to {th:.0%} [frames]" for th in THRESHOLDS]], out)


def seeds_needed(family: int, alpha: float = ALPHA) -> int:
    """The fewest seeds at which a sign-flip test can pass Holm's strictest threshold
    alpha / family: 2 / 2^n < alpha / family."""
    n = 2
    while 2.0 ** (1 - n) >= alpha / max(1, family):
        n += 1
    return n


def decidable_text(task: str, claims: Sequence[Claim],
                   rates: Mapping[tuple[int, int], Mapping]) -> str:  # type: ignore[type-arg]
    """What the seed count of one task's primary claims can and cannot decide, before any
    effect is quoted: the smallest p each kind of test can give there against Holm's strictest
    threshold (a Holm family rejects nothing unless its smallest p is below alpha / m)."""
    primary = [c for c in claims if c.primary and np.isfinite(c.test.p)]
    if not primary:
        return (f"**{task} task: nothing can be decided.** No claim has runs on both of its "
                f"sides.")
    seeds = max(c.test.seeds for c in primary)
    m = len(primary)
    strictest = ALPHA / m
    kinds: dict[str, list[Claim]] = {}
    for c in primary:
        kinds.setdefault("label permutation" if c.test.method.startswith("label") else
                         "sign-flip", []).append(c)
    floors = " and ".join(
        f"{min(c.test.p_floor for c in cs):.2g} for the {kind} tests (claims "
        f"{', '.join(c.key for c in cs)})" for kind, cs in kinds.items())
    floor = min(c.test.p_floor for c in primary)
    lead = f"**{task} task: what {seeds} seed{'s' if seeds != 1 else ''} can decide.** "
    if seeds < 2:
        return (lead + "Nothing: with one seed there is no paired test and no interval (the "
                "intervals quoted have zero width); the numbers below describe one run of each "
                "configuration, and every verdict is *inconclusive* by construction.")
    if floor >= strictest:
        return (lead + f"No direction: the smallest p these tests can give at {seeds} seeds, "
                f"whatever the data, is {floors}; Holm's strictest threshold for {m} claims is "
                f"{ALPHA:g}/{m} = {strictest:.3g}, so every verdict below is *inconclusive* by "
                f"construction, not for lack of an effect, and the effects quoted describe "
                f"these {seeds} seeds, not findings. A sign-flip test needs "
                f"{seeds_needed(m)} seeds to pass that threshold.")
    power = next((r["sign_flip"].get(f"power at 1 sd, alpha/{m} (normal)")
                  for (n, fam), r in rates.items() if n == seeds and fam == m), None)
    return (lead + f"A direction, where a test's p falls below Holm's strictest threshold "
            f"{ALPHA:g}/{m} = {strictest:.3g} (the smallest p these tests can give is {floors})"
            + (f"; a sign-flip test finds a 1 sd difference there {power:.0%} of the time, so "
               f"an *inconclusive* verdict is not evidence of no difference" if power is not None
               else "") + ". The effects quoted are 95% intervals or bounds.")
