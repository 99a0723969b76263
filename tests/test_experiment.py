"""A tiny experiment end to end: two experts, 6 configurations x 2 seeds on the target task and
2 x 1 on the clutter task, resume, the report."""

from __future__ import annotations

import dataclasses

import json
import os
import time
from pathlib import Path

import pytest

from experiment.design.config import quick_profile, with_overrides
from experiment.design.plan import ExperimentProfile, TargetTask, budget
from experiment.experiment import run_experiment
from protocol.provenance import MACHINE_FILE, describe, kernel_set

# Frame scale 0.0004: each target run has 1,720 frames (learning from frame 300, ε annealed by
# frame 400, every T_tran of 60 .. 400 frames within the run), 5 evaluation points.
TINY = ExperimentProfile("tiny", 0.0004, 2, with_overrides(quick_profile(), **{
    "total_frames": 1_500, "learner.learning_starts": 300, "acting.weight_period": 100,
    "acting.weight_lag": 100, "acting.send_batch": 50, "eval.final_episodes": 5,
    "eval.period": 500, "eval.episodes": 5}), "numpy-dqn", experts=2,
    sensitivity=(TargetTask("clutter", "sensitivity", 1, ("bootstrap", "transfer_1m")),),
    eval_points=5)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    exp_dir = tmp_path_factory.mktemp("exp") / "tiny"
    assert run_experiment(exp_dir, TINY, parallel=2, progress=False) == []
    return exp_dir


def test_every_run_is_complete_with_its_branches(tiny):
    manifest = json.loads((tiny / "experiment.json").read_text())
    assert [c["name"] for c in manifest["configurations"]] == [
        "bootstrap", "copy_expert", "transfer_150k", "transfer_300k", "transfer_700k", "transfer_1m"]
    assert [(t["task"], t["role"], t["seeds"], t["configurations"]) for t in manifest["tasks"]] == [
        ("target", "main", [0, 1], [c["name"] for c in manifest["configurations"]]),
        ("clutter", "sensitivity", [0], ["bootstrap", "transfer_1m"])]
    for task in manifest["tasks"]:
        levels = task["levels"]
        assert 0.0 <= levels["straight_success_rate"] <= 1.0 and levels["random_return"] < 0
    # Straight ahead solves about half of the target task's layouts and few of clutter's.
    straight = {t["task"]: t["levels"]["straight_success_rate"] for t in manifest["tasks"]}
    assert straight["target"] > 0.3 > straight["clutter"]
    assert manifest["source_levels"]["straight_success_rate"] < 0.1  # the obstacle is in the way
    assert manifest["command"] == "" and manifest["expert_of_seed"] == "seed % 2"
    # The machine and kernels: the experiment process's in its manifest, each learner's in its run.
    assert kernel_set(manifest["machine"]) == kernel_set(describe())
    machine = json.loads((tiny / "experts" / "expert_0" / MACHINE_FILE).read_text())
    assert kernel_set(machine["learners"][0]) == kernel_set(describe())
    # Each expert is its source run's best evaluation point, reported on held-out layouts; the
    # manifest's paths are relative to the experiment directory.
    assert [e["checkpoint"] for e in manifest["experts"]] == [
        f"experts/expert_{k}/checkpoints/best.safetensors" for k in (0, 1)]
    for k, entry in enumerate(manifest["experts"]):
        expert, run = entry["eval"], tiny / "experts" / f"expert_{k}"
        assert json.loads((run / "config.json").read_text())["config"]["seed"] == k
        assert expert["selected_at_frame"] in (500, 1_000, 1_500)
        points = [json.loads(line) for line in (run / "eval.jsonl").open()]
        assert [p["frame"] for p in points] == [500, 1_000, 1_500]
        assert expert["layout_seed"] != json.loads((run / "config.json").read_text())[
            "config"]["eval"]["layout_seed"]
        for task in ("source", "target", "clutter"):
            low, high = expert[task]["ci95"]
            assert 0.0 <= low <= expert[task]["success_rate"] <= high <= 1.0
    assert manifest["experts"][0]["eval"]["weights_sha256"] != \
        manifest["experts"][1]["eval"]["weights_sha256"]
    for task in manifest["tasks"]:
        kinds = {c["name"]: c for c in manifest["configurations"]}
        for name in task["configurations"]:
            configuration = kinds[name]
            for seed in task["seeds"]:
                run = tiny / "runs" / task["task"] / name / f"seed_{seed}"
                assert (run / "DONE").is_file()
                config = json.loads((run / "config.json").read_text())["config"]
                assert config["env"]["task"] == task["task"]
                # seed s learns from expert s % 2
                if configuration["kind"] != "bootstrap":
                    assert config["learner"]["init_from"].endswith(
                        f"experts/expert_{seed % 2}/checkpoints/best.safetensors")
                frames = [json.loads(line)["frame"] for line in (run / "eval.jsonl").open()]
                total = json.loads((run / "learner_summary.json").read_text())["frames"]
                period = config["eval"]["period"]
                assert period == budget(TINY) // 5 and total == budget(TINY)
                # every period, and the run's last frame (when it is not a multiple)
                assert frames == list(range(period, total + 1, period)) + (
                    [total] if total % period else [])
                assert not (run / "state").exists()  # a complete run's states are pruned
                episodes = [json.loads(line) for line in (run / "episodes.jsonl").open()]
                transfer = sum(e["branches"]["transfer"] for e in episodes)
                if configuration["kind"] == "transfer":
                    # p1 = 0.9 (1 - t/T) integrates to 0.45 T transfer frames in expectation.
                    expected = 0.45 * configuration["transfer_period"]
                    assert 0.6 * expected < transfer < 1.4 * expected
                else:
                    assert transfer == 0


