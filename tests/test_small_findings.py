"""Issue 29, finding 9's smaller items: ``replay --list`` says something true of evaluation
episodes' frames; ``evaluate`` and ``replay --checkpoint`` share one task default and say which
task they used; ``--list-backends`` names and describes; a GIF message counts the frames the file
has; the top-level ``--help`` gives every command a short help that fits."""

from __future__ import annotations

import json
import re

import numpy as np
from click.testing import CliRunner
from PIL import Image

from experiment.runs.candidates import DEFAULT_TASK_HELP, task_for
from experiment.runs.evaluate import evaluate, play
from game.recording import EpisodeRecorder
from launch import cli
from learner.backends import BACKENDS, DEFAULT_BACKEND, DESCRIPTIONS
from protocol.checkpoint import save_weights
from protocol.models import ArchSpec, init_params

ARCH = ArchSpec("dueling_mlp", (27,), 7, (32, 32))  # the default 24 rays


def _run(tmp_path, task="target", version=5000):
    """A run directory holding a config.json for ``task`` and checkpoints/final.safetensors."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": {"env": {"task": task}}}))
    weights = save_weights(run / "checkpoints" / "final.safetensors", ARCH,
                           init_params(ARCH, np.random.default_rng(0)), {"version": version})
    return run, weights


def test_replay_list_shows_the_frames_the_evaluated_weights_were_trained_on(tmp_path):
    run, weights = _run(tmp_path)
    evaluate(weights, task="target", episodes=2, seed=1, record_dir=run)
    out = CliRunner().invoke(cli, ["replay", str(run), "--list", "--kind", "eval"]).output
    rows = [line.split() for line in out.splitlines() if line.startswith("eval")]
    assert len(rows) == 2 and all(row[2] == "5,000" for row in rows), out
    assert "the frames its weights were trained on" in out
    # A recording that does not say (frames 0, as every evaluation episode was recorded before)
    old = tmp_path / "old"
    recorder = EpisodeRecorder(old, 1, task="target", obs="rays", n_rays=24)
    play(ARCH, init_params(ARCH, np.random.default_rng(0)), "target", 1, 1, recorder=recorder)
    recorder.close()
    out = CliRunner().invoke(cli, ["replay", str(old), "--list"]).output
    row = next(line.split() for line in out.splitlines() if line.startswith("eval"))
    assert row[2] == "n/a", out


def test_evaluate_and_replay_default_to_the_checkpoints_own_task(tmp_path):
    run, weights = _run(tmp_path, task="target")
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


def test_list_backends_names_and_describes_each(tmp_path):
    assert set(DESCRIPTIONS) == set(BACKENDS)  # a new backend needs its line
    out = CliRunner().invoke(cli, ["learner", "--list-backends"]).output
    lines = out.strip().splitlines()
    assert [line.split()[0] for line in lines] == sorted(BACKENDS)
    for line in lines:
        name = line.split()[0]
        assert DESCRIPTIONS[name] in line and ":" not in line.split(maxsplit=1)[0]
        assert ("(the default)" in line) == (name == DEFAULT_BACKEND)
    assert "learner.backends" not in out


def test_every_commands_short_help_fits_the_top_level_help():
    out = CliRunner().invoke(cli, ["--help"]).output
    rows = out.split("Commands:")[1].strip().splitlines()
    assert len(rows) == len(cli.commands)
    for row in rows:
        name, text = row.split(maxsplit=1)
        assert not text.endswith("...") and text.endswith("."), row
        assert len(text.split()) >= 4, row  # a phrase, not a clipped "Figs."
