"""An ablation read across two kept results (``launch.py ablation``, issue 26 item 4): the
variant's arms against the base's, seed by seed, refused when a seed would not mean the same on
both sides."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from experiment.analysis.ablation import AblationRefused, ablation
from launch import cli

SEEDS = list(range(8))


def _result(path: Path, arms: dict[str, np.ndarray], *, experts=("aa", "bb"), window=500,
            budget=4_000, eval_points=50, layout_seed=7, seeds=SEEDS) -> Path:
    """A result directory as `report` writes it, with only what an ablation reads."""
    path.mkdir(parents=True)
    (path / "experiment.json").write_text(json.dumps({
        "budget_frames": budget, "frame_scale": 0.05, "backend": "numpy-dqn",
        "eval_points": eval_points, "expert_of_seed": f"seed % {len(experts)}",
        "experts": [{"name": f"expert_{i}", "eval": {"weights_sha256": d}}
                    for i, d in enumerate(experts)],
        "tasks": [{"task": "crowd", "role": "main",
                   "levels": {"layout_seed": layout_seed, "episodes": 300}}]}))
    student = {"window_frames": window, "after_blocks": 40, "arms": {
        name: {"label": name.replace("_", " "), "seeds": list(seeds),
               "final": [None if np.isnan(x) else x for x in v],
               "after": [None if np.isnan(x) else x - 0.01 for x in v],
               "collapsed": [False] * (len(seeds) - 1) + [True],
               "change_last_20": [0.01] * len(seeds)} for name, v in arms.items()}}
    (path / "metrics.json").write_text(json.dumps(
        {"tasks": {"crowd": {"role": "main", "student": student}}}))
    return path


def test_a_shift_in_every_seed_is_found_and_none_is_not(tmp_path):
    rng = np.random.default_rng(3)
    level = 0.8 + 0.05 * rng.normal(size=len(SEEDS))
    base = _result(tmp_path / "base", {"bootstrap": level, "copy": level})
    variant = _result(tmp_path / "variant", {
        "bootstrap_small": level - 0.2 - 0.01 * rng.random(len(SEEDS)),  # lower in every seed
        "copy_small": level + 0.02 * rng.normal(size=len(SEEDS))})  # noise around none
    a = ablation(base, variant, [("bootstrap", "bootstrap_small"), ("copy", "copy_small")],
                 np.random.default_rng(0), 500)
    verdicts = {c.what: c.verdict for c in a.comparisons}
    assert [c.key for c in a.comparisons] == ["A1", "A2", "A3", "A4"]
    assert verdicts["bootstrap small − bootstrap: final"] == "lower"
    assert verdicts["bootstrap small − bootstrap: after"] == "lower"
    assert verdicts["copy small − copy: final"].startswith("undecided")
    low = a.comparisons[0]
    assert low.test.estimate == pytest.approx(float(np.mean(
        a.pairs[0].variant.final - a.pairs[0].base.final)))
    assert low.test.interval.high < 0 and low.p_holm == pytest.approx(4 * low.test.p)  # smallest
    assert int(a.pairs[0].base.collapsed.sum()) == 1


@pytest.mark.parametrize("change, says", [
    ({"experts": ("aa", "cc")}, "seed 1 learned from different experts"),
    ({"window": 700}, "the longest transfer windows differ"),
    ({"budget": 8_000}, "differ in budget_frames"),
    ({"eval_points": 25}, "differ in eval_points"),
    ({"layout_seed": 8}, "its layout_seed is 7 against 8"),
])
def test_seeds_that_do_not_pair_are_refused_naming_why(tmp_path, change, says):
    level = np.full(len(SEEDS), 0.9)
    base = _result(tmp_path / "base", {"bootstrap": level})
    variant = _result(tmp_path / "variant", {"bootstrap": level}, **change)
    with pytest.raises(AblationRefused, match=says):
        ablation(base, variant, [("bootstrap", "bootstrap")], np.random.default_rng(0), 200)


def test_the_command_writes_the_table_and_refuses_in_one_line(tmp_path):
    level = np.linspace(0.7, 0.9, len(SEEDS))
    base = _result(tmp_path / "base", {"bootstrap": level})
    variant = _result(tmp_path / "variant", {"bootstrap_replay": level - 0.1})
    runner = CliRunner()
    done = runner.invoke(cli, ["ablation", str(base), str(variant),
                               "--pair", "bootstrap=bootstrap_replay", "--resamples", "200"])
    assert done.exit_code == 0, done.output
    text = (variant / "ABLATION.md").read_text()
    assert "bootstrap replay − bootstrap: final" in text and "**lower**" in text
    assert "Made by `python launch.py ablation" in text and "0/8" not in text and "1/8" in text
    wrong = runner.invoke(cli, ["ablation", str(base), str(variant), "--pair", "nope=bootstrap"])
    assert wrong.exit_code == 1
    assert "has no arm 'nope'" in wrong.output and wrong.output.count("\n") == 1


def test_seeds_pair_by_number_and_those_without_numbers_on_both_sides_are_named(tmp_path):
    """A seed is paired with the same seed on the other side, whatever the order they are listed
    in; a seed on one side only, or without a number (NaN) on either, is left out and named,
    never read as a difference (a NaN once gave p 0: "lower")."""
    level = np.linspace(0.6, 0.95, len(SEEDS))
    base = _result(tmp_path / "base", {"b": level})
    order = [7, 6, 5, 4, 3, 2, 1]  # seed 0 missing, the rest reversed
    shifted = level[order] + 0.05
    shifted[order.index(3)] = np.nan
    variant = _result(tmp_path / "variant", {"v": shifted}, seeds=order)
    a = ablation(base, variant, [("b", "v")], np.random.default_rng(0), 300)
    pair = a.pairs[0]
    assert pair.dropped == (0, 3) and pair.base.seeds == (1, 2, 4, 5, 6, 7)
    np.testing.assert_allclose(pair.variant.final - pair.base.final, 0.05)
    assert all(c.test.seeds == 6 and c.test.p == pytest.approx(2 / 2 ** 6)  # every seed up
               and c.test.estimate == pytest.approx(0.05) for c in a.comparisons)
    text = (CliRunner().invoke(cli, ["ablation", str(base), str(variant), "--pair", "b=v",
                                     "--resamples", "200"]), (variant / "ABLATION.md"))[1]
    assert "seeds 0, 3 left out" in text.read_text()


def test_a_nan_difference_is_no_test_at_all():
    from experiment.analysis.paired import mean_difference

    d = mean_difference(np.array([0.5, np.nan, 0.5, 0.5]), np.zeros(4), np.random.default_rng(0))
    assert np.isnan(d.p)


def test_two_pairs_with_one_variant_keep_their_own_rows(tmp_path):
    level = np.linspace(0.6, 0.95, len(SEEDS))
    base = _result(tmp_path / "base", {"low": level - 0.3, "high": level + 0.02})
    variant = _result(tmp_path / "variant", {"v": level})
    a = ablation(base, variant, [("low", "v"), ("high", "v")], np.random.default_rng(0), 300)
    assert [c.verdict for c in a.of(0)] == ["higher", "higher"]
    assert [c.verdict for c in a.of(1)] == ["lower", "lower"]
    assert [c.control for c in a.of(1)] == ["high", "high"]
