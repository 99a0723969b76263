"""A tiny experiment end to end: the expert, 6 configurations x 2 seeds, resume, the report."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from experiment.config import quick_profile, with_overrides
from experiment.experiment import ExperimentProfile, run_experiment

TINY = ExperimentProfile("tiny", 0.001, 2, with_overrides(quick_profile(), **{
    "total_frames": 1_500, "learner.learning_starts": 300, "acting.weight_period": 100,
    "acting.weight_lag": 100, "acting.send_batch": 50, "eval.final_episodes": 5,
    "eval.period": 500, "eval.episodes": 5}))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    exp_dir = tmp_path_factory.mktemp("exp") / "tiny"
    assert run_experiment(exp_dir, TINY, parallel=2, progress=False) == []
    return exp_dir


def test_every_run_is_complete_with_its_branches(tiny):
    manifest = json.loads((tiny / "experiment.json").read_text())
    assert [c["name"] for c in manifest["configurations"]] == [
        "bootstrap", "copy_expert", "transfer_150k", "transfer_300k", "transfer_700k", "transfer_1m"]
    assert set(manifest["levels"]) >= {"random_return", "expert_return"}
    # The expert is the source run's best evaluation point, reported on held-out layouts.
    expert = manifest["expert_eval"]
    assert manifest["expert"].endswith("expert/checkpoints/best.safetensors")
    assert expert["selected_at_frame"] in (500, 1_000, 1_500)
    points = [json.loads(line) for line in (tiny / "expert" / "eval.jsonl").open()]
    assert [p["frame"] for p in points] == [500, 1_000, 1_500]
    assert expert["layout_seed"] != json.loads((tiny / "expert" / "config.json").read_text())[
        "config"]["eval"]["layout_seed"]
    for task in ("source", "target"):
        low, high = expert[task]["ci95"]
        assert 0.0 <= low <= expert[task]["success_rate"] <= high <= 1.0
    for configuration in manifest["configurations"]:
        for seed in (0, 1):
            run = tiny / "runs" / configuration["name"] / f"seed_{seed}"
            assert (run / "DONE").is_file()
            frames = [json.loads(line)["frame"] for line in (run / "eval.jsonl").open()]
            total = json.loads((run / "learner_summary.json").read_text())["frames"]
            # every 500 frames, and the run's last frame (when it is not a multiple)
            assert frames == list(range(500, total + 1, 500)) + ([total] if total % 500 else [])
            assert not (run / "state").exists()  # a complete run's learner states are pruned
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
    victim = tiny / "runs" / "copy_expert" / "seed_1"
    before = (victim / "episodes.jsonl").read_text()
    (victim / "DONE").unlink()
    (victim / "episodes.jsonl").write_text("half a line")
    assert run_experiment(tiny, TINY, parallel=2, progress=False) == []
    assert (victim / "DONE").is_file()
    assert (victim / "episodes.jsonl").read_text() == before  # the same run, bit for bit


def test_print_commands_lists_one_train_command_per_run_not_yet_complete(tiny, tmp_path, capsys):
    fresh = tmp_path / "fresh"
    run_experiment(fresh, TINY, parallel=2, print_commands=True, progress=False)
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 13  # the expert first, then 6 configurations x 2 seeds
    assert all(line.startswith("python launch.py train --config ") for line in lines)
    assert "expert/config.json" in lines[0]
    assert not list(fresh.glob("**/DONE"))  # nothing was trained
    run_experiment(tiny, TINY, parallel=2, print_commands=True, progress=False)
    assert capsys.readouterr().out.strip() == ""  # all complete


def test_report_has_every_figure_and_table(tiny):
    from experiment.report import write_report

    report = write_report(tiny, block=5, resamples=200)
    text = report.read_text()
    for figure in ("fig6_mean_reward.png", "fig7_seeds.png", "fig8_std.png"):
        path = tiny / figure
        assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert figure in text
    assert "jumpstart" in text.lower() and "claim" in text.lower()
    assert json.loads((tiny / "metrics.json").read_text())


def test_a_run_whose_learner_dies_is_reported_the_others_go_on_and_a_rerun_redoes_it(tiny):
    import signal
    import subprocess
    import threading

    victim, other = (tiny / "runs" / name / "seed_0" for name in ("bootstrap", "transfer_1m"))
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
    assert result["failed"] == ["bootstrap/seed_0"]
    assert "learner process exited with code -9" in (victim / "train.log").read_text()
    assert (other / "DONE").is_file() and not (victim / "DONE").exists()  # the other went on
    assert run_experiment(tiny, TINY, parallel=2, progress=False) == []  # resumed: redone
    assert (victim / "DONE").is_file()
