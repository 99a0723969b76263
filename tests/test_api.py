"""The Python API (``experiment/api.py``): its documented examples run as written, and each
function gives what the command line's code path gives (the same summary, the same episodes).

One tiny run (1,500 frames, numpy-dqn, an evaluation point every 500 frames; ~6 s on 2 cores)
is trained by running :func:`experiment.api.train`'s own docstring example, in a temporary
directory; the other functions' examples are then run against that run.
"""

from __future__ import annotations

import doctest
import json
import os
from pathlib import Path

import numpy as np
import pytest

from experiment import api
from experiment.runs.evaluate import evaluate as cli_evaluate
from experiment.runs.video import rollout
from experiment.runs.settings import OptionConflict
from protocol.checkpoint import CheckpointError


def _run_example(function, globs: dict, where: Path) -> dict:
    """Run the docstring example of ``function`` in directory ``where``; fail on any mismatch;
    return the names it left (``run`` after train's)."""
    test = doctest.DocTestFinder(recurse=False).find(function, globs=dict(globs))[0]
    assert test.examples, f"{function.__name__} has no example"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    before = os.getcwd()
    os.chdir(where)
    try:
        runner.run(test, clear_globs=False)
    finally:
        os.chdir(before)
    assert runner.failures == 0, f"{function.__name__}'s docstring example fails (see above)"
    return test.globs


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("api")


@pytest.fixture(scope="module")
def run(work) -> api.TrainResult:
    """train's docstring example, run: a default run directory under ``work``/runs."""
    found = _run_example(api.train, {"train": api.train}, work)["run"]
    # Relative, as the command line's default; made absolute for the tests that leave ``work``.
    return api.TrainResult(work / found.run_dir, found.summary)


def test_train_is_the_train_command(run):
    written = json.loads((run.run_dir / "learner_summary.json").read_text())
    assert {k: run.summary[k] for k in written} == written  # the learner's summary, as written
    assert (run.run_dir / "DONE").is_file() and run.final_checkpoint.is_file()
    assert run.summary["eval"]["episodes"] == 100  # the final greedy evaluation ran
    assert run.best_checkpoint is not None  # an evaluator ran (eval.period 500)
    assert run.headline()[0].startswith("trained 1,500 frames")


def test_train_refuses_what_the_command_line_refuses(tmp_path):
    with pytest.raises(ValueError, match="unknown backend 'nope'"):
        api.train(backend="nope", run_dir=tmp_path / "a")
    with pytest.raises(ValueError, match="no field 'perod'"):
        api.train(settings={"eval.perod": 5}, run_dir=tmp_path / "b")
    with pytest.raises(OptionConflict, match="--frames"):
        api.train(resume=tmp_path, frames=100)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # nothing written


def test_load_policy_example_and_its_actions(run, work):
    _run_example(api.load_policy, {"load_policy": api.load_policy, "run": run}, work)
    policy = api.load_policy(run.final_checkpoint)
    assert policy.obs == "rays" and policy.n_rays == 24
    observations = np.random.default_rng(0).uniform(-1, 1, (5, *policy.arch.in_shape))
    batch = policy.q_values(observations)
    assert batch.shape == (5, 7)
    for row, obs in zip(batch, observations):
        np.testing.assert_allclose(policy.q_values(obs), row, rtol=1e-5, atol=1e-5)
        assert policy.act(obs) == int(np.argmax(policy.q_values(obs)))


def test_load_policy_of_a_missing_file_names_what_the_run_holds(run):
    with pytest.raises(CheckpointError, match="does not exist"):
        api.load_policy(run.run_dir / "checkpoints" / "nope.safetensors")


def test_evaluate_example_and_the_command_lines_episodes(run, work):
    _run_example(api.evaluate, {"evaluate": api.evaluate, "run": run}, work)
    by_file = api.evaluate(run.best_checkpoint, task="target", episodes=30, seed=7)
    by_policy = api.evaluate(api.load_policy(run.best_checkpoint), task="target", episodes=30,
                             seed=7)
    by_cli = cli_evaluate(run.best_checkpoint, task="target", episodes=30, seed=7)
    assert by_file == by_policy == by_cli  # the same layouts, actions and outcomes
    assert sum(by_file["outcomes"].values()) == 30


def test_record_video_example_and_the_replay_episode(run, work):
    _run_example(api.record_video, {"record_video": api.record_video, "run": run}, work)
    video = api.record_video(run.final_checkpoint, work / "seed3.gif", task="target", seed=3)
    episode = rollout(run.final_checkpoint, "target", 3)  # replay --checkpoint's episode
    assert (video["steps"], video["outcome"]) == (episode.steps, episode.outcome)
    # A GIF merges identical frames (the held last one), so frames are not steps + hold here.
    assert video["frames"] > 1 and (work / "seed3.gif").stat().st_size > 1000
    with pytest.raises(ValueError, match="use a .mp4, .webm or .gif"):
        api.record_video(run.final_checkpoint, work / "x.avi")
