"""The experiment's report: load its runs, compute curves, metrics and the paper's claims, and
write fig6_mean_reward.png, fig7_seeds.png, fig8_std.png, metrics.json and REPORT.md.

Input (nothing else is read, so runs merged from several machines into one layout work):

  EXP_DIR/experiment.json                       profile, frame_scale, seeds, configurations and,
                                                optionally, levels {random_return, expert_return}
  EXP_DIR/runs/<name>/seed_<s>/episodes.jsonl   one JSON record per finished episode
  EXP_DIR/runs/<name>/seed_<s>/DONE             written last by a run that completed

A run without DONE, without episodes.jsonl, with an unreadable line or with no episodes is
skipped and listed under "missing runs"; the report is still written. The outputs go into
EXP_DIR, which is otherwise only read.

Pipeline: `load_experiment` → `analyse` (curves, bands, metrics against bootstrap) →
`evaluate_claims` (one verdict per claim of the paper) → figures, metrics.json, REPORT.md.
Every run is truncated to the fewest episodes any complete run has, so all curves share x.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiment import figures
from experiment.stats import (NAN_INTERVAL, Comparison, Interval, RunSet, SpeedUp,
                              area_difference, block_means, bootstrap_band, bootstrap_ci,
                              compare, competence, resample, smooth, spread, threshold_times,
                              two_sample_ci, verdict)

THRESHOLDS = (0.25, 0.5, 0.75)  # competence levels for time to threshold
MIN_POINTS = 5  # fewest curve points worth plotting; the block shrinks to give at least these
FINAL_FRACTION = 0.1  # final performance: mean return over this last share of aligned episodes


@dataclass(frozen=True)
class Configuration:
    """One configuration of the target task as experiment.json describes it."""

    name: str  # directory name under runs/
    label: str  # legend label
    kind: str  # "bootstrap", "copy_expert" or "transfer"
    transfer_period: int | None = None  # [frames] as run (the paper's period × frame_scale)
    paper_transfer_period: int | None = None  # [frames] the paper's period it stands for
    transfer_belief: float | None = None  # initial transfer belief


@dataclass(frozen=True)
class Run:
    """One complete run: its episodes in order."""

    config: str  # configuration name
    seed: int
    returns: np.ndarray  # (episodes,) total reward of each episode     [return]
    frames: np.ndarray  # (episodes,) cumulative frames at each episode's end [frames]


@dataclass(frozen=True)
class Experiment:
    """What an experiment directory holds."""

    exp_dir: Path
    profile: str
    frame_scale: float | None  # our frame budgets / the paper's
    seeds: tuple[int, ...]
    configurations: tuple[Configuration, ...]
    levels: tuple[float, float] | None  # (random_return, expert_return) on the target task
    runs: Mapping[str, tuple[Run, ...]]  # complete runs per configuration name
    missing: tuple[str, ...]  # one line per skipped run: which, and why
    expert_eval: Mapping | None = None  # experiment.json's expert_eval (held-out success, CIs)


def _read_run(run_dir: Path, name: str, seed: int) -> Run | str:
    """The run in `run_dir`, or why it is skipped."""
    episodes = run_dir / "episodes.jsonl"
    if not run_dir.is_dir():
        return "no run directory"
    if not episodes.is_file():
        return "episodes.jsonl missing"
    if not (run_dir / "DONE").exists():
        return "DONE marker absent (run incomplete)"
    records = []
    for number, line in enumerate(episodes.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            records.append((int(record["episode"]), float(record["return"]), float(record["frames"])))
        except (ValueError, KeyError, TypeError) as error:
            return f"episodes.jsonl line {number} unreadable ({type(error).__name__}: {error})"
    if not records:
        return "episodes.jsonl has no episodes"
    records.sort()  # merged or appended logs: order by episode number, not by line
    return Run(name, seed, np.array([r[1] for r in records]), np.array([r[2] for r in records]))


def load_experiment(exp_dir: Path) -> Experiment:
    """Read experiment.json and every run it names; incomplete runs go to `missing`."""
    exp_dir = Path(exp_dir)
    spec = json.loads((exp_dir / "experiment.json").read_text())
    seeds = tuple(int(s) for s in spec.get("seeds", []))
    configurations = tuple(
        Configuration(c["name"], c.get("label", c["name"]), c.get("kind", c["name"]),
                      c.get("transfer_period"), c.get("paper_transfer_period"),
                      c.get("transfer_belief")) for c in spec.get("configurations", []))
    levels = spec.get("levels")
    try:
        levels = (float(levels["random_return"]), float(levels["expert_return"]))
    except (TypeError, KeyError, ValueError):
        levels = None
    runs: dict[str, tuple[Run, ...]] = {}
    missing: list[str] = []
    for c in configurations:
        complete = []
        for seed in seeds:
            run = _read_run(exp_dir / "runs" / c.name / f"seed_{seed}", c.name, seed)
            if isinstance(run, str):
                missing.append(f"{c.name} seed {seed}: {run}")
            else:
                complete.append(run)
        runs[c.name] = tuple(complete)
        listed = {f"seed_{s}" for s in seeds}
        config_dir = exp_dir / "runs" / c.name
        extra = sorted(d.name for d in config_dir.glob("seed_*") if d.name not in listed)
        missing += [f"{c.name} {d}: ignored, seed not listed in experiment.json" for d in extra]
    return Experiment(exp_dir, str(spec.get("profile", "?")), spec.get("frame_scale"), seeds,
                      configurations, levels, runs, tuple(missing), spec.get("expert_eval"))


# ------------------------------------------------------------------------------ analysis
@dataclass(frozen=True)
class Analysis:
    """Everything the report shows, computed once."""

    block: int  # block size used [episodes per curve point]
    block_requested: int
    aligned_episodes: int  # every run truncated to this many episodes
    levels: tuple[float, float] | None  # valid levels, or None
    present: tuple[Configuration, ...]  # configurations with at least one complete run
    curves: Mapping[str, figures.CurveSet]
    runsets: Mapping[str, RunSet]
    finals: Mapping[str, Interval]  # final performance, mean over seeds [return]
    spreads: Mapping[str, Interval]  # std across seeds averaged over the variance range
    comparisons: Mapping[str, Comparison]  # against bootstrap
    variance_stop: int  # curve points [0, variance_stop) are averaged for the variance claim
    notes: tuple[str, ...]


def analyse(exp: Experiment, block: int, rng: np.random.Generator, resamples: int = 2000,
            variance_fraction: float = 2 / 3) -> Analysis:
    """Curves, bands, metrics and comparisons against bootstrap for every configuration."""
    if type(block) is not int or block < 1:
        raise ValueError(f"block must be an int >= 1 [episodes], got {block!r}")
    notes: list[str] = []
    levels = exp.levels
    if levels is None:
        notes.append("experiment.json gives no levels (random and expert return on the target "
                     "task): competence, time to threshold and AUC ratios are not computed.")
    elif not levels[1] > levels[0]:
        notes.append(f"levels are unusable (expert_return {levels[1]} ≤ random_return "
                     f"{levels[0]}): nothing normalised is computed.")
        levels = None
    present = tuple(c for c in exp.configurations if exp.runs.get(c.name))
    every_run = [r for c in present for r in exp.runs[c.name]]
    aligned = min((len(r.returns) for r in every_run), default=0)
    used = block
    if not every_run:
        notes.append("no configuration has a complete run: there is nothing to analyse.")
    elif aligned // block < MIN_POINTS:
        used = max(1, aligned // MIN_POINTS)
        notes.append(f"block size {block} gives only {aligned // block} points for {aligned} "
                     f"aligned episodes; {used} episodes per block are used instead"
                     + (" (still fewer than 5 points)." if aligned < MIN_POINTS else "."))
    n_x = aligned // used
    aligned = n_x * used  # a trailing partial block is dropped from every measure alike
    final_n = max(1, int(round(FINAL_FRACTION * aligned)))
    variance_stop = max(1, int(np.ceil(variance_fraction * n_x)))
    curves, runsets, finals, spreads = {}, {}, {}, {}
    for i, c in enumerate(present if n_x else ()):
        runs = exp.runs[c.name]
        smoothed = np.stack([smooth(block_means(r.returns[:aligned], used)) for r in runs])
        end_frames = np.stack([r.frames[used - 1: n_x * used: used] for r in runs])
        times = {} if levels is None else {
            th: threshold_times(competence(smoothed, *levels), end_frames, used, th)
            for th in THRESHOLDS}
        runsets[c.name] = RunSet(smoothed, np.array([r.returns[:used].mean() for r in runs]),
                                 np.array([r.returns[aligned - final_n:aligned].mean()
                                           for r in runs]), times)
        low, high = bootstrap_band(smoothed, rng, resamples)
        std = (np.std(smoothed, axis=0, ddof=1) if len(runs) > 1
               else np.full(n_x, np.nan))
        curves[c.name] = figures.CurveSet(
            c.name, c.label, figures.colour_for(c.kind, c.paper_transfer_period, i), smoothed,
            tuple(r.seed for r in runs), smoothed.mean(axis=0), low, high, std)
        finals[c.name] = bootstrap_ci(runsets[c.name].final, rng, resamples)
        spreads[c.name] = (NAN_INTERVAL if len(runs) < 2 else bootstrap_ci(
            lambda g, s=smoothed: spread(resample(s, g), variance_fraction), rng, resamples,
            point=spread(smoothed, variance_fraction)))
    base = next((c.name for c in present if c.kind == "bootstrap"), None)
    comparisons = {} if base is None or base not in runsets else {
        c.name: compare(runsets[c.name], runsets[base], rng,
                        None if levels is None else levels[0], resamples)
        for c in present if c.name != base and c.name in runsets}
    if base is None:
        notes.append("bootstrap has no complete run: nothing is compared against it.")
    return Analysis(used, block, aligned, levels, present, curves, runsets, finals, spreads,
                    comparisons, variance_stop, tuple(notes))


# ------------------------------------------------------------------------------ claims
MAX_CENSORED = 0.25  # above this share of censored runs a time-based verdict is inconclusive
PERIODS = (150_000, 300_000, 700_000, 1_000_000)  # the paper's transfer periods [frames]


@dataclass(frozen=True)
class Claim:
    """One claim of the paper and what we measured for it."""

    number: int
    claim: str  # the claim in a few words
    paper: str  # the paper's figure
    ours: str  # our measurement, with its 95% interval(s)
    verdict: str  # "reproduced", "not reproduced" or "inconclusive"
    rule: str  # how the verdict is decided
    values: Mapping[str, Interval]  # the intervals behind `ours`


def _pct(i: Interval | None) -> str:
    if i is None or not np.isfinite(i.estimate):
        return "n/a"
    if not (np.isfinite(i.low) and np.isfinite(i.high)):
        return f"{100 * i.estimate:+.0f}% [n/a]"
    return f"{100 * i.estimate:+.0f}% [{100 * i.low:+.0f}%, {100 * i.high:+.0f}%]"


def _num(i: Interval | None, digits: int = 1) -> str:
    if i is None or not np.isfinite(i.estimate):
        return "n/a"
    if not (np.isfinite(i.low) and np.isfinite(i.high)):
        return f"{i.estimate:.{digits}f} [n/a]"
    return f"{i.estimate:.{digits}f} [{i.low:.{digits}f}, {i.high:.{digits}f}]"


def _transfer(a: Analysis) -> list[Configuration]:
    return [c for c in a.present if c.kind == "transfer" and c.name in a.comparisons]


def _by_period(a: Analysis) -> dict[int, Configuration]:
    return {c.paper_transfer_period: c for c in a.present
            if c.kind == "transfer" and c.name in a.runsets}


def _speed_claim(number: int, threshold: float, paper: float, a: Analysis) -> Claim:
    boundary = paper / 2
    text = f"transfer learns about {paper:.0%} faster than bootstrap at {threshold:.0%} competence"
    figure = ("≈50% faster at ≈25–30% competence" if number == 1 else "≈30% faster at 75% competence")
    rule = (f"speed-up in episodes of the fastest transfer configuration; reproduced if its CI lies "
            f"above {boundary:.0%} (half the paper's figure), not reproduced if below; "
            f"inconclusive if it straddles {boundary:.0%}, or if more than {MAX_CENSORED:.0%} of "
            f"the runs whose censoring favours the verdict are censored")
    speeds: list[tuple[Configuration, SpeedUp]] = [
        (c, s) for c in _transfer(a) for s in a.comparisons[c.name].speedups
        if s.threshold == threshold]
    if not speeds:
        why = ("no levels" if a.levels is None else "no bootstrap runs" if not a.comparisons
               else "no transfer runs")
        return Claim(number, text, figure, f"not computable ({why})", "inconclusive", rule, {})
    best_c, best = max(speeds, key=lambda p: np.nan_to_num(p[1].episodes.estimate, nan=-np.inf))
    result, caveat = verdict(best.episodes, boundary), ""
    # Censored config runs shorten t_config (speed-up looks larger); censored bootstrap runs
    # shorten t_bootstrap (speed-up looks smaller). Each may only support the other verdict.
    if result == "reproduced" and best.censored > MAX_CENSORED * best.runs:
        result, caveat = "inconclusive", f"; {best.censored}/{best.runs} {best_c.label} runs censored"
    if result == "not reproduced" and best.censored_bootstrap > MAX_CENSORED * best.runs_bootstrap:
        result, caveat = "inconclusive", (f"; {best.censored_bootstrap}/{best.runs_bootstrap} "
                                          f"bootstrap runs censored")
    each = "; ".join(f"{c.label} {_pct(s.episodes)} ({s.censored}/{s.runs} censored)"
                     for c, s in speeds)
    ours = (f"fastest: {best_c.label} {_pct(best.episodes)} (frames: {_pct(best.frames)}); "
            f"bootstrap censored {best.censored_bootstrap}/{best.runs_bootstrap}{caveat}. "
            f"Each: {each}")
    return Claim(number, text, figure, ours, result, rule,
                 {c.name: s.episodes for c, s in speeds})


def _ordering_claim(a: Analysis, rng: np.random.Generator, n: int) -> Claim:
    text = "longer transfer periods learn faster up to 700k; 1M is slower again"
    figure = "150k < 300k < 700k, 1M < 700k"
    rule = ("differences of the area under the mean reward curve (mean smoothed return over the "
            "aligned range); reproduced if all three CIs lie above 0, not reproduced if any lies "
            "below 0, else inconclusive")
    cs = _by_period(a)
    if any(p not in cs for p in PERIODS):
        return Claim(3, text, figure, "not computable (not all four transfer periods have runs)",
                     "inconclusive", rule, {})
    pairs = (("300k − 150k", 300_000, 150_000), ("700k − 300k", 700_000, 300_000),
             ("700k − 1M", 700_000, 1_000_000))
    diffs = {label: two_sample_ci(a.runsets[cs[hi].name].curves, a.runsets[cs[lo].name].curves,
                                  area_difference, rng, n) for label, hi, lo in pairs}
    verdicts = [verdict(d, 0.0) for d in diffs.values()]
    result = ("reproduced" if all(v == "reproduced" for v in verdicts) else "not reproduced"
              if "not reproduced" in verdicts else "inconclusive")
    ours = "; ".join(f"{label}: {_num(d)}" for label, d in diffs.items())
    return Claim(3, text, figure, ours, result, rule, diffs)


def _variance_claim(a: Analysis, rng: np.random.Generator, n: int, fraction: float) -> Claim:
    text = "variance across seeds is lowest for 300k–700k, higher for 150k and 1M"
    figure = "std(300k), std(700k) < std(150k), std(1M)"
    rule = (f"D = min(std 150k, std 1M) − max(std 300k, std 700k), std across seeds averaged over "
            f"the first {fraction:.0%} of the aligned curve; reproduced if D's CI lies above 0, "
            f"not reproduced if below, else inconclusive")
    cs = _by_period(a)
    if any(p not in cs or len(a.runsets[cs[p].name].curves) < 2 for p in PERIODS):
        return Claim(4, text, figure, "not computable (needs all four periods with ≥ 2 seeds)",
                     "inconclusive", rule, {})
    sets = [a.runsets[cs[p].name].curves for p in PERIODS]

    def gap(s150: np.ndarray, s300: np.ndarray, s700: np.ndarray, s1m: np.ndarray) -> float:
        sp = [spread(s, fraction) for s in (s150, s300, s700, s1m)]
        return min(sp[0], sp[3]) - max(sp[1], sp[2])

    d = bootstrap_ci(lambda g: gap(*(resample(s, g) for s in sets)), rng, n, point=gap(*sets))
    each = ", ".join(f"{cs[p].label} {_num(a.spreads[cs[p].name])}" for p in PERIODS)
    return Claim(4, text, figure, f"D = {_num(d)}; std: {each}", verdict(d, 0.0), rule, {"D": d})


def _copy_claim(a: Analysis) -> Claim:
    text = "copy expert beats bootstrap"
    copy = next((c for c in a.present if c.kind == "copy_expert" and c.name in a.comparisons), None)
    if copy is None:
        return Claim(5, text, "copy expert above bootstrap", "not computable (no copy-expert or "
                     "bootstrap runs)", "inconclusive", "AUC ratio CI above 1", {})
    cmp = a.comparisons[copy.name]
    if cmp.auc_ratio is not None:
        return Claim(5, text, "copy expert above bootstrap", f"AUC ratio {_num(cmp.auc_ratio, 2)}",
                     verdict(cmp.auc_ratio, 1.0), "AUC ratio: reproduced if its CI lies above 1, "
                     "not reproduced if below, else inconclusive", {"auc_ratio": cmp.auc_ratio})
    return Claim(5, text, "copy expert above bootstrap",
                 f"area difference {_num(cmp.area_difference)} (no levels: no AUC ratio)",
                 verdict(cmp.area_difference, 0.0), "area difference (no levels): reproduced if "
                 "its CI lies above 0, not reproduced if below, else inconclusive",
                 {"area_difference": cmp.area_difference})


def evaluate_claims(a: Analysis, rng: np.random.Generator, n: int = 2000,
                    variance_fraction: float = 2 / 3) -> tuple[Claim, ...]:
    """The paper's five claims about Figs. 6–8, each with our measurement and a verdict."""
    return (_speed_claim(1, 0.25, 0.5, a), _speed_claim(2, 0.75, 0.3, a),
            _ordering_claim(a, rng, n), _variance_claim(a, rng, n, variance_fraction),
            _copy_claim(a))


