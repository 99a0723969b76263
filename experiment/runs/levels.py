"""What is reported beside the runs: each task's levels (a uniform-random policy, driving
straight ahead) and each expert's greedy success, on held-out layouts."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# Layouts for what is reported of the experts and of each task's levels: from a seed that
# neither training (small seeds, SeedSequence draws) nor the evaluator (EvalConfig.layout_seed,
# which chose the best checkpoint) uses, so the experts' figures are not those they were selected on.
HELD_OUT_LAYOUT_SEED = 3_000_000_019
STRAIGHT = 3  # action a4: full speed straight ahead


def scripted(task: str, n_rays: int, action: int | None, episodes: int = 300,
             seed: int = HELD_OUT_LAYOUT_SEED) -> dict[str, float]:
    """Success rate and mean return on ``task`` of a policy that always takes ``action``, or of a
    uniform-random one for ``None``."""
    from experiment.runs.evaluate import constant_policy, play_episodes, random_policy
    from game.env import CollisionAvoidanceEnv

    env = CollisionAvoidanceEnv(task, "rays", n_rays=n_rays)
    # The actions' stream is seeded as the layouts' is, but is a generator of its own.
    policy = random_policy(np.random.default_rng(seed)) if action is None \
        else constant_policy(action)
    returns, wins = [], 0
    for episode in play_episodes(env, policy, episodes, seed):
        returns.append(episode.episode_return)
        wins += episode.info["outcome"] == "goal"
    return {"success_rate": wins / episodes, "mean_return": float(np.mean(returns))}


def task_levels(task: str, n_rays: int, episodes: int = 300,
                seed: int = HELD_OUT_LAYOUT_SEED) -> dict[str, object]:
    """What a task asks, on held-out layouts: a uniform-random policy's success and return, and
    the share of layouts solved by driving straight ahead (the task's easy part)."""
    rnd, straight = (scripted(task, n_rays, a, episodes, seed) for a in (None, STRAIGHT))
    return {"random_return": rnd["mean_return"], "random_success_rate": rnd["success_rate"],
            "straight_success_rate": straight["success_rate"],
            "straight_return": straight["mean_return"], "episodes": episodes, "layout_seed": seed}


def expert_summary(expert: Path, n_rays: int, episodes: int = 300,
                   seed: int = HELD_OUT_LAYOUT_SEED,
                   tasks: tuple[str, ...] = ("source", "target")) -> dict[str, object]:
    """The expert's greedy success on each of ``tasks``, on held-out layouts, with 95% Wilson
    intervals; and, if it is a best checkpoint, the evaluation point it came from."""
    from experiment.runs.evaluate import check_fits, obs_mode_of, play, wilson_interval
    from experiment.runs.evaluator import weights_digest
    from protocol.checkpoint import load_weights

    arch, params, meta = load_weights(expert)
    check_fits(arch.in_shape, obs_mode_of(arch.name), n_rays, expert)
    summary: dict[str, object] = {"checkpoint": str(expert), "weights_sha256": weights_digest(params),
                                  "episodes": episodes, "layout_seed": seed}
    if "eval_frame" in meta:
        summary["selected_at_frame"] = int(meta["eval_frame"])
        summary["selection_success_rate"] = float(meta["eval_success_rate"])
    for task in tasks:
        result = play(arch, params, task, episodes, seed, n_rays)
        wins = int(result["outcomes"].get("goal", 0))
        low, high = wilson_interval(wins, episodes)
        summary[task] = {"success_rate": result["success_rate"], "ci95": [low, high],
                         "mean_return": result["mean_return"], "outcomes": result["outcomes"]}
    return summary


def expert_digest(checkpoint: Path) -> str:
    from experiment.runs.evaluator import weights_digest
    from protocol.checkpoint import load_weights

    return weights_digest(load_weights(checkpoint)[1])

