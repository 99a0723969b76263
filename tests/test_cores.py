"""experiment/runs/cores.py: how many runs an experiment starts at once (cores, a run's measured
cost, memory), and the ``experiment`` command's use of it (an explicit --parallel wins)."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from experiment import commands
from experiment.design.config import pixels_profile, quick_profile, with_overrides
from experiment.runs.cores import MEASURED, RunCost, choose, runs_at_once

GIB = 2**30


@pytest.mark.parametrize("cores, per_run, memory, per_run_memory, expected", [
    (2, 1.0, None, 0, 2),          # exactly fills: not one more
    (2, 0.97, None, 0, 3),         # two leave 0.06 of a core idle
    (2, 1.3, None, 0, 2),
    (2, 2.5, None, 0, 1),          # one run keeps more than the machine busy: still one
    (16, 1.18, None, 0, 14),
    (16, 1.18, 4 * GIB, GIB, 4),   # memory holds 4
    (16, 1.18, GIB // 2, GIB, 1),  # memory holds none: one all the same
    (1, 0.5, 100 * GIB, GIB, 2),
])
def test_runs_at_once(cores, per_run, memory, per_run_memory, expected):
    assert runs_at_once(cores, per_run, memory, per_run_memory) == expected


@pytest.mark.parametrize("cores, per_run", [(0, 1.0), (2, 0.0), (2, float("nan"))])
def test_runs_at_once_refuses_nonsense(cores, per_run):
    with pytest.raises(ValueError, match="runs_at_once"):
        runs_at_once(cores, per_run)


def test_run_cost_adds_its_processes_and_names_a_bad_field():
    cost = RunCost(learner=0.5, game=0.25, evaluator=0.125, train=0.0625, resident=0,
                   measured="test")
    assert cost.cores() == 0.5 + 0.25 + 0.125 + 0.0625
    assert cost.cores(games=3, evaluator=False) == 0.5 + 3 * 0.25 + 0.0625
    with pytest.raises(ValueError, match="RunCost.game"):
        RunCost(learner=0.5, game=-1.0, evaluator=0.0, train=0.0, resident=0, measured="x")


def test_choose_says_what_it_chose_and_why():
    config = quick_profile()
    per_run = MEASURED["rays"].cores(config.learner.games, bool(config.eval.period))
    n, why = choose(config, cores=2, memory=64 * GIB)
    assert n == runs_at_once(2, per_run)
    assert why.startswith(f"2 cores; a run keeps {per_run:.2f} cores busy (learner ")
    assert f"starting {n} run(s) at a time" in why
    n, why = choose(config, cores=64, memory=1)  # not one run fits: one all the same
    assert n == 1 and "memory holds 1" in why
    n, why = choose(with_overrides(config, **{"eval.period": 0, "learner.games": 2}), cores=2,
                    memory=64 * GIB)
    assert "evaluator" not in why and "2 games" in why
    n, why = choose(pixels_profile(), cores=2, memory=64 * GIB)
    assert "pixels not measured" in why and "learner 1.00" in why


def _experiment(monkeypatch, args):
    calls = []
    monkeypatch.setattr("experiment.experiment.run_experiment",
                        lambda *a, **k: calls.append(a[4]) or [])
    monkeypatch.setattr(commands, "_write_report", lambda exp_dir: None)
    result = CliRunner().invoke(commands.experiment, ["--profile", "smoke", *args])
    assert result.exit_code == 0, result.output
    return calls, result.output


def test_experiment_starts_the_chosen_runs_unless_told(monkeypatch, tmp_path):
    calls, output = _experiment(monkeypatch, ["--out", str(tmp_path / "a")])
    from experiment.design.plan import PROFILES

    chosen, why = choose(PROFILES["smoke"].base)
    assert calls == [chosen] and f"experiment: {why}" in output
    calls, output = _experiment(monkeypatch, ["--out", str(tmp_path / "b"), "--parallel", "5"])
    assert calls == [5] and "starting" not in output
