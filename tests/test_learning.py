"""The top rung of the ladder: a real two-process ``train`` on a tiny budget must learn.

Rays, source task, seed 0, 15,000 frames with ε annealed over the first 5,000 (so that the last
training episodes show the policy the games act with, not exploration), an evaluation point every
2,500 frames of 20 greedy episodes. A learner that does not learn misses both thresholds: a sign
error in the TD target, or weights that never reach the game (both planted and checked by hand:
see the closing note of issue 11), leave greedy and training success near a random policy's
(about 5% of episodes reach the goal).
"""

from __future__ import annotations

import json

from experiment.config import quick_profile, with_overrides
from experiment.evaluator import EVAL_LOG, read_points
from experiment.run import train
from game.policy import EpsilonSchedule
from learner.metrics import read_episodes

TINY = {"seed": 0, "total_frames": 15_000, "acting.epsilon": EpsilonSchedule(1.0, 0.1, 5_000),
        "eval.period": 2_500, "eval.episodes": 20, "eval.final_episodes": 0}


def test_a_real_run_on_a_tiny_budget_learns_the_source_task(tmp_path):
    config = with_overrides(quick_profile(), **TINY)
    run_dir = tmp_path / "learn"
    train(config, run_dir, device="cpu", backend="numpy-dqn", progress=False,
          evaluate_after=False)
    points = read_points(run_dir / EVAL_LOG)
    assert [p["frame"] for p in points] == list(range(2_500, 15_001, 2_500))
    curve = [p["success_rate"] for p in points]
    episodes = read_episodes(run_dir / "episodes.jsonl")
    trained = sum(e["outcome"] == "goal" for e in episodes[-50:]) / 50
    print(f"evaluation curve: {curve}; training success, last 50 episodes: {trained:.2f}")
    assert max(curve) >= 0.8, curve  # greedy: the learner's weights drive to the goal
    assert curve[0] <= 0.3, curve  # ... which they did not before learning
    assert trained >= 0.5, trained  # the game acted with them: the weights reached it
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["frames"] == 15_000
