"""Experiment spec files (experiment/design/spec.py, experiment/specs/*.toml)."""

from __future__ import annotations

import dataclasses
import hashlib
import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from experiment.design import paper
from experiment.design.config import config_hash, with_overrides
from experiment.design.plan import PROFILES, configurations, plan, profile_from_spec
from experiment.design.spec import SPECS, SpecError, read_spec, shipped

EXPERTS = [Path(f"/x/e{k}.safetensors") for k in range(3)]


def _plan_digest(profile, student: str = "expert") -> str:  # type: ignore[no-untyped-def]
    """A digest of the planned runs' configs and names, in the order task, configuration, seed
    (the plan's order before it went seed by seed, so the pins below kept their values)."""
    runs = plan(Path("/x/exp"), profile, profile.tasks(), EXPERTS, student)
    tasks = [t.task for t in profile.tasks()]
    names = [c.name for c in configurations(profile)]
    runs.sort(key=lambda r: (tasks.index(r.config.env.task), names.index(r.name.split("/")[1]),
                             r.config.seed))
    return hashlib.sha256("".join(config_hash(r.config) + r.name for r in runs).encode()
                          ).hexdigest()[:16]


def one_step(profile):  # type: ignore[no-untyped-def]
    """The profile as it was before the second round's 3-step returns (``--set
    learner.dqn.n_step=1``): what made results/quick-numpy."""
    return dataclasses.replace(profile, base=with_overrides(profile.base,
                                                            **{"learner.dqn.n_step": 1}))


def test_the_shipped_specs_are_the_experiments_of_the_kept_results():
    """The edition2 spec (the quick profile until issue 26) with one-step returns plans exactly
    the runs whose configs made results/quick-numpy (pinned from the profiles as they were
    defined in code before the spec files), and so on for each; with 3-step returns, the runs of
    the second round's quick experiment; and today's quick, smoke and plateau studies."""
    assert {p.stem for p in SPECS.glob("*.toml")} == set(PROFILES)
    assert [len(plan(Path("/x"), PROFILES[n], PROFILES[n].tasks(), EXPERTS, "expert"))
            for n in ("edition2", "quick", "smoke", "plateau", "plateau-replay", "pixels",
                      "paper")] == [100, 200, 20, 40, 30, 18, 60]
    assert _plan_digest(one_step(PROFILES["edition2"])) == "40063e338ad4d962"
    assert _plan_digest(one_step(PROFILES["edition2"]), "random") == "8d52374736cf1c6a"
    assert _plan_digest(PROFILES["edition2"]) == "fcb2ae9a376277e0"
    assert _plan_digest(PROFILES["quick"]) == "f97601f219c896d7"  # results/crowd-numpy
    assert _plan_digest(PROFILES["smoke"]) == "9513b8b4a89d4123"
    assert _plan_digest(PROFILES["plateau"]) == "24f7855917a034d6"  # results/plateau-numpy
    assert _plan_digest(PROFILES["plateau-replay"]) == "6df72b6a7478ccbb"
    assert _plan_digest(PROFILES["similar"]) == "ea417d4d7ac48a46"
    assert _plan_digest(PROFILES["pixels"]) == "d13f7bd1715ee37f"  # pixels keep one step
    assert _plan_digest(PROFILES["paper"]) == "1d1974fed293edae"


def test_the_papers_constants_come_from_its_spec_file():
    spec = read_spec(shipped("paper"))
    transfer = [c for c in spec["configurations"] if c["kind"] == "transfer"]
    assert paper.TRANSFER_PERIODS == {c["name"][len("transfer_"):]: c["transfer_period"]
                                      for c in transfer} == {
        "150k": 150_000, "300k": 300_000, "700k": 700_000, "1m": 1_000_000}
    assert paper.TRANSFER_BELIEF == 0.9 and paper.TOP_K == 3
    assert [c.label for c in configurations(PROFILES["paper"])] == [
        "bootstrap", "copy expert", "T_tran 150k", "T_tran 300k", "T_tran 700k", "T_tran 1M"]


def _edited(tmp_path: Path, old: str, new: str, count: int = 1) -> Path:
    text = shipped("smoke").read_text()
    assert old in text
    path = tmp_path / "my.toml"
    path.write_text(text.replace(old, new, count))
    return path


