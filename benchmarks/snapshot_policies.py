"""Acting with snapshots instead of the newest weights, measured after the fact on kept runs.

``python launch.py bench snapshots --out runs/stability/numpy-ckpt`` reads runs trained by
``bench stability ... --set learner.checkpoint_period=2500`` (a weights file at every evaluation
point; writing them changes nothing of what is trained) and plays, at every point F:

* **latest**: the weights at F alone (what the evaluator scored; replayed here as a check);
* **ensemble of the last K**: the greedy action of the mean Q of the snapshots at F, F - 2,500,
  ..., K of them (fewer at the start), on the same evaluation layouts;
* **best so far**: the snapshot that the evaluator ranked best among the points up to F
  (``experiment.runs.evaluator.better``), and, for a fair comparison, the latest weights, both on
  *held-out* layouts (``eval.layout_seed`` + 1): the best point was chosen on the evaluation
  layouts, so scoring it there again would be biased upwards.

Each curve's figures (``experiment.analysis.holding``: late mean and lowest point, collapses) are
printed per run and over the runs, and written to ``OUT/snapshots.json``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from experiment.design.config import load_config
from experiment.runs.evaluate import play_episodes
from experiment.runs.evaluator import EVAL_LOG, better, read_points
from experiment.analysis.holding import Holding, holding, over_seeds
from experiment.design.plan import DONE
from game.env import CollisionAvoidanceEnv
from game.policy import greedy
from protocol.checkpoint import load_weights
from protocol.models import ArchSpec, check_params, forward

CURVES = ("latest", "ensemble", "latest_held_out", "best_so_far_held_out")


def mean_q_policy(arch: ArchSpec, nets: Sequence[Mapping[str, np.ndarray]]):  # type: ignore[no-untyped-def]
    """The greedy action of the mean of the networks' Q values (and that mean Q)."""
    for params in nets:
        check_params(arch, params)

    def act(observation: np.ndarray) -> tuple[int, float]:
        q = np.mean([forward(arch, p, observation[None])[0] for p in nets], axis=0)
        action = greedy(q)
        return action, float(q[action])

    return act


def success(arch: ArchSpec, nets: Sequence[Mapping[str, np.ndarray]], task: str, n_rays: int,
            episodes: int, seed: int) -> float:
    env = CollisionAvoidanceEnv(task, "rays", n_rays=n_rays)
    goals = sum(e.info["outcome"] == "goal"
                for e in play_episodes(env, mean_q_policy(arch, nets), episodes, seed))
    return goals / episodes


def run_curves(run_dir: Path, k: int) -> dict[str, list[dict]]:  # type: ignore[type-arg]
    """The four curves of one run, as lists of points (frame, success_rate)."""
    config = load_config(run_dir / "config.json")
    task, n_rays, episodes = config.env.task, config.env.n_rays, config.eval.episodes
    seed = config.eval.layout_seed
    points = read_points(run_dir / EVAL_LOG)
    nets, arch, best = [], None, None
    curves: dict[str, list[dict]] = {name: [] for name in CURVES}  # type: ignore[type-arg]
    by_frame = {}
    for point in points:
        frame = point["frame"]
        path = run_dir / "checkpoints" / f"frames_{frame:09d}.safetensors"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: train with --set learner.checkpoint_period="
                                    f"{config.eval.period} to keep a snapshot at every point")
        arch, params, _ = load_weights(path)
        by_frame[frame] = params
        nets = (nets + [params])[-k:]
        if better(point, best):
            best = point
        rows = {"latest": success(arch, nets[-1:], task, n_rays, episodes, seed),
                "ensemble": success(arch, nets, task, n_rays, episodes, seed),
                "latest_held_out": success(arch, nets[-1:], task, n_rays, episodes, seed + 1),
                "best_so_far_held_out": success(arch, [by_frame[best["frame"]]], task, n_rays,
                                                episodes, seed + 1)}
        if rows["latest"] != point["success_rate"]:
            raise RuntimeError(f"{run_dir} frame {frame}: replayed {rows['latest']} but the "
                               f"evaluator wrote {point['success_rate']}")
        for name, rate in rows.items():
            curves[name].append({"frame": frame, "success_rate": rate})
    return curves


def main(out: Path, k: int = 4, hold_from: int = 40_000,
         hold_to: int | None = 60_000) -> dict[str, object]:
    runs = sorted((d for d in out.glob("s*") if (d / DONE).is_file()),
                  key=lambda d: int(d.name[1:]) if d.name[1:].isdigit() else -1)
    if not runs:
        raise ValueError(f"{out}: no complete run (s<seed>/ with {DONE})")
    figures: dict[str, list[Holding]] = {name: [] for name in CURVES}
    table = {}
    print(f"snapshots: {len(runs)} runs in {out}, ensembles of the last {k}", flush=True)
    for run_dir in runs:
        curves = run_curves(run_dir, k)
        table[run_dir.name] = curves
        cells = []
        for name in CURVES:
            fig = holding(curves[name], hold_from, hold_to)
            figures[name].append(fig)
            cells.append(f"{name} {fig.late_mean:.2f}/{fig.late_min:.2f}"
                         f"{' collapse' if fig.collapsed else ''}")
        print(f"  {run_dir.name}: late mean/min: " + "; ".join(cells), flush=True)
    summary = {}
    for name in CURVES:
        seeds = over_seeds(figures[name])
        summary[name] = seeds
        print(f"  {name:>22}: mean late {seeds['late_mean']:.2f}, lowest late point mean "
              f"{seeds['late_min_mean']:.2f} (worst {seeds['late_min_worst']:.2f}), holding "
              f"{seeds['holding']} of {seeds['runs']}, collapses {seeds['collapses']}")
    (out / "snapshots.json").write_text(json.dumps({"k": k, "summary": summary,
                                                    "curves": table}, indent=1) + "\n")
    return summary
