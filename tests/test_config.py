"""A run's config.json: written atomically (its readers never see half a file), its hash stable
across fields added later, and the profiles' networks and losses."""

from __future__ import annotations

import dataclasses

import json
import os
import stat
import threading
from pathlib import Path

import pytest

from experiment.design.config import (
    PROFILES, config_hash, load_config, quick_profile, save_config, to_dict, with_overrides,
)
from learner.config import DQNConfig


def test_a_reader_never_sees_a_half_written_config(tmp_path: Path) -> None:
    # The learner rewrites config.json while the evaluator reads it (three runs of the clutter
    # experiment failed on "config.json is not valid JSON" before the write was atomic; with a
    # plain write_text, a thread reading beside a writer failed more than half its reads).
    path = tmp_path / "config.json"
    config = quick_profile()
    save_config(config, path)
    done = threading.Event()

    def writer() -> None:
        for _ in range(300):
            save_config(config, path)
        done.set()

    thread = threading.Thread(target=writer)
    thread.start()
    reads, bad = 0, 0
    while not done.is_set() or reads == 0:
        try:
            assert load_config(path) == config
        except ValueError:
            bad += 1
        reads += 1
    thread.join()
    assert bad == 0 and reads > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]  # no temporary left
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o644


def test_a_failed_write_leaves_the_old_config(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "config.json"
    save_config(quick_profile(), path)
    before = path.read_text()

    def broken(src, dst):  # type: ignore[no-untyped-def]
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        save_config(with_overrides(quick_profile(), seed=7), path)
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]


def test_an_edited_config_is_refused_with_the_way_through(tmp_path: Path) -> None:
    import json

    path = tmp_path / "config.json"
    save_config(quick_profile(), path)
    body = json.loads(path.read_text())
    body["config"]["seed"] = 7  # edited by hand; the hash still says seed 0
    path.write_text(json.dumps(body))
    with pytest.raises(ValueError, match='was it edited by hand.*delete its "config_hash" line'):
        load_config(path)
    del body["config_hash"]  # the documented way through
    path.write_text(json.dumps(body))
    assert load_config(path) == with_overrides(quick_profile(), seed=7)


def test_fields_added_later_leave_older_runs_hashes_as_they_were(tmp_path: Path) -> None:
    # 4bd93609404fdd64: the quick profile's hash as the kept experiment's expert runs recorded it
    # before DQNConfig.loss and DQNConfig.network existed (results/quick-numpy's experiment).
    # With the second round's 3-step returns the hash is new; n_step at its default (1) is left
    # out, so the kept runs' config, written with one step, keeps its hash.
    one_step = with_overrides(quick_profile(), **{"learner.dqn.n_step": 1})
    assert config_hash(one_step) == "4bd93609404fdd64"
    assert config_hash(quick_profile()) == "acb84dc7af17a846"
    squared = with_overrides(quick_profile(), **{"learner.dqn.loss": "squared"})
    nature = with_overrides(quick_profile(), **{"learner.dqn.network": "nature_dueling_cnn"})
    assert len({config_hash(quick_profile()), config_hash(squared), config_hash(nature)}) == 3
    # A config.json written before the fields existed loads, with their defaults, and its hash.
    old = {"config_hash": "4bd93609404fdd64", "config": to_dict(one_step)}
    for later in ("loss", "network", "n_step", "munchausen_tau", "munchausen_alpha",
                  "munchausen_clip", "priority_alpha"):
        del old["config"]["learner"]["dqn"][later]
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert load_config(tmp_path / "config.json") == one_step


@pytest.mark.parametrize("field, value, message", [
    ("loss", "l1", "DQNConfig.loss must be one of"),
    ("network", "resnet", "DQNConfig.network must be one of")])