def headline(a: Analysis, detail: bool = True) -> str:
    """The sentence at the top of the report: did transfer speed up learning at all? With
    `detail`, each transfer configuration's intervals follow."""
    transfer = _transfer(a)
    if not transfer:
        return ("No transfer configuration could be compared with bootstrap (no complete runs of "
                "one side), so this report cannot say whether transfer speeds up learning.")
    items = "; ".join(
        f"{c.label}: area difference {_num(a.comparisons[c.name].area_difference)}"
        + (f", AUC ratio {_num(a.comparisons[c.name].auc_ratio, 2)}"
           if a.comparisons[c.name].auc_ratio is not None else "")
        + "".join(f", speed-up at {s.threshold:.0%} competence {_pct(s.episodes)}"
                  for s in a.comparisons[c.name].speedups if s.threshold == 0.25)
        for c in transfer)
    beats = [c.label for c in transfer if a.comparisons[c.name].area_difference.low > 0]
    if not beats:
        return ("**In our setting transfer did not speed up learning:** no transfer configuration "
                "has a larger area under its mean reward curve than bootstrap with 95% confidence"
                + (f" ({items})." if detail else "."))
    return (f"**Transfer sped up learning in our setting** for {len(beats)} of {len(transfer)} "
            f"transfer configurations ({', '.join(beats)}: area under the mean reward curve above "
            f"bootstrap's with 95% confidence)." + (f" All: {items}." if detail else ""))


