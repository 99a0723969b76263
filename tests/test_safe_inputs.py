"""What a command reads and writes (issue 27, items 6 and 7): a refused command writes nothing,
``report`` refuses values no run writes with one line naming the file and field, and inputs that
used to end in a traceback end in one ``error:`` line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from launch import cli
from tests.test_report import FAST, make_experiment

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = [sys.executable, str(ROOT / "launch.py")]


# ------------------------------------------------------------------------------- report input
def _first(exp: Path, name: str) -> Path:
    return exp / "runs" / "target" / "bootstrap" / "seed_0" / name


@pytest.mark.parametrize("file,field,value", [
    ("eval.jsonl", "success_rate", -5), ("eval.jsonl", "success_rate", 7),
    ("eval.jsonl", "success_rate", "0.5"), ("eval.jsonl", "success_rate", float("nan")),
    ("eval.jsonl", "frame", -1), ("episodes.jsonl", "return", "lots"),
    ("episodes.jsonl", "frames", 1.5), ("episodes.jsonl", "return", float("inf")),
])
def test_report_refuses_a_value_no_run_writes_naming_the_file_and_field(tmp_path, file, field,
                                                                      value):
    exp = make_experiment(tmp_path / "exp", FAST, seeds=(0, 1))
    path = _first(exp, file)
    lines = path.read_text().splitlines()
    record = json.loads(lines[0])
    record[field] = value
    lines[0] = json.dumps(record)  # NaN and Infinity as Python's json writes them
    path.write_text("\n".join(lines) + "\n")
    result = CliRunner().invoke(cli, ["report", str(exp), "--resamples", "100"])
    assert result.exit_code == 1, result.output
    (line,) = [x for x in result.output.splitlines() if x.startswith("error:")]
    assert f"{path} line 1: field {field!r}" in line, line
    assert not (exp / "REPORT.md").exists()


@pytest.mark.parametrize("manifest", ["{not json", "[1, 2]", '{"tasks": [{"seeds": [0]}]}',
                                      '{"configurations": [{"label": "x"}]}'])
def test_a_bad_experiment_json_is_one_line(tmp_path, manifest):
    exp = make_experiment(tmp_path / "exp", FAST, seeds=(0,))
    (exp / "experiment.json").write_text(manifest)
    result = CliRunner().invoke(cli, ["report", str(exp), "--resamples", "100"])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert result.output.strip().splitlines()[-1].startswith(
        f"error: {exp / 'experiment.json'} is not an experiment manifest")


# ------------------------------------------------------------------------------- provenance
def test_a_refused_experiment_leaves_its_manifest_as_it_was(tmp_path):
    """An experiment refused because a run directory holds a foreign file (here: a complete
    run under another backend) must not rewrite experiment.json with the refused command."""
    from experiment.experiment import run_experiment
    from experiment.runs.execute import ExperimentRefused
    from tests.test_experiment import TINY

    exp = tmp_path / "exp"
    run = exp / "experts" / "expert_0"
    run.mkdir(parents=True)
    (run / "thesis.tex").write_text("months of work")
    (exp / "experiment.json").write_text('{"command": "python launch.py experiment"}\n')
    before = (exp / "experiment.json").read_text()
    for print_commands in (False, True):
        with pytest.raises(ExperimentRefused, match="thesis.tex"):
            run_experiment(exp, TINY, parallel=1, progress=False, print_commands=print_commands,
                           backend="torch-dqn", command="python launch.py experiment "
                           "--backend torch-dqn")
        assert (exp / "experiment.json").read_text() == before


# ------------------------------------------------------------------------------- one line each
def _one_error_line(out: subprocess.CompletedProcess) -> str:  # type: ignore[type-arg]
    said = out.stdout + out.stderr
    assert out.returncode != 0 and "Traceback" not in said and "Exception ignored" not in said, \
        said[-3000:]
    (line,) = [x for x in said.splitlines() if x.startswith(("error:", "Error:"))]
    return line


def test_inputs_that_raised_tracebacks_are_one_line(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text('{"a":' * 100_000 + "1" + "}" * 100_000)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    cases = [
        (["game", "--connect", "ipc://" + str(tmp_path / ("x" * 200)), "--no-authentication",
          "--no-progress"], "more than an ipc:// socket's 107"),
        (["game", "--config", str(deep), "--no-authentication"], "nested too deeply"),
        (["conformance", "learner", "--config", str(bad)], "is not valid JSON"),
    ]
    for args, said in cases:
        out = subprocess.run([*LAUNCH, *args], cwd=ROOT, capture_output=True, text=True,
                             timeout=120)
        assert said in _one_error_line(out), args


def test_too_few_descriptors_at_start_is_one_line(tmp_path):
    import resource

    def few() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (12, 12))

    out = subprocess.run([*LAUNCH, "learner", "--run-dir", str(tmp_path / "run"), "--endpoint",
                          "tcp://127.0.0.1:0", "--backend", "numpy-dqn", "--no-progress"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120, preexec_fn=few)
    assert "Too many open files (raise the limit on open files (ulimit -n))" in \
        _one_error_line(out)
    assert not (tmp_path / "run").exists()  # the directory it made goes again


def test_a_video_that_cannot_be_written_is_one_line(tmp_path):
    """Once a file that cannot be opened (/sys: no file may be made there, even by root) was a
    one-line error followed by the video writer's traceback from its finaliser."""
    if not Path("/sys").is_dir():
        pytest.skip("needs a directory where no file can be made (/sys)")
    checkpoint = ROOT / "results" / "pixels-torch" / "expert" / "best.safetensors"
    out = subprocess.run([*LAUNCH, "replay", "--checkpoint", str(checkpoint), "--task", "source",
                          "--out", "/sys/trl-test.gif"], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert "could not write /sys/trl-test.gif" in _one_error_line(out)