def test_loss_and_network_are_checked(field: str, value: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        DQNConfig(**{field: value})


def test_the_profiles_networks_and_losses() -> None:
    # The paper profile is the paper's network and loss; pixels is quick's DQN on that network.
    from game.config import env_spec
    from protocol.messages import arch_for

    for profile, network, loss in (("paper", "mnih2013_dueling_cnn", "squared"),
                                   ("pixels", "mnih2013_dueling_cnn", "huber"),
                                   ("quick", "dueling_mlp", "huber")):
        config = PROFILES[profile]()
        dqn = config.learner.dqn
        assert arch_for(env_spec(config.env), dqn.hidden, dqn.network).name == network, profile
        assert dqn.loss == loss, profile
    quick, pixels = quick_profile(), PROFILES["pixels"]()
    for name in ("al_alpha", "target_tau", "target_update_period", "policy_net", "lr", "gamma",
                 "batch_size", "huber_delta", "reward_scale"):
        assert getattr(pixels.learner.dqn, name) == getattr(quick.learner.dqn, name), name


def test_protocol_md_worked_example_is_what_the_code_computes() -> None:
    from game.config import env_spec
    from protocol.fields import PROTOCOL_VERSION

    text = (Path(__file__).resolve().parents[1] / "PROTOCOL.md").read_text()
    config = quick_profile()
    assert f"prints `{config_hash(config)}`" in text
    later = [f.name for f in dataclasses.fields(DQNConfig) if f.metadata.get("later")]
    for name in later:  # every field left out of the hash at its default is listed
        assert f"`learner.dqn.{name}`" in text, name
    spec = env_spec(config.env)
    assert (f'`("{spec.task}", "{spec.obs_mode}", {spec.obs_shape}, {spec.frame_shape}, '
            f'"{spec.obs_dtype}", {spec.n_actions}, {spec.stack})`') in text
    assert f"`PROTOCOL_VERSION` ({PROTOCOL_VERSION})" in text


def test_set_overrides_any_field_type_checked_and_named() -> None:
    from experiment.design.config import apply_settings

    config = apply_settings(quick_profile(), ["learner.dqn.lr=0.0005", "env.task=target",
                                              "learner.dqn.hidden=[64, 32]", "acting.mode=async",
                                              "seed=3"])
    assert config.learner.dqn.lr == 0.0005 and config.env.task == "target"
    assert config.learner.dqn.hidden == (64, 32) and config.acting.mode == "async"
    assert config.seed == 3 and config_hash(config) != config_hash(quick_profile())
    for setting, message in [("learner.dqn.lr=abc", "RunConfig.learner.dqn.lr: expected float"),
                             ("learner.dqn.lrr=1", "learner.dqn has no field 'lrr'"),
                             ("learner=1", "learner is a section"),
                             ("learner.dqn.lr=-1", "DQNConfig.lr must be"),
                             ("env.task=moon", "EnvConfig.task: unknown task 'moon'"),
                             ("lr", "expected SECTION.FIELD=VALUE")]:
        with pytest.raises(ValueError, match=message):
            apply_settings(quick_profile(), [setting])


def test_set_reaches_every_run_of_an_experiment(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from launch import cli

    out = tmp_path / "exp"
    result = CliRunner().invoke(cli, ["experiment", "--profile", "smoke", "--out", str(out),
                                      "--print-commands", "--set", "learner.dqn.lr=0.0005"])
    assert result.exit_code == 0, result.output
    configs = [load_config(p) for p in out.rglob("config.json")]
    assert len(configs) == 1 + 5 * 2 * 2  # the expert, 5 configurations and twins x 2 seeds
    assert all(c.learner.dqn.lr == 0.0005 for c in configs)


def test_config_diff_names_the_fields_that_make_two_hashes_differ(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from experiment.design.config import apply_settings, config_diff
    from launch import cli

    other = apply_settings(quick_profile(), ["seed=2", "learner.dqn.lr=0.0005"])
    assert config_diff(quick_profile(), other) == ["learner.dqn.lr: 0.001 -> 0.0005",
                                                   "seed: 0 -> 2"]
    assert config_diff(other, other) == []
    save_config(quick_profile(), tmp_path / "a.json")
    save_config(other, tmp_path / "b.json")
    result = CliRunner().invoke(cli, ["config-diff", str(tmp_path / "a.json"),
                                      str(tmp_path / "b.json")])
    assert result.exit_code == 0 and "seed: 0 -> 2" in result.output
    assert config_hash(other) in result.output
