"""The learning benches that read kept runs. bench snapshots: the ensemble of one snapshot is
the newest weights, the best-so-far curve plays the evaluator's best point on held-out layouts,
and a missing snapshot is named. bench gaps: the gaps of the greedy paths, checked by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.action_gaps import run_gaps
from benchmarks.snapshot_policies import main, run_curves
from experiment.design.config import quick_profile, save_config, with_overrides
from experiment.runs.evaluate import play
from game.config import env_spec
from protocol.checkpoint import save_weights
from protocol.messages import arch_for
from protocol.models import init_params


def fake_run(root, seed: int, frames=(2_500, 5_000, 7_500), episodes=4):
    config = with_overrides(quick_profile(), seed=seed, **{"eval.episodes": episodes})
    run = root / f"s{seed}"
    (run / "checkpoints").mkdir(parents=True)
    save_config(config, run / "config.json")
    arch = arch_for(env_spec(config.env), config.learner.dqn.hidden)
    with (run / "eval.jsonl").open("w") as log:
        for i, frame in enumerate(frames):
            params = init_params(arch, np.random.default_rng(100 * seed + i))
            save_weights(run / "checkpoints" / f"frames_{frame:09d}.safetensors", arch, params, {})
            result = play(arch, params, config.env.task, episodes, config.eval.layout_seed,
                          config.env.n_rays)
            log.write(json.dumps({"frame": frame, "success_rate": result["success_rate"],
                                  "mean_return": result["mean_return"]}) + "\n")
    (run / "DONE").write_text("{}")
    return run, arch, config


def test_curves_of_a_run(tmp_path) -> None:
    run, arch, config = fake_run(tmp_path, 0)
    one = run_curves(run, k=1)
    points = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    assert [p["success_rate"] for p in one["latest"]] == [p["success_rate"] for p in points]
    assert one["ensemble"] == one["latest"]  # an ensemble of one is the newest snapshot
    # the first point's best so far is that point itself: the same weights on held-out layouts
    assert one["best_so_far_held_out"][0] == one["latest_held_out"][0]
    summary = main(tmp_path, k=2, hold_from=0, hold_to=None)
    assert summary["latest"]["runs"] == 1
    assert json.loads((tmp_path / "snapshots.json").read_text())["k"] == 2


def test_a_run_without_snapshots_is_named(tmp_path) -> None:
    run, _, _ = fake_run(tmp_path, 1)
    (run / "checkpoints" / "frames_000005000.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="checkpoint_period"):
        run_curves(run, k=2)


def test_gaps_are_the_best_two_q_values_apart_along_the_greedy_path(tmp_path) -> None:
    run, arch, config = fake_run(tmp_path, 2, frames=(2_500,), episodes=3)
    final = run / "checkpoints" / "final.safetensors"
    (run / "checkpoints" / "frames_000002500.safetensors").rename(final)
    gaps, starts, clear = run_gaps(run)
    from experiment.runs.evaluate import play_episodes
    from game.env import CollisionAvoidanceEnv
    from protocol.checkpoint import load_weights
    from protocol.models import forward

    _, params, _ = load_weights(final)
    env = CollisionAvoidanceEnv(config.env.task, "rays", n_rays=config.env.n_rays)
    lengths = [len(e.actions) for e in play_episodes(
        env, lambda o: (int(np.argmax(forward(arch, params, o[None])[0])), None), 3,
        config.eval.layout_seed)]
    assert gaps.size == sum(lengths) and starts.size == 3 and (gaps >= 0).all()
    assert clear.size <= 3 and ((clear >= 0) & (clear <= 1)).all()
    env.reset(seed=config.eval.layout_seed)
    q = np.sort(forward(arch, params, env.reset(seed=config.eval.layout_seed)[0][None])[0])
    assert starts[0] == pytest.approx(q[-1] - q[-2]) == pytest.approx(gaps[0])
