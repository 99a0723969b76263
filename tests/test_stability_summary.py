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


def test_collapses_and_the_lowest_point_after_the_first_90_are_counted(tmp_path, capsys):
    frames = list(range(2_500, 60_001, 2_500))
    # s0 climbs to 60%, falls to 10% (a collapse at 30k), then holds 100% late
    write_run(tmp_path, 0, {f: (0.6 if f < 30_000 else 0.1 if f == 30_000 else 1.0)
                            for f in frames})
    # s1 never reaches 50%: its fall to 0 is no collapse
    write_run(tmp_path, 1, {f: (0.4 if f % 5_000 else 0.0) for f in frames})
    # s2 reaches 92% at 20k, dips to 0.2 (not <= 10%: no collapse) at 45k
    write_run(tmp_path, 2, {f: (0.0 if f < 20_000 else 0.2 if f == 45_000 else 0.92)
                            for f in frames})
    got = summarise(tmp_path, hold_to=60_000)
    assert [r["collapse_frame"] for r in got["rows"]] == [30_000, None, None]
    assert got["collapses"] == 1 and got["runs"] == 3
    assert got["rows"][0]["lowest_after_hold"] == 1.0  # first 90% at 32.5k, never lower after
    assert got["rows"][1]["lowest_after_hold"] is None  # never reached 90%
    assert got["rows"][2]["lowest_after_hold"] == 0.2
    assert got["holding"] == 1 and got["late_points"] == 27 and got["late_points_held"] == 17
    assert got["late_min_worst"] == 0.0
    out = capsys.readouterr().out
    assert "collapses (>= 50%, later <= 10%): 1 of 3 runs" in out
    assert "late points >= 90%: 17 of 27" in out