def test_rerun_skips_complete_runs_and_redoes_an_incomplete_one(tiny):
    started = time.monotonic()
    assert run_experiment(tiny, TINY, parallel=2, progress=False) == []
    spelled_otherwise = Path(os.path.relpath(tiny)) / "runs" / ".."  # the same directory
    assert run_experiment(spelled_otherwise, TINY, parallel=2, progress=False) == []
    assert time.monotonic() - started < 10  # nothing to train, either way
    victim = tiny / "runs" / "target" / "copy_expert" / "seed_1"
    before = (victim / "episodes.jsonl").read_text()
    (victim / "DONE").unlink()
    (victim / "episodes.jsonl").write_text("half a line")
    assert run_experiment(tiny, TINY, parallel=2, progress=False) == []
    assert (victim / "DONE").is_file()
    assert (victim / "episodes.jsonl").read_text() == before  # the same run, bit for bit


def test_print_commands_lists_one_train_command_per_run_not_yet_complete(tiny, tmp_path, capsys):
    fresh = tmp_path / "fresh"
    run_experiment(fresh, TINY, parallel=2, print_commands=True, progress=False)
    out = capsys.readouterr().out.strip().splitlines()
    lines = [line for line in out if not line.startswith("#")]
    assert len(lines) == 16  # the two experts first, then 6 configurations x 2 seeds and 2 x 1
    assert all(line.startswith("python launch.py train --config ") for line in lines)
    assert "experts/expert_0/config.json" in lines[0] and "experts/expert_1/config" in lines[1]
    # Marked: the experts must finish before the rest start; the report comes last.
    assert out[0].startswith("# 1. the experts") and out[3].startswith("# 2. the target runs")
    assert out[-1].startswith("# then: python launch.py report ")
    assert not list(fresh.glob("**/DONE"))  # nothing was trained
    run_experiment(tiny, TINY, parallel=2, print_commands=True, progress=False)
    assert capsys.readouterr().out.strip() == ""  # all complete


