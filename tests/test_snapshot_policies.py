"""bench snapshots: the ensemble of one snapshot is the newest weights, the best-so-far curve
plays the evaluator's best point on held-out layouts, and a missing snapshot is named."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.snapshot_policies import main, run_curves
from experiment.config import quick_profile, save_config, with_overrides
from experiment.evaluate import play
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