def test_an_edited_spec_reaches_every_run_it_plans(tmp_path):
    path = _edited(tmp_path, "transfer_belief = 0.9", "transfer_belief = 0.5", 3)
    path.write_text(path.read_text().replace('student_start = "expert"',
                                             'student_start = "random"')
                    .replace("top_k = 3", "top_k = 2").replace("seeds = 2", "seeds = 1"))
    profile = profile_from_spec(path)
    runs = plan(Path("/x"), profile, profile.tasks(), EXPERTS, profile.student_start)
    transfer = [r.config for r in runs if "transfer_" in r.name]
    matched = [r.config for r in runs if "copy_matched" in r.name]
    assert len(runs) == 10 and len(transfer) == 4 and len(matched) == 2  # twins beside each
    assert all(c.acting.transfer.transfer_belief == 0.5 and c.acting.transfer.top_k == 2
               and c.learner.init_from == "" for c in transfer)  # a random student start
    assert all(c.acting.explore_matched.transfer_belief == 0.5 and c.learner.init_from
               and not c.acting.transfer.enabled for c in matched)  # copy expert, ε matched


@pytest.mark.parametrize("old, new, says", [
    ("seeds = 2", "seedz = 2", "unknown key(s) seedz"),
    ("seeds = 2", 'seeds = "two"', "seeds must be a int, got 'two'"),
    ("top_k = 3  #", "# top_k = 3", "needs top_k"),
    ('kind = "copy_expert"', 'kind = "copy"', "kind must be one of"),
    ('role = "main"', 'role = "main"\n[[tasks]]\ntask = "clutter"\nrole = "sensitivity"\n'
     'configurations = ["nope"]', "does not define"),
    ('role = "main"', 'role = "main"\nseeds = 1', "is the main task"),
    ('task = "crowd"', 'task = "crwod"', "task must be one of"),
    ('role = "main"', 'role = "main"\n[[tasks]]\ntask = "crowd"\nrole = "sensitivity"',
     "each task may appear once"),
    ('name = "bootstrap"', 'name = "bootstrap_frozen"', "are reserved"),
    ('kind = "bootstrap"', 'kind = "bootstrap"\nset = { "learner.nope" = 1 }',
     "unknown config field 'nope'"),
    ('kind = "bootstrap"', 'kind = "bootstrap"\nset = { "learner.replay_capacity" = [1] }',
     "must be a number, string or boolean"),
    ("twins = true", 'twins = "yes"', "twins must be a bool"),
    ('name = "bootstrap"', 'name = "../../escape"', "it names a directory"),
    ("top_k = 3  #", "top_k = 9  #", "top_k in [1, 7]"),
    ('backend = "numpy-dqn"', 'backend = "nope"', "backend must be one of"),
    ('base = "quick"', 'base = "tiny"', "base must be one of"),
    ("frame_scale = 0.015", "frame_scale = 2.0", "frame_scale must be in (0, 1]"),
    ("name = \"smoke\"", "name = \"smoke\"\n[oops", "not valid TOML"),
])
def test_a_wrong_spec_is_refused_naming_the_key(tmp_path, old, new, says):
    with pytest.raises(SpecError, match=re.escape(says)):
        profile_from_spec(_edited(tmp_path, old, new))


def test_the_experiment_command_takes_a_spec_and_refuses_a_wrong_one_in_one_line(tmp_path):
    from launch import cli

    good = _edited(tmp_path, "seeds = 2", "seeds = 1")
    made = CliRunner().invoke(cli, ["experiment", "--spec", str(good), "--out",
                                    str(tmp_path / "exp"), "--print-commands"])
    assert made.exit_code == 0, made.output
    # the expert, then 5 configurations and their 5 frozen twins
    assert len([line for line in made.output.splitlines() if line.startswith("python ")]) == 11
    bad = _edited(tmp_path, "seeds = 2", "seedz = 2")
    refused = CliRunner().invoke(cli, ["experiment", "--spec", str(bad), "--print-commands",
                                       "--out", str(tmp_path / "x")])
    assert refused.exit_code == 1 and "unknown key(s) seedz" in refused.output
    assert "Traceback" not in refused.output and not (tmp_path / "x").exists()


def test_every_shipped_profile_brings_its_own_help():
    """--profile's help is the spec files' summaries: a new spec file brings its line."""
    from experiment.design.spec import PROFILE_NAMES, profile_help

    text = profile_help()
    for name in PROFILE_NAMES:
        summary = read_spec(shipped(name)).get("summary")
        assert summary and f"{name}: {summary}" in text
