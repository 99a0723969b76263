"""The third edition's pipeline on a tiny budget (issue 26): an expert, ε_T-greedy and copy expert
with matched exploration on the crowd task, each beside its frozen twin, then the report.

A frozen twin's weights never change, and its episodes are its arm's own until the arm's first
update reaches the game; the matched copy expert explores at ε(t)·(1 − p(t))."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiment.design.config import load_config, quick_profile, with_overrides
from experiment.design.plan import ExperimentProfile
from experiment.experiment import run_experiment
from experiment.runs.evaluator import weights_digest
from experiment.design.plan import Configuration
from experiment.report.write import write_report
from protocol.checkpoint import load_weights

# Frame scale 0.0004: a target run has 1,720 frames, learning from frame 300, ε annealed by
# frame 400, T_tran 1M over 400 frames; the games refresh their weights every 100 frames with
# the weights of 100 frames before, so the first update (frame 300) acts from frame 400 on.
LEARNING_STARTS, FIRST_ACTED = 300, 400
TWINS = ExperimentProfile(
    "twins", 0.0004, 2, with_overrides(quick_profile(), **{
        "total_frames": 1_500, "learner.learning_starts": LEARNING_STARTS,
        "acting.weight_period": 100, "acting.weight_lag": 100, "eval.final_episodes": 5,
        "eval.period": 500, "eval.episodes": 5}), "numpy-dqn", experts=1, eval_points=5,
    configs=(Configuration("copy_matched_1m", "copy expert, ε matched to 1M", "copy_matched",
                           None, 1_000_000, 0.9, 3),
             Configuration("transfer_1m", "T_tran 1M", "transfer", None, 1_000_000, 0.9, 3)),
    main_task="crowd", twins=True)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    exp_dir = tmp_path_factory.mktemp("twins") / "exp"
    assert run_experiment(exp_dir, TWINS, parallel=2, progress=False) == []
    return exp_dir


def _episodes(run: Path) -> list[dict]:  # type: ignore[type-arg]
    return [json.loads(line) for line in (run / "episodes.jsonl").open()]


def test_a_frozen_twins_weights_never_change_and_its_episodes_are_its_arms_until_it_learns(study):
    expert = study / "experts" / "expert_0" / "checkpoints" / "best.safetensors"
    start = weights_digest(load_weights(expert)[1])
    for arm in ("copy_matched_1m", "transfer_1m"):
        for seed in (0, 1):
            learns = study / "runs" / "crowd" / arm / f"seed_{seed}"
            twin = study / "runs" / "crowd" / f"{arm}_frozen" / f"seed_{seed}"
            assert load_config(twin / "config.json").learner.learning_starts > 1_720
            assert json.loads((twin / "learner_summary.json").read_text())["updates"] == 0
            assert json.loads((learns / "learner_summary.json").read_text())["updates"] > 0
            points = [json.loads(line) for line in (twin / "eval.jsonl").open()]
            assert len(points) == 5 and {p["weights_sha256"] for p in points} == {start}
            assert len({p["success_rate"] for p in points}) == 1  # the same layouts each time
            assert weights_digest(load_weights(twin / "checkpoints" / "final.safetensors")[1]) \
                == start
            assert weights_digest(load_weights(learns / "checkpoints" / "final.safetensors")[1]) \
                != start
            # Until the arm's first update reaches its game, the two played the same episodes.
            mine, its = _episodes(twin), _episodes(learns)
            early = [e for e in its if e["frames"] <= FIRST_ACTED]
            assert early and mine[:len(early)] == early


def test_the_matched_copy_expert_explores_at_epsilon_times_one_minus_p(study):
    run = study / "runs" / "crowd" / "copy_matched_1m" / "seed_0"
    acting = load_config(run / "config.json").acting
    assert not acting.transfer.enabled and acting.explore_matched.transfer_period == 400
    first = _episodes(run)[0]
    rates = [acting.explore_rate(t) for t in range(first["frames"] - first["length"],
                                                    first["frames"])]
    assert min(rates) - 1e-6 <= first["epsilon"] <= max(rates) + 1e-6 and rates[0] == \
        pytest.approx(0.1)  # ε 1 × (1 − β0 0.9) at frame 0
    assert first["branches"]["transfer"] == 0


def test_the_report_leads_with_the_student_alone_and_its_twins(study):
    path = write_report(study, resamples=200, sims=50, variance_sims=20, draw_figures=False)
    text = path.read_text()
    assert text.index("## The answer, in 4 lines") < text.index("## How the verdicts")  # 1 control
    assert "What learning adds over the frozen twin" in text and "Collapse rate" in text
    assert "### The student alone: crowd" in text and "includes the expert's actions" in text
    student = json.loads((study / "metrics.json").read_text())["tasks"]["crowd"]["student"]
    assert set(student["arms"]) == set(student["twins"]) == {"copy_matched_1m", "transfer_1m"}
    families = {c["key"]: c["family"] for c in student["comparisons"]}
    assert families == {"P1": "primary", "P2": "primary", "L1": "learning", "L2": "learning",
                        "S1": "secondary", "R1": "secondary", "T1": "secondary"}  # and net of
    # the twins, and the time past the teacher
    # A twin's greedy success is the same at every point (its network never changes and the
    # evaluator plays the same layouts at each): its final equals its after-window mean and its
    # last-20% change is 0, seed by seed.
    for twin in student["twins"].values():
        assert twin["final"] == pytest.approx(twin["after"], abs=1e-12)
        assert twin["change_last_20"] == pytest.approx([0.0, 0.0], abs=1e-12)
        assert not any(twin["collapsed"])