# ------------------------------------------------------------------------------ outputs
FIGURES = ("fig6_mean_reward.png", "fig7_seeds.png", "fig8_std.png")


def _finite(values: np.ndarray) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in np.asarray(values, dtype=float).ravel()]


def metrics_json(exp: Experiment, a: Analysis, claims: tuple[Claim, ...], resamples: int,
                 variance_fraction: float) -> dict:
    """Every number of the report, machine-readable (NaN written as null)."""
    configs = {}
    for c in exp.configurations:
        entry: dict = {"label": c.label, "kind": c.kind, "transfer_period": c.transfer_period,
                       "paper_transfer_period": c.paper_transfer_period,
                       "transfer_belief": c.transfer_belief,
                       "seeds": [r.seed for r in exp.runs.get(c.name, ())],
                       "episodes_per_run": [len(r.returns) for r in exp.runs.get(c.name, ())],
                       "frames_per_run": [float(r.frames[-1]) for r in exp.runs.get(c.name, ())]}
        if c.name in a.runsets:
            rs = a.runsets[c.name]
            entry |= {"final_performance": a.finals[c.name].as_dict(),
                      "std_across_seeds": a.spreads[c.name].as_dict(),
                      "per_seed": {"first_block": _finite(rs.first_block), "final": _finite(rs.final),
                                   "times": {str(th): {"episodes": _finite(t.episodes),
                                                       "frames": _finite(t.frames),
                                                       "censored": t.censored.tolist()}
                                             for th, t in rs.times.items()}}}
        if c.name in a.comparisons:
            cmp = a.comparisons[c.name]
            entry["vs_bootstrap"] = {
                "jumpstart": cmp.jumpstart.as_dict(), "area_difference": cmp.area_difference.as_dict(),
                "auc_ratio": None if cmp.auc_ratio is None else cmp.auc_ratio.as_dict(),
                "probability_of_improvement": cmp.probability_of_improvement.as_dict(),
                "speedups": {str(s.threshold): {"episodes": s.episodes.as_dict(),
                                                "frames": s.frames.as_dict(), "censored": s.censored,
                                                "censored_bootstrap": s.censored_bootstrap}
                             for s in cmp.speedups}}
        configs[c.name] = entry
    return {"profile": exp.profile, "frame_scale": exp.frame_scale, "seeds": list(exp.seeds),
            "levels": None if a.levels is None else {"random_return": a.levels[0],
                                                     "expert_return": a.levels[1]},
            "block": a.block, "block_requested": a.block_requested,
            "aligned_episodes": a.aligned_episodes, "smoothing_factor": 0.9,
            "variance_fraction": variance_fraction, "variance_points": a.variance_stop,
            "bootstrap_resamples": resamples, "confidence_level": 0.95,
            "configurations": configs,
            "curves": {name: {"seeds": list(cs.seeds), "mean": _finite(cs.mean), "low": _finite(cs.low),
                              "high": _finite(cs.high), "std": _finite(cs.std),
                              "runs": [_finite(r) for r in cs.runs]} for name, cs in a.curves.items()},
            "headline": headline(a),
            "claims": [{"number": k.number, "claim": k.claim, "paper": k.paper, "ours": k.ours,
                        "verdict": k.verdict, "rule": k.rule,
                        "values": {n: i.as_dict() for n, i in k.values.items()}} for k in claims],
            "missing": list(exp.missing), "notes": list(a.notes)}


