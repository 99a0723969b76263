"""The report end to end on synthetic experiment directories: figures, metrics.json, REPORT.md.

Learning curves are logistic in the frame count, from the random policy's level towards a
plateau, with per-episode noise and a per-seed jitter of the midpoint; greedy success follows the
same logistic. The data are seeded, so every verdict below is deterministic.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from experiment.analysis.load import load_experiment
from experiment.report.write import ReportRefused, complete_runs, write_report

RANDOM, PLATEAU = -905.3, 120.4
BUDGET = 20_000  # [frames]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CONFIGS = [("bootstrap", "bootstrap", "bootstrap", None),
           ("copy_expert", "copy expert", "copy_expert", None),
           ("transfer_150k", "T_tran 150k", "transfer", 150_000),
           ("transfer_300k", "T_tran 300k", "transfer", 300_000),
           ("transfer_700k", "T_tran 700k", "transfer", 700_000),
           ("transfer_1m", "T_tran 1M", "transfer", 1_000_000)]
# midpoints of the learning curves [frames]: transfer is clearly faster than bootstrap, copy
# expert in between; 150k < 300k < 700k > 1M in speed
FAST = {"bootstrap": 9_000.0, "copy_expert": 6_000.0, "transfer_150k": 3_000.0,
        "transfer_300k": 2_600.0, "transfer_700k": 2_200.0, "transfer_1m": 2_800.0}
SEEDS = tuple(range(10))


def write_run(run_dir: Path, rng: np.random.Generator, midpoint: float, done: bool = True,
              evaluated: bool = True) -> None:
    """One run's episodes.jsonl, eval.jsonl (and DONE): a noisy logistic learning curve."""
    run_dir.mkdir(parents=True)
    mid = midpoint + rng.normal(0.0, 300.0)
    frames, lines = 0, []
    while True:
        length = int(rng.integers(15, 60))
        if frames + length > BUDGET:
            break
        frames += length
        level = 1.0 / (1.0 + np.exp(-(frames - mid) / 800.0))
        ret = float(RANDOM + level * (PLATEAU - RANDOM) + rng.normal(0.0, 80.0))
        lines.append(json.dumps({"episode": len(lines), "return": ret, "length": length,
                                 "outcome": "goal" if ret > -400 else "collision",
                                 "frames": frames}))
    (run_dir / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    if evaluated:
        points = [json.dumps({"frame": f, "success_rate": float(np.clip(
            1.0 / (1.0 + np.exp(-(f - mid) / 800.0)) + rng.normal(0, 0.05), 0, 1))})
            for f in range(BUDGET // 50, BUDGET + 1, BUDGET // 50)]
        (run_dir / "eval.jsonl").write_text("\n".join(points) + "\n")
    if done:
        (run_dir / "DONE").write_text("{}\n")


def make_experiment(root: Path, midpoints: dict[str, float], seeds: tuple[int, ...] = SEEDS,
                    same_data: bool = False, levels: bool = True) -> Path:
    """A second-edition experiment directory; with `same_data` every configuration gets
    identical runs."""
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
            write_run(root / "runs" / "target" / name / f"seed_{seed}",
                      np.random.default_rng(key), midpoints[name])
    task = {"task": "target", "role": "main", "seeds": list(seeds),
            "configurations": [c["name"] for c in configs]}
    if levels:
        task["levels"] = {"random_return": RANDOM, "straight_success_rate": 0.5,
                          "random_success_rate": 0.05}
    spec = {"edition": 2, "profile": "quick", "frame_scale": 0.02, "budget_frames": BUDGET,
            "configurations": configs, "tasks": [task], "command": "python launch.py test",
            "machine": {"cpu": {"model_name": "Test CPU", "vendor": "TestVendor"},
                        "blas": {"corename": "Haswell"}, "numpy": {"simd": ["X86_V3"]}},
            "experts": [{"name": "expert_0", "seed": 0, "checkpoint": "e0",
                         "eval": {"episodes": 300, "layout_seed": 3,
                                  "source": {"success_rate": 1.0, "ci95": [0.99, 1.0]},
                                  "target": {"success_rate": 0.8, "ci95": [0.75, 0.85]}}},
                        {"name": "expert_1", "seed": 1, "checkpoint": "e1",
                         "eval": {"episodes": 300, "layout_seed": 3,
                                  "source": {"success_rate": 0.9, "ci95": [0.86, 0.93]},
                                  "target": {"success_rate": 0.6, "ci95": [0.54, 0.65]}}}]}
    (root / "experiment.json").write_text(json.dumps(spec))
    return root


def claim(metrics: dict, key: str) -> dict:  # type: ignore[type-arg]
    return next(c for c in metrics["tasks"]["target"]["claims"] if c["key"] == key)


FAST_ARGS = {"resamples": 300, "sims": 300, "variance_sims": 20}
NUMBERS_ONLY = {**FAST_ARGS, "draw_figures": False}  # where no figure is looked at


@pytest.fixture(scope="module")
def fast_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    exp = make_experiment(tmp_path_factory.mktemp("fast"), FAST)
    path = write_report(exp, **FAST_ARGS)
    return exp, path.read_text()


def test_figures_are_valid_pngs(fast_report: tuple[Path, str]) -> None:
    exp, report = fast_report
    for name in ("fig6_mean_reward.png", "fig7_seeds.png", "fig8_std.png"):
        data = (exp / name).read_bytes()
        assert data[:8] == PNG_MAGIC
        assert len(data) > 20_000, name  # a drawn figure, not an empty canvas
        height, width = mpimg.imread(exp / name).shape[:2]
        assert width >= 800 and height >= 500, (name, width, height)
        assert f"]({name})" in report


def test_the_rules_come_before_the_numbers_and_state_their_error_rates(fast_report) -> None:
    _, report = fast_report
    rules = report.index("## How the verdicts are decided")
    assert rules < report.index("## In one paragraph") < report.index("### Claims")
    assert report.index("### Claims") < report.index("### Every configuration")
    assert "**10 seeds, a family of 10 tests** (the target task;" in report
    assert "false positive" in report and "power" in report
    assert "first edition's variance rule" in report
    assert "target: 10 primary tests" in report and "up to 40%" in report
    assert "Made by `python launch.py test`" in report
    assert ("Computed on Test CPU (TestVendor), OpenBLAS kernels Haswell, numpy SIMD X86_V3; "
            "byte-identical reruns need the same kernel set") in report


def test_clear_effects_are_reproduced_in_direction_with_sizes_apart(fast_report) -> None:
    exp, report = fast_report
    metrics = json.loads((exp / "metrics.json").read_text())
    for key in ("1", "2", "5", "6a", "6b"):
        assert claim(metrics, key)["verdict"] == "direction reproduced", key
        assert claim(metrics, key)["p_holm"] < 0.05
    # 10 seeds all in one direction: the exact sign-flip p is 2 / 2^10
    assert claim(metrics, "5")["p"] == pytest.approx(2 / 1024)
    # speed-ups are sized against the paper's figures, separately from the direction
    speed = claim(metrics, "1")
    assert speed["estimate"]["low"] > 0.5 and "larger than the paper's 50%" in speed["size"]
    # 150k < 300k < 700k > 1M by construction
    for key in ("3a", "3b", "3c"):
        assert claim(metrics, key)["estimate"]["estimate"] > 0, key
    # secondary rows exist per period and are not adjusted
    rows = [c for c in metrics["tasks"]["target"]["claims"] if not c["primary"]]
    assert {c["key"] for c in rows} >= {"1·150k", "1·1M", "6a·700k", "6b·300k"}
    assert all(c["p_holm"] == c["p"] for c in rows)
    assert "**direction reproduced**" in report


def test_a_run_is_read_over_its_whole_budget_at_the_papers_resolution(fast_report) -> None:
    exp, _ = fast_report
    metrics = json.loads((exp / "metrics.json").read_text())
    assert metrics["blocks"] == 50 and metrics["points"] == 500 and metrics["smoothing"] == 0.9
    curves = metrics["tasks"]["target"]["curves"]["bootstrap"]
    assert len(curves["returns_blocks"]) == 10 and all(len(r) == 50 for r in curves["returns_blocks"])
    # no truncation: the last block of every run holds its last episodes (near the plateau)
    assert np.mean([r[-1] for r in curves["returns_blocks"]]) > 0
    assert all(len(r) == 50 for r in curves["greedy_success"])


def test_identical_configurations_decide_nothing(tmp_path: Path) -> None:
    exp = make_experiment(tmp_path, {name: 5_000.0 for name in FAST}, same_data=True)
    write_report(exp, **NUMBERS_ONLY)
    metrics = json.loads((exp / "metrics.json").read_text())
    for c in metrics["tasks"]["target"]["claims"]:
        assert c["verdict"] == "inconclusive", c["key"]


def test_censored_bootstrap_makes_the_speed_up_a_lower_bound(tmp_path: Path) -> None:
    slow = {**FAST, "bootstrap": 60_000.0}  # bootstrap never reaches 75% within the budget
    exp = make_experiment(tmp_path, slow)
    report = write_report(exp, **NUMBERS_ONLY).read_text()
    metrics = json.loads((exp / "metrics.json").read_text())
    speed = claim(metrics, "2")
    assert speed["bound"] == "at least"
    assert "at least" in speed["size"] and "censored 10/10" in speed["note"]
    assert "at least +" in report


def test_missing_runs_are_listed_not_fatal(tmp_path: Path) -> None:
    exp = make_experiment(tmp_path, FAST, seeds=(0, 1, 2))
    runs = exp / "runs" / "target"
    (runs / "transfer_300k" / "seed_1" / "DONE").unlink()
    (runs / "copy_expert" / "seed_0" / "episodes.jsonl").unlink()
    bad = runs / "transfer_1m" / "seed_0" / "episodes.jsonl"
    bad.write_text(bad.read_text() + "{not json\n")
    write_run(runs / "bootstrap" / "seed_7", np.random.default_rng(7), 100.0)
    loaded = load_experiment(exp)
    target = loaded.main()
    assert target is not None
    assert len(target.runs["transfer_300k"]) == 2 and len(target.runs["copy_expert"]) == 2
    report = write_report(exp, **NUMBERS_ONLY).read_text()
    missing = report.split("## Missing runs")[1]
    assert "target/transfer_300k seed 1: DONE marker absent" in missing
    assert "target/copy_expert seed 0: episodes.jsonl missing" in missing
    assert "target/transfer_1m seed 0: episodes.jsonl line" in missing
    assert "target/bootstrap seed_7: ignored" in missing
    assert json.loads((exp / "metrics.json").read_text())["missing"]
    # 3 seeds: the sign-flip test cannot reject, and the report says so
    assert "this seed count can never reject" in report


def test_no_levels_and_no_complete_run_still_write_a_report(tmp_path: Path) -> None:
    exp = make_experiment(tmp_path / "a", FAST, seeds=(0, 1), levels=False)
    report = write_report(exp, **NUMBERS_ONLY).read_text()
    assert "no random-policy level" in report
    metrics = json.loads((exp / "metrics.json").read_text())
    assert "not computable" in claim(metrics, "1")["note"]
    empty = make_experiment(tmp_path / "b", FAST, seeds=(0,))
    for done in empty.glob("runs/target/*/seed_0/DONE"):
        done.unlink()
    report = write_report(empty, **FAST_ARGS).read_text()
    assert "nothing could be compared" in report
    assert all((empty / n).is_file() for n in ("fig6_mean_reward.png", "fig7_seeds.png",
                                               "fig8_std.png", "metrics.json"))


def test_a_first_edition_directory_is_read_as_one_task(tmp_path: Path) -> None:
    exp = tmp_path / "old"
    for name, *_ in CONFIGS:
        for seed in (0, 1):
            write_run(exp / "runs" / name / f"seed_{seed}", np.random.default_rng([seed]),
                      FAST[name], evaluated=False)
    (exp / "experiment.json").write_text(json.dumps({
        "profile": "quick", "frame_scale": 0.02, "seeds": [0, 1],
        "configurations": [{"name": n, "label": lab, "kind": k,
                            **({"paper_transfer_period": p} if p else {})}
                           for n, lab, k, p in CONFIGS],
        "levels": {"random_return": RANDOM, "expert_return": PLATEAU}}))
    loaded = load_experiment(exp)
    assert [t.task for t in loaded.tasks] == ["target"]
    assert all(len(loaded.tasks[0].runs[n]) == 2 for n, *_ in CONFIGS)
    report = write_report(exp, **NUMBERS_ONLY).read_text()
    assert "### Claims" in report
    metrics = json.loads((exp / "metrics.json").read_text())
    assert claim(metrics, "6b")["note"] == "no evaluation points"


def test_the_report_command(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from launch import cli

    exp = make_experiment(tmp_path / "exp", FAST, seeds=(0, 1, 2))
    result = CliRunner().invoke(cli, ["report", str(exp), "--resamples", "100"])
    assert result.exit_code == 0, result.output
    assert f"report: {exp / 'REPORT.md'}" in result.output
    assert (exp / "REPORT.md").is_file() and (exp / "fig6_mean_reward.png").is_file()
    (tmp_path / "empty").mkdir()
    result = CliRunner().invoke(cli, ["report", str(tmp_path / "empty")])
    assert result.exit_code != 0 and "is" in result.output and "experiment.json" in result.output


def test_a_report_is_never_replaced_by_one_of_fewer_runs(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from launch import cli

    exp = make_experiment(tmp_path / "exp", FAST, seeds=(0, 1, 2))
    write_report(exp, **NUMBERS_ONLY)
    # a kept result directory: the experiment's files without its runs
    kept = tmp_path / "kept"
    kept.mkdir()
    for name in ("experiment.json", "metrics.json", "REPORT.md"):
        (kept / name).write_bytes((exp / name).read_bytes())
    before = (kept / "REPORT.md").read_text()
    result = CliRunner().invoke(cli, ["report", str(kept), "--resamples", "100"])
    assert result.exit_code == 1
    assert "is a report of 18 complete runs" in result.output and "gives 0" in result.output
    assert (kept / "REPORT.md").read_text() == before and not (kept / "fig6_mean_reward.png").exists()
    # --out writes elsewhere, and leaves the experiment directory as it was
    other = tmp_path / "elsewhere"
    metrics_before = (exp / "metrics.json").read_text()
    write_report(exp, **NUMBERS_ONLY, out_dir=other)
    assert (other / "REPORT.md").is_file() and (exp / "metrics.json").read_text() == metrics_before
    # ... with the experiment's manifest beside it (a kept result names its command and experts)
    assert (other / "experiment.json").read_bytes() == (exp / "experiment.json").read_bytes()
    # fewer runs than before is refused in the experiment directory too, unless forced
    for done in (exp / "runs" / "target" / "bootstrap").glob("seed_*/DONE"):
        done.unlink()
    with pytest.raises(ReportRefused, match="18 complete runs"):
        write_report(exp, **NUMBERS_ONLY)
    write_report(exp, **NUMBERS_ONLY, force=True)
    assert complete_runs(json.loads((exp / "metrics.json").read_text())) == 15
