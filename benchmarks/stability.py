"""Does learning hold? Train several seeds and read their evaluation curves (issue 11's targets).

``python launch.py bench stability --seeds 10 --frames 60000 --backend numpy-dqn`` trains seeds 0..9
of the quick profile, one ``train`` after another, into ``OUT/s<seed>/`` (complete runs are kept and
skipped when rerun), then prints for each seed the evaluator's greedy success at 20k, 40k and 60k
frames, the lowest point from ``hold_from`` frames on and the share of those points at or above
``level``, the frame of its collapse (``experiment.analysis.holding``: it reached 50% and later fell
to 10% or below) and its lowest point after its first 90%; over the seeds, the collapse count, the
late points at 90% or more, the mean and lowest late points; then the two targets:

* every point from 40,000 to 60,000 frames at >= 90%, in at least 9 of 10 seeds (60k runs);
* >= 90% at >= 90% of the points after 40,000 frames, in at least 4 of 5 seeds (longer runs).

``--set KEY=VALUE`` (repeatable; VALUE is JSON, else a string) changes a config field by its
dotted path, e.g. ``--set learner.dqn.al_alpha=0`` to measure the settings of an earlier profile.
``--no-train`` only reads the curves already in OUT.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from experiment.design.config import (
    RunConfig, from_dict, quick_profile, save_config, to_dict, with_overrides,
)
from experiment.design.plan import DONE
from experiment.runs.evaluator import EVAL_LOG, read_points
from experiment.analysis.holding import COLLAPSE_HIGH, COLLAPSE_LOW, HOLD_LEVEL, holding, over_seeds
from experiment.runs.run import ROOT

MARKS = (20_000, 40_000, 60_000)


def parse_sets(sets: tuple[str, ...]) -> dict[str, object]:
    out: dict[str, object] = {}
    for item in sets:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out


def train_seeds(out: Path, seeds: list[int], frames: int, backend: str,
                overrides: dict[str, object]) -> None:
    for seed in seeds:
        run_dir = out / f"s{seed}"
        if (run_dir / DONE).is_file():
            continue
        config = with_overrides(quick_profile(), seed=seed, total_frames=frames,
                                **{"eval.final_episodes": 0, **overrides})
        # Through JSON and back: a --set 0 for a float field becomes 0.0, as config.json reads it
        config = from_dict(RunConfig, to_dict(config))
        run_dir.mkdir(parents=True, exist_ok=True)
        save_config(config, run_dir / "config.json")
        started = time.monotonic()
        with (run_dir / "train.log").open("w") as log:
            code = subprocess.call([sys.executable, str(ROOT / "launch.py"), "train", "--config",
                                    str(run_dir / "config.json"), "--run-dir", str(run_dir),
                                    "--backend", backend, "--device", "cpu", "--no-progress"],
                                   cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        print(f"  seed {seed}: exit {code} in {time.monotonic() - started:.0f} s", flush=True)


def summarise(out: Path, level: float = HOLD_LEVEL, hold_from: int = 40_000,
              hold_to: int | None = None) -> dict[str, object]:
    """The table and the targets' counts for the runs in ``out`` (``s<seed>/eval.jsonl``), with
    each run's collapse (``experiment.analysis.holding``) and the lowest point after its first 90%.
    """
    rows, figures, late = [], [], []
    for run_dir in sorted(out.glob("s*"), key=lambda p: int(p.name[1:]) if p.name[1:].isdigit()
                          else -1):
        curve = read_points(run_dir / EVAL_LOG)
        points = {p["frame"]: p["success_rate"] for p in curve}
        if not points or not (run_dir / DONE).is_file():
            if run_dir.is_dir():
                print(f"  {run_dir.name}: incomplete, not counted")
            continue
        held = [v for f, v in points.items() if f >= hold_from and (hold_to is None or f <= hold_to)]
        fig = holding(curve, hold_from, hold_to)
        figures.append(fig)
        late += held
        rows.append({"seed": run_dir.name, "marks": {m: points.get(m) for m in MARKS},
                     "last_frame": max(points), "held_min": min(held) if held else None,
                     "held_share": sum(v >= level for v in held) / len(held) if held else None,
                     "held_points": len(held), "held_mean": fig.late_mean,
                     "collapse_frame": fig.collapse_frame,
                     "lowest_after_hold": fig.lowest_after_hold})
    print(f"{'seed':>5} | " + " | ".join(f"{m // 1000}k" for m in MARKS) +
          f" | min from {hold_from // 1000}k | share >= {level:.0%} | points | collapse at"
          f" | lowest after first {level:.0%}")
    for r in rows:
        marks = " | ".join("  -  " if r["marks"][m] is None else f"{r['marks'][m]:.2f}"
                           for m in MARKS)
        collapse = "-" if r["collapse_frame"] is None else f"{r['collapse_frame']:,}"
        lowest = "-" if r["lowest_after_hold"] is None else f"{r['lowest_after_hold']:.2f}"
        print(f"{r['seed']:>5} | {marks} | {r['held_min']:.2f}       | {r['held_share']:.2f}"
              f"          | {r['held_points']:>6} | {collapse:>11} | {lowest}")
    for m in MARKS:
        values = [r["marks"][m] for r in rows if r["marks"][m] is not None]
        if values:
            print(f"  at {m // 1000}k: median {statistics.median(values):.2f}, mean "
                  f"{sum(values) / len(values):.2f}, seeds >= {level:.0%}: "
                  f"{sum(v >= level for v in values)} of {len(values)}")
    every = sum(r["held_min"] is not None and r["held_min"] >= level for r in rows)
    mostly = sum(r["held_share"] is not None and r["held_share"] >= 0.9 for r in rows)
    seeds = over_seeds(figures)
    print(f"  every point from {hold_from // 1000}k at >= {level:.0%}: {every} of {len(rows)} seeds")
    print(f"  >= 90% of the points from {hold_from // 1000}k at >= {level:.0%}: {mostly} of "
          f"{len(rows)} seeds")
    if rows:
        print(f"  late points >= {level:.0%}: {sum(v >= level for v in late)} of {len(late)}; "
              f"mean late {seeds['late_mean']:.2f}; lowest late point: mean "
              f"{seeds['late_min_mean']:.2f}, worst {seeds['late_min_worst']:.2f}")
        after = seeds["lowest_after_hold_mean"]
        print(f"  collapses (>= {COLLAPSE_HIGH:.0%}, later <= {COLLAPSE_LOW:.0%}): "
              f"{seeds['collapses']} of {len(rows)} runs; lowest point after the first "
              f"{level:.0%}: mean " + ("-" if after is None else f"{after:.2f}") +
              f" over the {seeds['reached_hold']} runs that reached it")
    return {"rows": rows, "every": every, "mostly": mostly, "late_points": len(late),
            "late_points_held": sum(v >= level for v in late), **seeds}


def main(out: Path, seeds: int, frames: int, backend: str, sets: tuple[str, ...],
         train: bool = True, seed_from: int = 0) -> dict[str, object]:
    overrides = parse_sets(sets)
    if train:
        print(f"stability: {seeds} seeds from {seed_from} x {frames:,} frames, {backend}, into "
              f"{out}" + (f", with {overrides}" if overrides else ""), flush=True)
        train_seeds(out, list(range(seed_from, seed_from + seeds)), frames, backend, overrides)
    result = summarise(out, hold_to=60_000 if frames <= 60_000 else None)
    if not train:
        return result
    # Beside the runs: the figures and the command's settings (kept results copy this file)
    (out / "summary.json").write_text(json.dumps(
        {"seeds": seeds, "frames": frames, "backend": backend, "set": list(sets), **result},
        indent=1, default=str) + "\n")
    return result