def _definitions(a: Analysis, resamples: int, variance_fraction: float) -> str:
    b = a.block
    return f"""\
- **Alignment.** Runs have a fixed frame budget, so they finish different numbers of episodes.
  Every run is truncated to the fewest episodes of any complete run, **{a.aligned_episodes}
  episodes** here ({a.aligned_episodes // b} blocks of {b}); all curves, areas, time to threshold
  and final performances use this common range.
- **Curve of one run.** Total reward per episode, averaged in blocks of **{b} episodes** (x axis
  in units of {b} episodes), then exponentially smoothed with damping factor 0.9:
  s₀ = x₀, sₜ = 0.9·sₜ₋₁ + 0.1·xₜ.
- **Mean curve and band.** Mean over seeds of the smoothed curves; the 95% band is a percentile
  bootstrap over seeds (seeds resampled with replacement, {resamples} resamples, seeded Generator), per x.
- **Competence** c = (smoothed return − random_return) / (expert_return − random_return): 0 at
  the uniform-random policy's mean return on the target task, 1 at the greedy expert's.
- **Jumpstart.** Mean return over the first block ({b} episodes), configuration minus bootstrap.
- **Time to threshold** (25%, 50%, 75% competence): episodes elapsed at the end of the first block
  whose smoothed competence reaches the threshold, and the cumulative frames at that episode. A
  run that never reaches it is *censored*: its time is the end of the aligned range, a lower bound.
- **Speed-up** = 1 − mean t_config / mean t_bootstrap (0.5 = 50% faster, negative = slower).
  Censored configuration runs make it look larger, censored bootstrap runs smaller.
- **AUC ratio** = area under (config mean curve − random_return) / the same for bootstrap, over
  the aligned range. **Area difference** = mean over x of config mean curve minus bootstrap's
  (in return; needs no levels).
- **Final performance.** Mean raw return over the last 10% of the aligned episodes of a run.
- **Probability of improvement** = P(X > Y), X a random seed's final performance of the
  configuration and Y of bootstrap, ties counting ½.
- **Variance.** Standard deviation across seeds (ddof 1) of the smoothed curves, averaged over the
  first {variance_fraction:.0%} of the aligned range (x < {a.variance_stop}) as its
  pre-convergence part (the paper averages t from 0 to 200 of its 500).
- **Intervals.** 95% percentile bootstrap over seeds; for differences and ratios between two
  configurations the seeds of each side are resampled independently (runs are not paired).
- **Transfer "beats" bootstrap** when its area difference's interval lies above 0.
"""


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows]) + "\n"


