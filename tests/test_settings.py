"""What the command line resolves, without click or sockets: the config a choice of options names,
the refusals of contradictory options, the process settings and the options a child gets."""

from dataclasses import replace
from pathlib import Path

import pytest

from experiment.design.config import load_config, quick_profile, save_config, with_overrides
from experiment.runs.settings import (
    ConfigChoice, OptionConflict, ProcessSettings, resolve_config, resumed,
)
from learner.backends import BACKENDS, DEFAULT_BACKEND
from learner.config import DEFAULT_DEVICE, DEVICES


@pytest.mark.parametrize("choice, fields", [
    (ConfigChoice(), {}),
    (ConfigChoice(task="target", obs="pixels"), {"env.task": "target", "env.obs": "pixels"}),
    (ConfigChoice(seed=3, frames=1_000, games=2), {"seed": 3, "total_frames": 1_000,
                                                   "learner.games": 2}),
    (ConfigChoice(async_mode=True), {"acting.mode": "async"}),
    (ConfigChoice(async_mode=None, seed=0), {"seed": 0}),  # seed 0 is given, not absent
])
def test_a_choice_is_the_quick_profile_with_its_options(choice, fields):
    assert resolve_config(choice) == with_overrides(quick_profile(), **fields)


def test_set_fields_apply_after_the_options():
    config = resolve_config(ConfigChoice(seed=4, sets=("seed=5", "learner.dqn.lr=0.0005")))
    assert config.seed == 5 and config.learner.dqn.lr == 0.0005


@pytest.mark.parametrize("choice, error, match", [
    (ConfigChoice(sets=("learner.dqn.nope=1",)), ValueError, "has no field 'nope'"),
    (ConfigChoice(config_path=Path("/nonexistent/config.json")), ValueError, "does not exist"),
    (ConfigChoice(config_path=Path("c.json"), seed=3), OptionConflict,
     r"--config cannot be combined with \['seed'\]; use --set"),
])
def test_a_bad_or_contradictory_choice_is_refused(choice, error, match):
    with pytest.raises(error, match=match):
        resolve_config(choice)


def test_a_config_file_is_taken_as_written_then_set(tmp_path):
    path = tmp_path / "config.json"
    save_config(with_overrides(quick_profile(), seed=9), path)
    assert resolve_config(ConfigChoice(config_path=path)) == load_config(path)
    assert resolve_config(ConfigChoice(config_path=path, sets=("seed=1",))).seed == 1


def test_without_resume_the_run_dir_and_backend_default():
    config, run_dir, backend = resumed(ConfigChoice(seed=2), None, None, None)
    assert backend == DEFAULT_BACKEND == "torch-dqn" and DEFAULT_BACKEND in BACKENDS
    assert run_dir.parent == Path("runs") and run_dir.name.startswith("source-rays-s2-")
    assert resumed(ConfigChoice(), None, Path("here"), "numpy-dqn")[1:] == (Path("here"),
                                                                            "numpy-dqn")


@pytest.mark.parametrize("choice, run_dir, dropped", [
    (ConfigChoice(task="target"), None, "--task"),
    (ConfigChoice(seed=3, frames=10), None, "--seed, --frames"),
    (ConfigChoice(sets=("seed=1",)), Path("x"), "--run-dir, --set"),
    (ConfigChoice(config_path=Path("c.json"), async_mode=True), None, "--config, --async"),
])
def test_a_resume_refuses_config_options(choice, run_dir, dropped, tmp_path):
    with pytest.raises(OptionConflict, match=f"--resume takes the run's own config; drop {dropped}$"):
        resumed(choice, tmp_path, run_dir, None)


def test_a_resume_takes_the_runs_config_and_the_default_backend_without_a_state(tmp_path):
    save_config(with_overrides(quick_profile(), seed=6), tmp_path / "config.json")
    config, run_dir, backend = resumed(ConfigChoice(), tmp_path, None, None)
    assert config.seed == 6 and run_dir == tmp_path and backend == DEFAULT_BACKEND
    assert resumed(ConfigChoice(), tmp_path, None, "numpy-dqn")[2] == "numpy-dqn"


def test_process_settings_default_as_the_command_line_does():
    settings = ProcessSettings()
    assert settings.device == DEFAULT_DEVICE == "auto" and DEFAULT_DEVICE in DEVICES
    assert (settings.endpoint, settings.backend, settings.threads, settings.progress,
            settings.record_dir, settings.record_every, settings.security) == \
        (None, DEFAULT_BACKEND, 1, True, None, 100, None)


@pytest.mark.parametrize("options, args", [
    ({"endpoint": "tcp://127.0.0.1:7"},
     ["--endpoint", "tcp://127.0.0.1:7", "--device", "auto", "--backend", "torch-dqn",
      "--progress"]),
    ({"endpoint": "tcp://h:1", "device": "cpu", "backend": "numpy-dqn", "progress": False},
     ["--endpoint", "tcp://h:1", "--device", "cpu", "--backend", "numpy-dqn", "--no-progress"]),
])
def test_a_child_learner_gets_the_settings_as_options(options, args):
    assert ProcessSettings.of(**options).learner_args() == args


def test_settings_of_replaces_fields_and_names_an_unknown_one():
    base = ProcessSettings(device="cpu", threads=2)
    assert ProcessSettings.of(base, progress=False) == replace(base, progress=False)
    assert ProcessSettings.of(None) == ProcessSettings()
    with pytest.raises(TypeError, match=r"unknown process setting\(s\) \['devcie'\]"):
        ProcessSettings.of(devcie="cpu")


@pytest.mark.parametrize("field, value", [("threads", 0), ("record_every", 0),
                                          ("threads", 1.5)])
def test_impossible_settings_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"ProcessSettings.{field}"):
        ProcessSettings(**{field: value})
