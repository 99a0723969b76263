"""The top rung of the ladder: a real two-process ``train`` on a tiny budget must learn.

Rays, source task, 15,000 frames with ε annealed over the first 5,000 (so that the last
training episodes show the policy the games act with, not exploration), an evaluation point every
2,500 frames of 20 greedy episodes. A learner that does not learn misses both thresholds: a sign
error in the TD target, or weights that never reach the game (both planted and checked by hand:
see the closing note of issue 11), leave greedy and training success near a random policy's
(about 5% of episodes reach the goal).

Several seeds, not one tuned seed: the same seed takes another course on another CPU (BLAS picks
its kernels per CPU, so the last digits of every update differ and the runs diverge). Measured on
an Intel Xeon (AVX-512) with the quick profile's 3-step returns, seeds 0 to 4 at this budget:
best greedy points 1.00, 1.00, 1.00, 0.15 and 1.00, training success over the last 50 episodes
0.96, 0.78, 1.00, 0.04 and 1.00: about one seed in five does not learn in 15,000 frames. So the
seeds are tried in turn and the first that learns ends the test; it fails only if none of
``SEEDS`` does, which at one failing seed in five is 0.2^4 = 0.16% of healthy learners, and every
seed of a broken one.
"""

from __future__ import annotations

import json

import numpy as np

from experiment.design.config import quick_profile, with_overrides
from experiment.runs.evaluate import play
from experiment.runs.evaluator import EVAL_LOG, read_points
from experiment.runs.run import train
from game.config import env_spec
from game.policy import EpsilonSchedule
from learner.metrics import read_episodes
from protocol.messages import arch_for
from protocol.models import init_params

SEEDS = (0, 1, 2, 3)
TINY = {"total_frames": 15_000, "acting.epsilon": EpsilonSchedule(1.0, 0.1, 5_000),
        "eval.period": 2_500, "eval.episodes": 20, "eval.final_episodes": 0}


def learned(tmp_path, seed: int) -> tuple[bool, str]:  # type: ignore[no-untyped-def]
    config = with_overrides(quick_profile(), seed=seed, **TINY)
    run_dir = tmp_path / f"learn-s{seed}"
    train(config, run_dir, device="cpu", backend="numpy-dqn", progress=False,
          evaluate_after=False)
    points = read_points(run_dir / EVAL_LOG)
    assert [p["frame"] for p in points] == list(range(2_500, 15_001, 2_500))
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["frames"] == 15_000
    curve = [p["success_rate"] for p in points]
    episodes = read_episodes(run_dir / "episodes.jsonl")
    trained = sum(e["outcome"] == "goal" for e in episodes[-50:]) / 50
    # Before learning, the same seed's initial weights, greedy on the same layouts
    arch = arch_for(env_spec(config.env), config.learner.dqn.hidden)
    before = play(arch, init_params(arch, np.random.default_rng(seed)), config.env.task,
                  config.eval.episodes, config.eval.layout_seed, config.env.n_rays)
    said = (f"seed {seed}: initial weights {before['success_rate']:.2f}, evaluation curve "
            f"{curve}, training success over the last 50 episodes {trained:.2f}")
    print(said)
    # greedy: the learner's weights drive to the goal, which they did not before learning; and
    # the game acted with them: the weights reached it
    return max(curve) >= 0.8 and before["success_rate"] <= 0.3 and trained >= 0.5, said


def test_a_real_run_on_a_tiny_budget_learns_the_source_task(tmp_path):
    tried = []
    for seed in SEEDS:
        ok, said = learned(tmp_path, seed)
        tried.append(said)
        if ok:
            return
    raise AssertionError("no seed learned:\n" + "\n".join(tried))