def expert_lines(expert: Mapping | None) -> list[str]:  # type: ignore[type-arg]
    """The expert's provenance and held-out greedy success, for "What was run"."""
    if not expert:
        return []
    where = (f"the best point of its source run's evaluation curve ({expert['selected_at_frame']:,}"
             f" frames, {expert['selection_success_rate']:.0%} there)"
             if "selected_at_frame" in expert else "a given checkpoint")
    tasks = "; ".join(
        f"{task} {expert[task]['success_rate']:.0%} [{expert[task]['ci95'][0]:.0%}, "
        f"{expert[task]['ci95'][1]:.0%}]" for task in ("source", "target") if task in expert)
    return [f"- expert: {where}; greedy success on {expert['episodes']} held-out layouts per task "
            f"(95% Wilson intervals): {tasks}"]


def report_markdown(exp: Experiment, a: Analysis, claims: tuple[Claim, ...], resamples: int,
                    variance_fraction: float) -> str:
    """The text of REPORT.md."""
    runs = exp.runs
    out = ["# Liu & Jin, transfer RL for collision avoidance: reproducing Figs. 6–8\n", headline(a),
           ""]
    out += [f"> Note: {n}\n" for n in a.notes]
    levels = ("absent" if exp.levels is None else
              f"random policy {exp.levels[0]:.1f}, expert {exp.levels[1]:.1f} (mean return on the "
              f"target task)")
    out += ["## What was run\n",
            f"- profile **{exp.profile}**, frame scale **{exp.frame_scale}** (our frame budgets "
            f"and transfer periods are the paper's × this factor)",
            f"- seeds {', '.join(map(str, exp.seeds))}; levels: {levels}",
            *expert_lines(exp.expert_eval),
            f"- block size {a.block} episodes (requested {a.block_requested}); aligned range "
            f"{a.aligned_episodes} episodes\n"]
    rows = []
    for c in exp.configurations:
        rr = runs.get(c.name, ())
        eps = [len(r.returns) for r in rr]
        rows.append([c.label, c.kind] + (["—" if v is None else str(v) for v in
                                          (c.transfer_period, c.paper_transfer_period,
                                           c.transfer_belief)] + [
                     f"{len(rr)}/{len(exp.seeds)}",
                     f"{min(eps)}–{max(eps)}" if eps else "—",
                     f"{min(r.frames[-1] for r in rr):.0f}–{max(r.frames[-1] for r in rr):.0f}"
                     if rr else "—"]))
    out.append(_table(["configuration", "kind", "T_tran ours [frames]", "T_tran paper [frames]",
                       "transfer belief", "complete runs", "episodes per run", "frames per run"],
                      rows))
    out += ["## Definitions\n", _definitions(a, resamples, variance_fraction)]
    out += ["## Figures\n", "![Fig. 6: mean smoothed total reward](fig6_mean_reward.png)\n",
            "![Fig. 7: per-seed curves per transfer period](fig7_seeds.png)\n",
            "![Fig. 8: standard deviation across seeds](fig8_std.png)\n"]
    out.append("## Metrics\n\nAgainst bootstrap, 95% bootstrap intervals over seeds; returns in "
               "total reward per episode.\n")
    rows = []
    for c in a.present:
        cmp = a.comparisons.get(c.name)
        rows.append([c.label, str(len(runs[c.name])),
                     _num(cmp.jumpstart) if cmp else "—", _num(cmp.area_difference) if cmp else "—",
                     _num(cmp.auc_ratio, 2) if cmp and cmp.auc_ratio else "—",
                     _num(a.finals[c.name]), _num(cmp.probability_of_improvement, 2) if cmp else "—",
                     _num(a.spreads[c.name])])
    out.append(_table(["configuration", "runs", "jumpstart", "area difference", "AUC ratio",
                       "final performance", "P(improvement)", "std across seeds"], rows))
    rows = []
    for c in a.present:
        cmp = a.comparisons.get(c.name)
        for th, t in a.runsets[c.name].times.items():
            sp = next((s for s in cmp.speedups if s.threshold == th), None) if cmp else None
            bound = "≥ " if t.censored.any() else ""
            rows.append([c.label, f"{th:.0%}", f"{bound}{t.episodes.mean():.0f}",
                         f"{bound}{t.frames.mean():.0f}", f"{int(t.censored.sum())}/{len(t.censored)}",
                         _pct(sp.episodes) if sp else "—", _pct(sp.frames) if sp else "—"])
    if rows:
        out += ["Time to competence threshold (mean over seeds; ≥ marks a lower bound from "
                "censored runs):\n",
                _table(["configuration", "competence", "time [episodes]", "time [frames]",
                        "censored", "speed-up (episodes)", "speed-up (frames)"], rows)]
    else:
        out.append("Time to threshold is not computed (no usable levels).\n")
    out += ["## Claims of the paper\n",
            _table(["#", "claim", "paper", "ours (95% CI)", "verdict", "decision rule"],
                   [[str(k.number), k.claim, k.paper, k.ours, f"**{k.verdict}**", k.rule]
                    for k in claims])]
    out += ["## Missing runs\n", "\n".join(f"- {m}" for m in exp.missing) if exp.missing
            else "None: every listed run is complete.", ""]
    tally = {v: sum(k.verdict == v for k in claims)
             for v in ("reproduced", "not reproduced", "inconclusive")}
    seeds = sorted({len(runs[c.name]) for c in a.present}) or [0]
    seed_text = str(seeds[0]) if seeds[0] == seeds[-1] else f"{seeds[0]}–{seeds[-1]}"
    scale = ("the frame scale is not given, so how our transfer periods relate to the paper's "
             "is unknown." if exp.frame_scale is None else
             f"transfer periods and budgets are the paper's scaled by {exp.frame_scale}, so "
             f"\"150k\" means {PERIODS[0] * exp.frame_scale:.0f} frames here.")
    out += ["## Summary\n",
            f"{headline(a, detail=False)} Of the paper's five claims, {tally['reproduced']} reproduced, "
            f"{tally['not reproduced']} not reproduced and {tally['inconclusive']} inconclusive. "
            f"Caveats: {seed_text} seeds per configuration (the paper used 10), and a "
            f"percentile bootstrap over so few seeds gives intervals that are, if anything, too "
            f"narrow; claims 1–2 take the fastest of the transfer configurations, a choice that "
            f"favours the paper; {scale}\n"]
    return "\n".join(out)


