"""Why a learner holds: the action gap along its greedy paths.

``python launch.py bench gaps runs/s2/numpy-base runs/s2/numpy-nstep3 --out gaps.png`` plays the
final weights (``checkpoints/final.safetensors``) of every complete run ``s<seed>/`` in each
directory greedily on the evaluation layouts of its config, and records at every step the gap
between the best and the second-best action's Q value (scaled reward units, as the network
outputs them). A small gap is what one Adam step can reorder: since every episode starts the
same way, one reordering near the start flips all layouts at once (README, "Learning that
holds"). Printed per directory: the median gap over all steps, at the start state, and the
share of steps whose gap is below 0.01; and how close the successful greedy paths pass to an
obstacle or wall (the shortest ray reading of the episode). The figure has the distributions of
both, one line a directory.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiment.design.config import load_config
from experiment.runs.evaluate import play_episodes
from experiment.design.plan import DONE
from game.env import CollisionAvoidanceEnv
from game.policy import greedy
from protocol.checkpoint import load_weights
from protocol.models import check_params, forward

SMALL_GAP = 0.01  # [scaled reward] below it, a gap is within a few Adam steps' noise


def run_gaps(run_dir: Path, episodes: int | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(every step's gap, each episode's first-step gap, each successful episode's closest
    approach to an obstacle or wall) of the run's final weights; the approach is the shortest
    ray reading, a share of the window's diagonal (``game/rays.py``)."""
    config = load_config(run_dir / "config.json")
    arch, params, _ = load_weights(run_dir / "checkpoints" / "final.safetensors")
    check_params(arch, params)
    gaps: list[float] = []
    starts: list[float] = []
    nearest: list[float] = []  # each step's shortest ray reading (the closest surface)
    clearances: list[float] = []

    def act(observation: np.ndarray) -> tuple[int, float]:
        nearest.append(float(observation[:config.env.n_rays].min()))
        q = forward(arch, params, observation[None])[0]
        top = np.sort(q)
        gaps.append(float(top[-1] - top[-2]))
        action = greedy(q)
        return action, float(q[action])

    env = CollisionAvoidanceEnv(config.env.task, "rays", n_rays=config.env.n_rays)
    for episode in play_episodes(env, act, episodes or config.eval.episodes,
                                 config.eval.layout_seed):
        starts.append(gaps[len(gaps) - len(episode.actions)])  # its first step: the start state
        if episode.info["outcome"] == "goal":  # the closest approach of a successful episode
            clearances.append(min(nearest[len(nearest) - len(episode.actions):]))
    return np.array(gaps), np.array(starts), np.array(clearances)


def main(dirs: list[Path], out: Path | None, episodes: int | None = None) -> dict[str, dict]:
    results = {}
    for folder in dirs:
        runs = sorted(d for d in folder.glob("s*") if (d / DONE).is_file())
        if not runs:
            raise ValueError(f"{folder}: no complete run (s<seed>/ with {DONE})")
        steps, starts, clear = zip(*(run_gaps(run, episodes) for run in runs))
        all_steps, all_starts = np.concatenate(steps), np.concatenate(starts)
        all_clear = np.concatenate(clear)
        results[str(folder)] = {
            "runs": len(runs), "steps": int(all_steps.size),
            "median_gap": float(np.median(all_steps)),
            "median_start_gap": float(np.median(all_starts)),
            "share_below_small": float((all_steps < SMALL_GAP).mean()),
            "per_run_median": [float(np.median(s)) for s in steps], "gaps": all_steps,
            "median_clearance": float(np.median(all_clear)) if all_clear.size else None,
            "clearances": all_clear}
        r = results[str(folder)]
        print(f"{folder}: {r['runs']} runs, {r['steps']:,} greedy steps; median gap "
              f"{r['median_gap']:.4f}, at the start {r['median_start_gap']:.4f}; steps with a gap "
              f"< {SMALL_GAP}: {r['share_below_small']:.1%}; per run "
              + ", ".join(f"{m:.4f}" for m in r["per_run_median"]) + "; closest approach of a "
              f"successful episode: median {r['median_clearance'] or float('nan'):.4f} of the "
              f"diagonal over {all_clear.size} episodes", flush=True)
    if out is not None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10.5, 4.0))
        for name, r in results.items():
            gaps = np.sort(np.maximum(r["gaps"], 1e-6))
            ax.plot(gaps, np.arange(1, gaps.size + 1) / gaps.size,
                    label=f"{Path(name).name} (median {r['median_gap']:.3f})")
            clear = np.sort(r["clearances"])
            if clear.size:
                ax2.plot(clear, np.arange(1, clear.size + 1) / clear.size,
                         label=f"{Path(name).name} (median {r['median_clearance']:.3f})")
        ax.axvline(SMALL_GAP, color="grey", linestyle=":", linewidth=1)
        ax.set_xscale("log")
        ax.set_xlabel("gap between the best two actions' Q values (scaled reward units)")
        ax.set_ylabel("share of greedy steps at or below")
        ax.set_title("Action gaps along greedy paths, final weights", fontsize=10)
        ax2.set_xlabel("closest approach to an obstacle or wall (share of the diagonal)")
        ax2.set_ylabel("share of successful episodes at or below")
        ax2.set_title("How close the greedy paths pass", fontsize=10)
        for a in (ax, ax2):
            a.legend(fontsize=8, loc="upper left")
            a.grid(alpha=0.3)
        fig.tight_layout()
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=130)
        print(f"figure: {out}")
    return results
