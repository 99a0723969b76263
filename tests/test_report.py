"""The report end to end on synthetic experiment directories: figures, metrics.json, REPORT.md.

Learning curves are logistic in the episode index, from the random policy's level towards the
expert's, with per-episode noise and a per-seed jitter of the midpoint; the data are seeded.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from experiment.report import load_experiment, write_report

RANDOM, EXPERT = -905.3, 120.4
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CONFIGS = [("bootstrap", "bootstrap", "bootstrap", None),
           ("copy_expert", "copy expert", "copy_expert", None),
           ("transfer_150k", "T_tran 150k", "transfer", 150_000),
           ("transfer_300k", "T_tran 300k", "transfer", 300_000),
           ("transfer_700k", "T_tran 700k", "transfer", 700_000),
           ("transfer_1m", "T_tran 1M", "transfer", 1_000_000)]
FAST = {"bootstrap": 260.0, "copy_expert": 180.0, "transfer_150k": 110.0,
        "transfer_300k": 90.0, "transfer_700k": 70.0, "transfer_1m": 95.0}  # midpoints [episodes]


def write_run(run_dir: Path, rng: np.random.Generator, midpoint: float, done: bool = True) -> None:
    """One run's episodes.jsonl (and DONE): a noisy logistic learning curve."""
    run_dir.mkdir(parents=True)
    episodes = 500 + int(rng.integers(0, 60))  # fixed frame budgets: episode counts differ
    mid = midpoint + rng.normal(0.0, 12.0)
    frames = 0
    lines = []
    for e in range(episodes):
        level = RANDOM + 0.95 * (EXPERT - RANDOM) / (1.0 + np.exp(-(e - mid) / 25.0))
        length = int(rng.integers(15, 60))
        frames += length
        ret = float(level + rng.normal(0.0, 80.0))
        lines.append(json.dumps({"episode": e, "return": ret, "length": length,
                                 "outcome": "goal" if ret > 0 else "collision",
                                 "collided_with": None if ret > 0 else "obstacle",
                                 "epsilon": 0.5, "frames": frames,
                                 "branches": {"exploit": length, "explore": 0, "transfer": 0}}))
    (run_dir / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    if done:
        (run_dir / "DONE").write_text("{}\n")


def make_experiment(root: Path, midpoints: dict[str, float], seeds: tuple[int, ...] = (0, 1, 2),
                    same_data: bool = False, levels: bool = True) -> Path:
    """An experiment directory; with `same_data` every configuration gets identical runs."""
    configs = []
    for name, label, kind, period in CONFIGS:
        entry = {"name": name, "label": label, "kind": kind}
        if period:
            entry |= {"transfer_period": period // 50, "paper_transfer_period": period,
                      "transfer_belief": 0.9}
        configs.append(entry)
        for seed in seeds:
            # Same data: the Generator depends on the seed only, not on the configuration.
            key = [seed] if same_data else [seed, len(configs)]
            write_run(root / "runs" / name / f"seed_{seed}", np.random.default_rng(key),
                      midpoints[name])
    spec = {"profile": "quick", "frame_scale": 0.02, "seeds": list(seeds),
            "configurations": configs}
    if levels:
        spec["levels"] = {"random_return": RANDOM, "expert_return": EXPERT}
    (root / "experiment.json").write_text(json.dumps(spec))
    return root


def claim_row(report: str, number: int) -> str:
    return next(line for line in report.splitlines() if line.startswith(f"| {number} |"))


@pytest.fixture(scope="module")
def fast_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    exp = make_experiment(tmp_path_factory.mktemp("fast"), FAST)
    path = write_report(exp, block=10, resamples=500)
    return exp, path.read_text()


def test_figures_are_valid_pngs(fast_report: tuple[Path, str]) -> None:
    exp, _ = fast_report
    for name in ("fig6_mean_reward.png", "fig7_seeds.png", "fig8_std.png"):
        data = (exp / name).read_bytes()
        assert data[:8] == PNG_MAGIC
        assert len(data) > 20_000, name  # a drawn figure, not an empty canvas
        height, width = mpimg.imread(exp / name).shape[:2]
        assert width >= 800 and height >= 500, (name, width, height)


def test_report_has_tables_and_reproduces_the_clear_speed_up(fast_report: tuple[Path, str]) -> None:
    exp, report = fast_report
    for heading in ("## What was run", "## Definitions", "## Metrics", "## Claims of the paper",
                    "## Missing runs", "## Summary"):
        assert heading in report
    assert "| configuration | runs | jumpstart |" in report
    assert "![Fig. 6: mean smoothed total reward](fig6_mean_reward.png)" in report
    assert "**Transfer sped up learning in our setting**" in report
    assert "did not speed up" not in report
    assert "**reproduced**" in claim_row(report, 1)
    assert "**reproduced**" in claim_row(report, 5)  # copy expert's midpoint is clearly earlier
    assert "**reproduced**" in claim_row(report, 3)  # 150k < 300k < 700k > 1M by construction
    metrics = json.loads((exp / "metrics.json").read_text())
    speed = metrics["configurations"]["transfer_700k"]["vs_bootstrap"]["speedups"]["0.25"]
    assert speed["episodes"]["low"] > 0.25
    assert metrics["claims"][0]["verdict"] == "reproduced"
    assert metrics["aligned_episodes"] == 10 * (metrics["aligned_episodes"] // 10)
    shortest = min(n for c in metrics["configurations"].values() for n in c["episodes_per_run"])
    assert metrics["aligned_episodes"] == shortest // 10 * 10
    assert "None: every listed run is complete." in report


def test_identical_transfer_did_not_speed_up(tmp_path: Path) -> None:
    exp = make_experiment(tmp_path, {name: 200.0 for name in FAST}, same_data=True)
    report = write_report(exp, block=10, resamples=500).read_text()
    top = report.split("## What was run")[0]
    assert "In our setting transfer did not speed up learning:" in top
    assert "**reproduced**" not in claim_row(report, 1)
    assert "**reproduced**" not in claim_row(report, 5)


def test_missing_runs_are_listed_not_fatal(tmp_path: Path) -> None:
    exp = make_experiment(tmp_path, FAST, seeds=(0, 1))
    (exp / "runs" / "transfer_300k" / "seed_1" / "DONE").unlink()
    (exp / "runs" / "copy_expert" / "seed_0" / "episodes.jsonl").unlink()
    bad = exp / "runs" / "transfer_1m" / "seed_0" / "episodes.jsonl"
    bad.write_text(bad.read_text() + "{not json\n")
    write_run(exp / "runs" / "bootstrap" / "seed_7", np.random.default_rng(7), 100.0)
    loaded = load_experiment(exp)
    assert len(loaded.runs["transfer_300k"]) == 1 and len(loaded.runs["copy_expert"]) == 1
    report = write_report(exp, block=10, resamples=200).read_text()
    missing = report.split("## Missing runs")[1].split("## Summary")[0]
    assert "transfer_300k seed 1: DONE marker absent" in missing
    assert "copy_expert seed 0: episodes.jsonl missing" in missing
    assert "transfer_1m seed 0: episodes.jsonl line" in missing
    assert "bootstrap seed_7: ignored" in missing
    assert json.loads((exp / "metrics.json").read_text())["missing"]


def test_small_block_degrades_and_no_levels_says_so(tmp_path: Path) -> None:
    exp = make_experiment(tmp_path, FAST, seeds=(0, 1), levels=False)
    report = write_report(exp, block=200, resamples=200).read_text()
    assert "block size 200 gives only 2 points" in report
    assert "experiment.json gives no levels" in report
    assert "not computable (no levels)" in claim_row(report, 1)
    metrics = json.loads((exp / "metrics.json").read_text())
    assert metrics["block"] == metrics["aligned_episodes"] // 5
    assert metrics["configurations"]["copy_expert"]["vs_bootstrap"]["auc_ratio"] is None


def test_no_complete_run_still_writes_a_report(tmp_path: Path) -> None:
    exp = make_experiment(tmp_path, FAST, seeds=(0,))
    for done in exp.glob("runs/*/seed_0/DONE"):
        done.unlink()
    report = write_report(exp, block=10, resamples=100).read_text()
    assert "cannot say whether transfer speeds up learning" in report
    assert all((exp / n).is_file() for n in ("fig6_mean_reward.png", "fig7_seeds.png",
                                             "fig8_std.png", "metrics.json"))


def test_unusable_levels_are_reported_and_bad_block_rejected(tmp_path: Path) -> None:
    exp = make_experiment(tmp_path, FAST, seeds=(0, 1))
    spec = json.loads((exp / "experiment.json").read_text())
    spec["levels"] = {"random_return": 100.0, "expert_return": -100.0}
    (exp / "experiment.json").write_text(json.dumps(spec))
    report = write_report(exp, block=10, resamples=100).read_text()
    assert "levels are unusable" in report
    assert "Time to threshold is not computed" in report
    with pytest.raises(ValueError, match="block"):
        write_report(exp, block=0)
