"""bench stability's summary: the issue-11 targets counted from run directories' curves."""

from __future__ import annotations

import json

import pytest

from benchmarks.stability import parse_sets, summarise


def write_run(root, seed, curve, done=True):
    run = root / f"s{seed}"
    run.mkdir()
    with (run / "eval.jsonl").open("w") as f:
        for frame, rate in curve.items():
            f.write(json.dumps({"frame": frame, "success_rate": rate}) + "\n")
    if done:
        (run / "DONE").write_text("{}")


def test_counts_seeds_that_hold_and_skips_incomplete_runs(tmp_path, capsys):
    frames = range(2_500, 60_001, 2_500)
    write_run(tmp_path, 0, {f: 1.0 for f in frames})  # holds everywhere
    write_run(tmp_path, 1, {f: (0.0 if f == 50_000 else 1.0) for f in frames})  # one dip
    write_run(tmp_path, 2, {f: (0.95 if f >= 40_000 else 0.0) for f in frames})  # late but holds
    write_run(tmp_path, 3, {f: 1.0 for f in frames}, done=False)  # not counted
    got = summarise(tmp_path, hold_to=60_000)
    assert [r["seed"] for r in got["rows"]] == ["s0", "s1", "s2"]
    assert got["every"] == 2  # s1's dip at 50k breaks "every point"
    assert got["mostly"] == 2  # 8 of 9 points (89%) is below 90% of the points
    assert got["rows"][1]["held_min"] == 0.0 and got["rows"][1]["held_points"] == 9
    assert got["rows"][2]["marks"] == {20_000: 0.0, 40_000: 0.95, 60_000: 0.95}
    assert "s3: incomplete, not counted" in capsys.readouterr().out


def test_set_values_are_json_or_strings():
    assert parse_sets(("learner.dqn.al_alpha=0", "learner.dqn.policy_net=online")) == {
        "learner.dqn.al_alpha": 0, "learner.dqn.policy_net": "online"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_sets(("nonsense",))
