"""What ``evaluate`` and ``replay --checkpoint`` can play (experiment/runs/candidates.py): on a
run stopped early, a learner state's network, and what is there instead of a missing
final.safetensors; and the task they default to, the checkpoint's own run's."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from experiment.runs.candidates import DEFAULT_TASK_HELP, load_network, task_for
from experiment.design.config import quick_profile, save_config
from game.config import env_spec
from launch import cli
from learner.backends import make_backend
from learner.state import save_state
from protocol.checkpoint import BEST, CheckpointError, save_weights, snapshot_path
from protocol.messages import arch_for
from protocol.models import ArchSpec, init_params

ARCH = ArchSpec("dueling_mlp", (27,), 7, (32, 32))  # the default 24 rays


@pytest.fixture
def stopped_run(tmp_path: Path):  # type: ignore[no-untyped-def]
    """A run directory as a Ctrl-C leaves it: config, a learner state, snapshots, best."""
    config = quick_profile()
    save_config(config, tmp_path / "config.json")
    arch = arch_for(env_spec(config.env), config.learner.dqn.hidden, config.learner.dqn.network)
    model = make_backend("numpy-dqn", arch, config.learner.dqn, seed=7, device="cpu")
    state = model.state_dict()
    arrays = {f"backend/{k}": v for k, v in state.items() if isinstance(v, np.ndarray)}
    ints = {k: v for k, v in state.items() if not isinstance(v, np.ndarray)}
    save_state(tmp_path, 4_000, arrays, {"backend": "numpy-dqn", "backend_ints": ints})
    for frame in (2_000, 3_000):
        save_weights(snapshot_path(tmp_path, frame), arch, model.params(), {})
    save_weights(tmp_path / BEST, arch, model.params(), {})
    return tmp_path, model.params()


def test_a_learner_state_is_evaluated_by_its_online_network(stopped_run) -> None:  # type: ignore[no-untyped-def]
    run, params = stopped_run
    arch, loaded, _ = load_network(run / "state" / "state-000000004000.safetensors")
    assert sorted(loaded) == sorted(params)
    for name in params:
        np.testing.assert_array_equal(loaded[name], params[name])


def test_a_missing_final_checkpoint_names_what_the_run_holds(stopped_run) -> None:  # type: ignore[no-untyped-def]
    run, _ = stopped_run
    with pytest.raises(CheckpointError) as caught:
        load_network(run / "checkpoints" / "final.safetensors")
    said = str(caught.value)
    assert "does not exist" in said
    assert f"evaluate {run / 'state' / 'state-000000004000.safetensors'}" in said, said
    assert f"evaluate {snapshot_path(run, 3_000)}" in said  # the newest snapshot, not 2,000
    assert str(snapshot_path(run, 2_000)) not in said
    assert f"evaluate {run / BEST}" in said


def test_a_missing_checkpoint_in_an_empty_run_says_there_is_nothing(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="holds no other network"):
        load_network(tmp_path / "checkpoints" / "final.safetensors")


def test_the_evaluate_command_plays_a_state(stopped_run) -> None:  # type: ignore[no-untyped-def]
    from click.testing import CliRunner

    from launch import cli

    run, _ = stopped_run
    result = CliRunner().invoke(cli, ["evaluate", str(run / "state" / "state-000000004000.safetensors"),
                                      "--episodes", "3"])
    assert result.exit_code == 0, result.output
    assert "success over 3 greedy episodes" in result.output


# ------------------------------------------------------------------------------- the task
def finished_run(tmp_path, task="target", version=5000):
    """A run directory holding a config.json for ``task`` and checkpoints/final.safetensors."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": {"env": {"task": task}}}))
    weights = save_weights(run / "checkpoints" / "final.safetensors", ARCH,
                           init_params(ARCH, np.random.default_rng(0)), {"version": version})
    return run, weights


def test_evaluate_and_replay_default_to_the_checkpoints_own_task(tmp_path):
    run, weights = finished_run(tmp_path, task="target")
    loose = save_weights(tmp_path / "loose.safetensors", ARCH,
                         init_params(ARCH, np.random.default_rng(0)), {"version": 5000})
    assert task_for(weights, None) == ("target", " (its run's task)")
    assert task_for(loose, None)[0] == "source"
    assert task_for(weights, "clutter") == ("clutter", "")
    runner = CliRunner()
    out = runner.invoke(cli, ["evaluate", str(weights), "--episodes", "2"]).output
    assert "on the target task (its run's task)" in out, out
    out = runner.invoke(cli, ["evaluate", str(loose), "--episodes", "2"]).output
    assert "on the source task (the default" in out, out
    gif = tmp_path / "fresh.gif"
    result = runner.invoke(cli, ["replay", "--checkpoint", str(weights), "--out", str(gif)])
    assert result.exit_code == 0, result.output
    assert "target task (its run's task)" in result.output
    # The message counts the frames the file has (the held last frame is one GIF frame).
    said = int(re.search(r"\((\d+) frames\)", result.output).group(1))
    with Image.open(gif) as image:
        assert said == image.n_frames
    for command in ("evaluate", "replay"):
        text = " ".join(runner.invoke(cli, [command, "--help"]).output.split())
        assert DEFAULT_TASK_HELP in text, command