def test_report_has_every_figure_and_table(tiny):
    from experiment.report.write import write_report

    report = write_report(tiny, resamples=200, sims=200, variance_sims=10)
    text = report.read_text()
    for figure in ("fig6_mean_reward.png", "fig7_seeds.png", "fig8_std.png",
                   "fig6_mean_reward_clutter.png", "fig8_std_clutter.png"):
        path = tiny / figure
        assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert figure in text
    assert "## target task (main)" in text and "## clutter task (sensitivity)" in text
    metrics = json.loads((tiny / "metrics.json").read_text())
    assert set(metrics["tasks"]) == {"target", "clutter"}
    # the greedy curves come from the runs' evaluation points
    greedy = metrics["tasks"]["target"]["curves"]["bootstrap"]["greedy_success"]
    assert len(greedy) == 2 and all(v is not None for v in greedy[0][-10:])


def test_a_run_whose_learner_dies_is_reported_the_others_go_on_and_a_rerun_redoes_it(tiny):
    import signal
    import subprocess
    import threading

    victim, other = (tiny / "runs" / "target" / name / "seed_0"
                     for name in ("bootstrap", "transfer_1m"))
    for run in (victim, other):
        (run / "DONE").unlink()
    result: dict[str, list[str]] = {}
    thread = threading.Thread(target=lambda: result.update(
        failed=run_experiment(tiny, TINY, parallel=1, progress=False)))
    thread.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline:
        found = subprocess.run(["pgrep", "-f", f"launch.py learner .*{victim}/"],
                               capture_output=True, text=True).stdout.split()
        if found:
            killed = int(found[0])
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.02)
    thread.join(240)
    assert killed is not None and not thread.is_alive()
    assert result["failed"] == ["target/bootstrap/seed_0"]
    assert "learner process exited with code -9" in (victim / "train.log").read_text()
    assert (other / "DONE").is_file() and not (victim / "DONE").exists()  # the other went on
    assert run_experiment(tiny, TINY, parallel=2, progress=False) == []  # resumed: redone
    assert (victim / "DONE").is_file()


def test_the_quick_profile_plans_six_experts_twenty_seeds_and_frozen_twins(tmp_path):
    from experiment.design.plan import PROFILES, plan
    from experiment.experiment import expert_runs

    profile = PROFILES["quick"]
    experts = [r.run_dir / "checkpoints" / "best.safetensors"
               for r in expert_runs(tmp_path, profile)]
    assert [r.config.seed for r in expert_runs(tmp_path, profile)] == [0, 1, 2, 3, 4, 5]
    runs = plan(tmp_path, profile, profile.tasks(), experts, "expert")
    assert {r.config.env.task for r in runs} == {"crowd"} and len(runs) == 5 * 2 * 20
    # seed by seed: a stopped experiment leaves every arm (and twin) the same seeds
    assert [r.config.seed for r in runs[:10]] == [0] * 10 and runs[10].config.seed == 1
    for run in runs:
        assert run.config.total_frames == 64_500 and run.config.eval.period == 1_290
        if run.config.learner.init_from:  # seed s learns from expert s mod 6
            assert run.config.learner.init_from == str(experts[run.config.seed % 6])
    twins = {r.name: r for r in runs if r.name.split("/")[1].endswith("_frozen")}
    assert len(twins) == 100
    for name, twin in twins.items():  # the arm's config but for the learning start
        arm = next(r for r in runs if r.name == name.replace("_frozen", ""))
        assert twin.config.learner.learning_starts > twin.config.total_frames
        assert dataclasses.replace(twin.config, learner=arm.config.learner) == arm.config
    smoke = PROFILES["smoke"]
    assert smoke.experts == 1 and [t.task for t in smoke.tasks()] == ["crowd"]
    assert smoke.tasks()[0].seeds == 2 and smoke.twins


