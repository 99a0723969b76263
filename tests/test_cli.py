"""The command line: every command has --help; demo and errors read well."""

import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from launch import cli
from learner.backends import BACKENDS, DEFAULT_BACKEND, DESCRIPTIONS

ROOT = Path(__file__).resolve().parents[1]


def _commands(group, prefix=()):
    for name, command in group.commands.items():
        yield (*prefix, name)
        if hasattr(command, "commands"):
            yield from _commands(command, (*prefix, name))


@pytest.mark.parametrize("path", list(_commands(cli)))
def test_every_command_has_help(path):
    result = CliRunner().invoke(cli, [*path, "--help"])
    assert result.exit_code == 0 and "Usage:" in result.output and len(result.output) > 100


def test_demo_prints_one_line_per_episode():
    result = CliRunner().invoke(cli, ["demo", "--episodes", "3", "--seed", "1"])
    assert result.exit_code == 0
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith(f"episode {i}:") for i, line in enumerate(lines))
    # It opens no window, and says so on stderr, with the command that shows an agent driving.
    assert "no window" in result.stderr and "replay --checkpoint" in result.stderr


def test_config_file_and_overrides_do_not_mix(tmp_path):
    from experiment.design.config import quick_profile, save_config

    save_config(quick_profile(), tmp_path / "c.json")
    result = CliRunner().invoke(cli, ["game", "--config", str(tmp_path / "c.json"), "--seed", "3"])
    assert result.exit_code != 0 and "cannot be combined" in result.output


def test_a_missing_checkpoint_is_a_clear_error(tmp_path):
    result = CliRunner().invoke(cli, ["evaluate", str(tmp_path / "nope.safetensors")])
    assert result.exit_code == 1 and "does not exist" in result.output


def test_game_process_never_imports_torch():
    code = ("import sys, launch, game.client, experiment.runs.run, experiment.runs.evaluate, "
            "protocol.checkpoint; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_learner_process_never_imports_pygame():
    code = ("import sys, launch, learner.server, learner.backends.torch_dqn, experiment.runs.run; "
            "print('pygame' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_unknown_backend_lists_the_known_ones():
    result = CliRunner().invoke(cli, ["learner", "--backend", "tensorflow"])
    assert result.exit_code == 2
    assert "unknown backend 'tensorflow'" in result.output
    assert "numpy-dqn" in result.output and "torch-dqn" in result.output
    listed = CliRunner().invoke(cli, ["learner", "--list-backends"])
    assert listed.exit_code == 0 and "numpy-dqn" in listed.output


@pytest.mark.parametrize("command", [["train"], ["experiment", "--print-commands"]])
def test_a_backend_typo_is_refused_before_anything_is_written(command, tmp_path):
    out = ["--out", str(tmp_path / "exp")] if command[0] == "experiment" else [
        "--run-dir", str(tmp_path / "run")]
    result = CliRunner().invoke(cli, [*command, *out, "--backend", "nupmy-dqn"])
    assert result.exit_code == 2 and "unknown backend 'nupmy-dqn'" in result.output
    assert list(tmp_path.iterdir()) == []  # no run or experiment directory was made


def test_a_busy_port_is_a_one_line_error_and_leaves_nothing_behind(tmp_path):
    import zmq

    ctx = zmq.Context()
    squatter = ctx.socket(zmq.ROUTER)
    try:
        port = squatter.bind_to_random_port("tcp://127.0.0.1")
        run_dir = tmp_path / "run"
        out = subprocess.run(
            [sys.executable, "launch.py", "learner", "--run-dir", str(run_dir), "--endpoint",
             f"tcp://127.0.0.1:{port}", "--backend", "numpy-dqn", "--no-progress"],
            cwd=ROOT, capture_output=True, text=True, timeout=120)
    finally:
        squatter.close(0)
        ctx.term()
    assert out.returncode == 1
    assert out.stderr.strip().splitlines() == [
        f"error: learner: cannot listen on tcp://127.0.0.1:{port}: Address already in use "
        f"(addr='tcp://127.0.0.1:{port}') (another learner there? choose another --endpoint)"]
    assert "listening on" not in out.stderr and not run_dir.exists()


def test_train_and_learner_refuse_a_directory_that_is_not_theirs_to_overwrite(tmp_path):
    mine = tmp_path / "documents"
    mine.mkdir()
    (mine / "thesis.tex").write_text("months of work")
    for command in (["train"], ["learner", "--endpoint", "tcp://127.0.0.1:0"]):
        result = subprocess.run([sys.executable, "launch.py", *command, "--run-dir", str(mine),
                                 "--backend", "numpy-dqn", "--no-progress"], cwd=ROOT,
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 1, result.stderr
        assert f"{mine} is not a run directory (it holds thesis.tex)" in result.stderr
        assert sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]  # nothing written
    finished = tmp_path / "finished"
    finished.mkdir()
    (finished / "learner_summary.json").write_text("{}")
    (finished / "eval.jsonl").write_text("{}\n")
    result = subprocess.run([sys.executable, "launch.py", "train", "--run-dir", str(finished),
                             "--backend", "numpy-dqn", "--no-progress"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "holds a finished run" in result.stderr
    assert (finished / "eval.jsonl").read_text() == "{}\n"  # its evaluation was not cleared


def test_list_backends_names_and_describes_each():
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

