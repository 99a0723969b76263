"""Issue 17, finding 9: each input that gave a traceback, or was accepted to fail later, is now
one line naming what is wrong, before anything runs. Exit 2 is a usage error (click), 1 a
refusal of the command itself."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiment.design.config import quick_profile, save_config, to_dict

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = [sys.executable, str(ROOT / "launch.py")]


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

    t = tmp_path_factory.mktemp("gaps")
    (t / "file").write_text("not a directory")
    (t / "dirconfig" / "config.json").mkdir(parents=True)
    (t / "list.json").write_text("[1, 2]")
    (t / "bad.key").write_text('public-key = "garbage"\n')
    (t / "corrupt.safetensors").write_bytes(np.random.default_rng(0).bytes(1000))
    write_key_pair(t / "k", "l")
    return t


@pytest.mark.parametrize("case", list(CASES))
def test_each_gap_is_one_line_before_anything_runs(place: Path, case: str) -> None:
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