def test_the_pixels_profile_is_the_quick_question_on_pixels_with_the_papers_network(tmp_path):
    from experiment.design.plan import PROFILES, plan
    from experiment.experiment import expert_runs

    pixels, quick = PROFILES["pixels"], PROFILES["edition2"]  # the rays study it was paired with
    assert pixels.frame_scale == quick.frame_scale and pixels.backend == "torch-dqn"
    (expert,) = expert_runs(tmp_path, pixels)
    assert expert.config.env.obs == "pixels" and expert.config.total_frames == 60_000 and expert.config.acting.epsilon.anneal_frames == 100_000
    best = expert.run_dir / "checkpoints" / "best.safetensors"
    runs = plan(tmp_path, pixels, pixels.tasks(), [best], "expert")
    rays = {r.name: r.config for r in plan(tmp_path, quick, quick.tasks(3), [best] * 3, "expert")
            if r.config.env.task == "target"}
    assert len(runs) == 6 * 3 and {r.name for r in runs} == set(rays)
    for run in runs:  # the rays run's schedules exactly; only what is seen and the net differ
        config, twin = run.config, rays[run.name]
        assert config.env.obs == "pixels" and config.learner.dqn.network == "auto"
        assert config.total_frames == twin.total_frames == 64_500
        assert config.acting.epsilon == twin.acting.epsilon
        assert config.acting.transfer == twin.acting.transfer
        assert config.eval.period == twin.eval.period


def test_nothing_that_is_not_an_incomplete_runs_is_destroyed(tmp_path):
    from click.testing import CliRunner

    from experiment.design.plan import plan

    from experiment.runs.execute import ExperimentRefused, check_safe

    from experiment.experiment import expert_runs
    from launch import cli

    exp = tmp_path / "exp"
    runs = expert_runs(exp, TINY)
    runs += plan(exp, TINY, TINY.tasks(), [r.run_dir / "checkpoints" / "best.safetensors"
                                           for r in runs], "expert")
    check_safe(runs)  # nothing there yet: nothing to refuse
    # a user's file in a run directory
    notes = runs[0].run_dir / "notes.txt"
    notes.parent.mkdir(parents=True)
    notes.write_text("mine")
    (runs[0].run_dir / ".config.json.abc.tmp").write_text("")  # a run's own interrupted write
    with pytest.raises(ExperimentRefused, match="holds notes.txt, which no run writes"):
        check_safe(runs)
    notes.unlink()
    check_safe(runs)
    # a run complete under another backend: a rerun with this one would wipe it
    other = runs[3].run_dir
    other.mkdir(parents=True)
    (other / "DONE").write_text(json.dumps({"config_hash": "x", "backend": "torch-dqn"}))
    (other / "checkpoints").mkdir()
    (other / "checkpoints" / "final.safetensors").write_text("weights")
    with pytest.raises(ExperimentRefused, match="is complete with backend torch-dqn, not numpy-dqn"):
        check_safe(runs)
    # the command says so in one line and trains nothing
    (exp / "experts" / "expert_0" / "notes.txt").write_text("mine")
    result = CliRunner().invoke(cli, ["experiment", "--out", str(exp), "--no-progress",
                                      "--profile", "smoke"])
    assert result.exit_code == 1 and "not going on, to destroy nothing" in result.output
    assert (exp / "experts" / "expert_0" / "notes.txt").read_text() == "mine"
    assert (other / "checkpoints" / "final.safetensors").read_text() == "weights"
    assert not (exp / "experts" / "expert_0" / "episodes.jsonl").exists()


def test_the_time_left_is_projected_before_the_first_run_ends(tmp_path):
    """Before any run has ended, a running run's share of its frames gives the estimate."""
    from experiment.design.plan import Run
    from experiment.runs.execute import _projected

    config = with_overrides(TINY.base, total_frames=1_000)
    run = Run("a/seed_0", config, tmp_path / "a")
    run.run_dir.mkdir()
    started = time.monotonic() - 10.0
    assert _projected({"a": (run, None, started)}) != _projected({"a": (run, None, started)})  # NaN
    metrics = run.run_dir / "learner_metrics.jsonl"
    metrics.write_text(json.dumps({"frames": 100}) + "\n" + json.dumps({"frames": 500}) + "\n")
    assert 19.0 < _projected({"a": (run, None, started)}) < 21.0  # 10 s for half its frames