def write_report(exp_dir: Path, block: int = 100, *, resamples: int = 2000, seed: int = 0,
                 variance_fraction: float = 2 / 3) -> Path:
    """Write the three figures, metrics.json and REPORT.md into `exp_dir`; returns REPORT.md.

    `block` episodes make one curve point (shrunk if that leaves fewer than 5 points);
    `resamples` bootstrap resamples per interval, drawn from a Generator seeded with `seed`;
    `variance_fraction` of the aligned range is averaged for the variance claim.
    """
    exp_dir = Path(exp_dir)
    exp = load_experiment(exp_dir)
    rng = np.random.default_rng(seed)
    a = analyse(exp, block, rng, resamples, variance_fraction)
    claims = evaluate_claims(a, rng, resamples, variance_fraction)
    by_kind = {k: [a.curves[c.name] for c in a.present if c.kind == k and c.name in a.curves]
               for k in ("transfer", "copy_expert", "bootstrap")}
    ordered = by_kind["transfer"] + by_kind["copy_expert"] + by_kind["bootstrap"]
    figures.fig6_mean_reward(ordered, a.block, exp_dir / FIGURES[0], a.levels)
    figures.fig7_seeds(by_kind["transfer"], by_kind["copy_expert"] + by_kind["bootstrap"],
                       a.block, exp_dir / FIGURES[1])
    figures.fig8_std(ordered, a.block, exp_dir / FIGURES[2], a.variance_stop)
    metrics = metrics_json(exp, a, claims, resamples, variance_fraction)
    (exp_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    path = exp_dir / "REPORT.md"
    path.write_text(report_markdown(exp, a, claims, resamples, variance_fraction))
    return path
