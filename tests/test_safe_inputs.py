"""What a command reads and writes: a refused command writes nothing, ``report`` refuses values
no run writes with one line naming the file and field, and every input that used to end in a
traceback, or was accepted to fail later, is one line naming what is wrong, before anything
runs (exit 2 a usage error (click), 1 a refusal of the command itself)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from experiment.design.config import quick_profile, to_dict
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


# ------------------------------------------------------------------- before anything runs
def _config_file(tmp: Path, name: str, edit) -> Path:  # type: ignore[no-untyped-def]
    body = {"config": to_dict(quick_profile())}
    edit(body["config"])
    path = tmp / name
    path.write_text(json.dumps(body))
    return path


def _nan_checkpoint(tmp: Path) -> Path:
    from protocol.checkpoint import save_weights
    from protocol.models import ArchSpec, init_params

    arch = ArchSpec("dueling_mlp", (27,), 7)
    params = init_params(arch, np.random.default_rng(0))
    params["fc1.bias"][3] = np.nan
    path = tmp / "nan.safetensors"
    save_weights(path, arch, params, {"run_id": "x"})
    return path


def _set(section: str, key: str, value):  # type: ignore[no-untyped-def]
    def edit(config: dict) -> None:
        node = config
        for part in section.split("."):
            node = node[part]
        node[key] = value
    return edit


def _small_pixel_limit(config: dict) -> None:
    config["env"]["obs"] = "pixels"  # batches of 50 pixel transitions are ~350 kB
    config["learner"]["max_message_bytes"] = 65_536


CASES = {
    "replay --scale 10000": (lambda t: ["replay", str(t), "--scale", "10000"], 2, "--scale"),
    "replay --hold 1e7": (lambda t: ["replay", str(t), "--hold", "1e7"], 2, "--hold"),
    "demo --seed -1": (lambda t: ["demo", "--seed", "-1"], 2, "--seed"),
    "train --seed 2**70": (lambda t: ["train", "--seed", str(2**70), "--run-dir", str(t / "r")],
                           2, "--seed"),
    "an ipc endpoint in a missing directory": (
        lambda t: ["learner", "--endpoint", f"ipc://{t}/missing/sock", "--run-dir", str(t / "r"),
                   "--backend", "numpy-dqn"], 1, "No such file or directory"),
    "--run-dir under a file": (
        lambda t: ["learner", "--run-dir", str(t / "file" / "run"), "--backend", "numpy-dqn"],
        1, "is a file"),
    "a config.json that is a directory": (
        lambda t: ["train", "--resume", str(t / "dirconfig")], 2, "is a directory"),
    "a config.json holding a JSON list": (
        lambda t: ["train", "--config", str(t / "list.json")], 2, "holds a JSON list"),
    "hidden: [100000, 100000]": (
        lambda t: ["train", "--config", str(_config_file(t, "h.json", _set(
            "learner.dqn", "hidden", [100_000, 100_000])))], 2, "DQNConfig.hidden: at most"),
    "learner.max_message_bytes 0": (
        lambda t: ["train", "--config", str(_config_file(t, "m.json", _set(
            "learner", "max_message_bytes", 0)))], 2, "LearnerConfig.max_message_bytes"),
    "learner.max_message_bytes below the game's messages": (
        lambda t: ["train", "--config", str(_config_file(t, "m2.json", _small_pixel_limit))],
        2, "below the game's largest message"),
    "an --allow-keys file holding a garbage key": (
        lambda t: ["learner", "--run-dir", str(t / "r"), "--keys", str(t / "k" / "l.key_secret"),
                   "--allow-keys", str(t / "bad.key"), "--backend", "numpy-dqn"], 1,
        "does not hold a CURVE public key"),
    "evaluate of a NaN checkpoint": (
        lambda t: ["evaluate", str(_nan_checkpoint(t))], 1, "is not finite float32"),
    "experiment --expert CORRUPT": (
        lambda t: ["experiment", "--profile", "smoke", "--out", str(t / "exp"), "--expert",
                   str(t / "corrupt.safetensors")], 1, "is truncated or corrupt"),
    "experiment --backend nope --print-commands": (
        lambda t: ["experiment", "--out", str(t / "exp"), "--backend", "nope",
                   "--print-commands"], 2, "unknown backend 'nope'"),
}


@pytest.fixture(scope="module")
def place(tmp_path_factory) -> Path:  # type: ignore[no-untyped-def]
    from protocol.security import write_key_pair

    t = tmp_path_factory.mktemp("inputs")
    (t / "file").write_text("not a directory")
    (t / "dirconfig" / "config.json").mkdir(parents=True)
    (t / "list.json").write_text("[1, 2]")
    (t / "bad.key").write_text('public-key = "garbage"\n')
    (t / "corrupt.safetensors").write_bytes(np.random.default_rng(0).bytes(1000))
    write_key_pair(t / "k", "l")
    return t


@pytest.mark.parametrize("case", list(CASES))
def test_each_bad_input_is_one_line_before_anything_runs(place: Path, case: str) -> None:
    args, code, message = CASES[case]
    done = subprocess.run([*LAUNCH, *args(place)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    said = done.stdout + done.stderr
    assert done.returncode == code and "Traceback" not in said, said[-2000:]
    assert message in said, said[-2000:]
    assert not (place / "exp").exists()  # refused before the experiment wrote anything


def test_a_state_with_a_valid_digest_but_a_missing_key_is_a_clear_error(tmp_path: Path) -> None:
    from experiment.runs.run import train
    from experiment.design.config import with_overrides
    from learner.state import list_states, load_state, save_state

    config = with_overrides(quick_profile(), **{
        "total_frames": 600, "learner.learning_starts": 200, "acting.weight_period": 100,
        "acting.weight_lag": 100, "learner.credit_window": 400, "learner.state_period": 300,
        "eval.period": 0, "eval.final_episodes": 0})
    run = tmp_path / "run"
    train(config, run, progress=False, backend="numpy-dqn", evaluate_after=False)
    newest = list_states(run)[-1]
    arrays, state = load_state(newest)
    del state["files"]
    newest.unlink()
    save_state(run, int(state["frames"]), arrays, state)  # re-digested: only the key is missing
    (run / "learner_summary.json").unlink()  # a finished run's resume is refused before reading
    done = subprocess.run([*LAUNCH, "learner", "--resume", str(run), "--no-progress"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    said = done.stdout + done.stderr
    assert done.returncode == 1 and "Traceback" not in said, said[-2000:]
    assert "lacks what this learner needs (KeyError: 'files')" in said
