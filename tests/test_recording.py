"""Episode recordings: written by the recorder hooks, read back, re-simulated exactly; rollouts."""

import dataclasses
import json
import math

import numpy as np
import pytest

from experiment.runs.video import rollout
from game.env import CollisionAvoidanceEnv
from game.policy import EXPLOIT, EXPLORE, TRANSFER
from game.recording import (
    EpisodeRecorder, Recording, RecordingError, decode, encode, find_recording, load_recordings,
    resimulate,
)
from game.world import TASKS, Layout, Task
from protocol.checkpoint import CheckpointError, save_weights
from protocol.models import ArchSpec, init_params


def play(recorder, task="source", episodes=5, kind="train", seed=0, first_frame=0):
    """What the game loop does: reset, act, step, and call the recorder's three hooks."""
    env = CollisionAvoidanceEnv(task, "rays")
    rng = np.random.default_rng(seed)
    frames, played = first_frame, []
    env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            env.reset()
        recorder.start(episode, frames, kind, env.layout)
        total, done = 0.0, False
        while not done:
            # Mostly "straight on", so some episodes reach the goal, not only walls.
            action = 3 if rng.random() < 0.6 else int(rng.integers(7))
            _, reward, terminated, truncated, info = env.step(action)
            branch = int(rng.integers(3))
            recorder.step(action, reward, 1.0 - frames / 1e4, branch,
                          q_max=float(rng.normal()) if branch == EXPLOIT else None)
            total += reward
            frames += 1
            done = terminated or truncated
        recorder.end(info["outcome"], info["collided_with"], total)
        played.append((episode, info["outcome"], info["collided_with"], total, info["steps"]))
    return played


def test_recorded_episodes_reproduce_exactly(tmp_path):
    with EpisodeRecorder(tmp_path, every=1, task="source", obs="rays") as recorder:
        played = play(recorder, episodes=8)
    recordings = load_recordings(tmp_path)
    assert [(r.episode, r.outcome, r.collided_with, r.episode_return, r.steps)
            for r in recordings] == played
    assert {outcome for _, outcome, *_ in played} >= {"goal", "collision"}
    for recording in recordings:
        played = resimulate(recording)
        assert played.poses.shape == (recording.steps + 1, 3)
        assert played.returns[-1] == recording.episode_return
        assert tuple(played.poses[0]) == TASKS["source"].start
    frames = [r.frames for r in recordings]
    assert frames[0] == 0 and all(b - a == r.steps for a, b, r in
                                  zip(frames, frames[1:], recordings))


def test_every_keeps_every_nth_train_episode_and_all_eval_episodes(tmp_path):
    with EpisodeRecorder(tmp_path, every=3, task="source", obs="rays") as recorder:
        play(recorder, episodes=8)
        play(recorder, episodes=2, kind="eval", seed=5)
    assert [r.episode for r in load_recordings(tmp_path, "train")] == [0, 3, 6]
    assert [r.episode for r in load_recordings(tmp_path, "eval")] == [0, 1]
    lines = (tmp_path / "recordings" / "train.jsonl").read_text().splitlines()
    assert len(lines) == 3
    stored = json.loads(lines[0])
    assert set(stored["actions"]) <= set("0123456") and set(stored["branch"]) <= set("012")
    assert "rewards" not in stored and "task_spec" not in stored
    assert find_recording(tmp_path, 1, kind="eval").kind == "eval"


def test_missing_run_dir_and_unrecorded_episode_are_clear_errors(tmp_path):
    with pytest.raises(RecordingError, match=r"run directory .*nope does not exist"):
        load_recordings(tmp_path / "nope")
    with pytest.raises(RecordingError, match="episode 3 was not recorded; no train episodes"):
        find_recording(tmp_path, 3)
    with EpisodeRecorder(tmp_path, every=10, task="source", obs="rays") as recorder:
        play(recorder, episodes=25)
    with pytest.raises(RecordingError, match=r"episode 17 was not recorded; recorded train "
                                             r"episodes: 0, 10, 20 \(3 in all\)"):
        find_recording(tmp_path, 17)


def test_a_long_list_of_recorded_episodes_is_shortened(tmp_path):
    with EpisodeRecorder(tmp_path, every=1, task="source", obs="rays") as recorder:
        play(recorder, episodes=14)
    with pytest.raises(RecordingError, match=r"episodes: 0, 1, .*, 9, \.\.\., 13 \(14 in all\)"):
        find_recording(tmp_path, 99)


def test_a_custom_task_round_trips(tmp_path):
    task = Task("three", n_obstacles=3, obstacle_area=(60.0, 110.0, 340.0, 290.0),
                obstacle_radius=25.0, step_limit=120)
    with EpisodeRecorder(tmp_path, every=1, task=task, obs="rays", n_rays=16) as recorder:
        played = play(recorder, task=task, episodes=4)
    recordings = load_recordings(tmp_path)
    assert all(r.task == task and r.n_rays == 16 for r in recordings)
    assert all(r.layout.obstacles.shape == (3, 3) for r in recordings)
    assert [resimulate(r).returns[-1] for r in recordings] == [p[3] for p in played]
    assert "task_spec" in json.loads((tmp_path / "recordings" / "train.jsonl").read_text()
                                     .splitlines()[0])


def test_a_tampered_recording_does_not_reproduce():
    layout = Layout(np.array([[80.0, 200.0, 30.0], [320.0, 200.0, 30.0]]))
    recording = Recording(
        task=TASKS["target"], obs="rays", n_rays=24, episode=0, frames=0, kind="eval",
        layout=layout, actions=(3,) * 30, epsilon=(0.0,) * 30, branch=(EXPLOIT,) * 30,
        q_max=(None,) * 30, outcome="goal", collided_with=None, episode_return=-29.0 + 200.0)
    assert resimulate(recording).returns[-1] == 171.0  # straight up, between the obstacles
    with pytest.raises(RecordingError, match="does not reproduce: re-simulated outcome goal"):
        resimulate(dataclasses.replace(recording, episode_return=170.0))
    with pytest.raises(RecordingError, match="ended .goal. after 30 steps, the recording has 31"):
        resimulate(dataclasses.replace(recording, actions=(3,) * 31, epsilon=(0.0,) * 31,
                                       branch=(0,) * 31, q_max=(None,) * 31))
    with pytest.raises(RecordingError, match="re-simulated outcome None"):
        resimulate(dataclasses.replace(recording, actions=(3,) * 29, epsilon=(0.0,) * 29,
                                       branch=(0,) * 29, q_max=(None,) * 29))


def test_line_format_round_trips_exactly_and_rejects_bad_lines():
    layout = Layout(np.array([[math.pi * 50, 1 / 3 * 300, 30.0]]))
    recording = Recording(
        task=TASKS["source"], obs="pixels", n_rays=24, episode=7, frames=1234, kind="train",
        layout=layout, actions=(0, 6, 3), epsilon=(0.1234567891, 0.5, 1.0),
        branch=(EXPLOIT, EXPLORE, TRANSFER), q_max=(1.23456, None, -2.0), outcome="collision",
        collided_with="wall", episode_return=-902.0)
    back = decode(encode(recording))
    assert back.layout == layout and back.actions == recording.actions
    assert back.epsilon == (0.123457, 0.5, 1.0) and back.q_max == (1.2346, None, -2.0)
    assert dataclasses.replace(back, epsilon=recording.epsilon, q_max=recording.q_max) == recording
    line = json.loads(encode(recording))
    with pytest.raises(RecordingError, match="format version 99"):
        decode(json.dumps({**line, "version": 99}), "f:3")
    with pytest.raises(RecordingError, match="f:4: not a valid recording"):
        decode(json.dumps({**line, "actions": "01x"}), "f:4")
    with pytest.raises(RecordingError, match="differ in length"):
        decode(json.dumps({**line, "branch": "0"}))
    with pytest.raises(RecordingError, match="unknown task"):
        decode(json.dumps({**line, "task": "moon"}))
    with pytest.raises(RecordingError, match="g:1: not a valid recording: no 'layout' field"):
        decode(json.dumps({k: v for k, v in line.items() if k != "layout"}), "g:1")
    with pytest.raises(RecordingError, match="not a JSON object"):
        decode("[1, 2]")


def test_a_torn_last_line_is_skipped_and_cut_before_appending(tmp_path):
    with EpisodeRecorder(tmp_path, every=1, task="source", obs="rays") as recorder:
        play(recorder, episodes=2)
    path = tmp_path / "recordings" / "train.jsonl"
    path.write_text(path.read_text() + '{"version": 1, "kind": "tr')  # a crash mid-write
    assert [r.episode for r in load_recordings(tmp_path)] == [0, 1]
    with EpisodeRecorder(tmp_path, every=1, task="source", obs="rays") as recorder:
        play(recorder, episodes=1, seed=9)  # a resumed run writes episode 0 again
    assert [r.episode for r in load_recordings(tmp_path)] == [0, 1, 0]
    assert find_recording(tmp_path, 0).frames == 0 and path.read_text().endswith("}\n")


def test_recorder_rejects_a_return_that_is_not_the_sum_of_its_rewards(tmp_path):
    recorder = EpisodeRecorder(tmp_path, every=1, task="source", obs="rays")
    recorder.start(0, 0, "train", Layout(np.array([[200.0, 200.0, 30.0]])))
    recorder.step(3, -1.0, 1.0, EXPLORE)
    with pytest.raises(ValueError, match="not the sum of the step rewards"):
        recorder.end("timeout", None, -2.0)
    with pytest.raises(ValueError, match="every must be >= 1"):
        EpisodeRecorder(tmp_path, every=0, task="source", obs="rays")


def _checkpoint(path, arch, seed=0):
    return save_weights(path, arch, init_params(arch, np.random.default_rng(seed)),
                        {"version": 5000})


def test_rollout_of_a_rays_checkpoint_is_greedy_and_reproduces(tmp_path):
    path = _checkpoint(tmp_path / "mlp.safetensors", ArchSpec("dueling_mlp", (27,), 7, (32, 32)))
    recording = rollout(path, "target", seed=3)
    assert recording.kind == "eval" and recording.frames == 5000 and recording.obs == "rays"
    assert set(recording.branch) == {EXPLOIT} and set(recording.epsilon) == {0.0}
    assert all(q is not None for q in recording.q_max)
    assert resimulate(recording).returns[-1] == recording.episode_return
    env = CollisionAvoidanceEnv("target", "rays")
    env.reset(seed=3)
    assert recording.layout == env.layout  # the layout is the seed's
    assert rollout(path, "target", seed=3) == recording


def test_rollout_of_a_pixels_checkpoint_plays_on_pixels(tmp_path):
    arch = ArchSpec("nature_dueling_cnn", (4, 84, 84), 7)
    path = _checkpoint(tmp_path / "cnn.safetensors", arch)
    short = dataclasses.replace(TASKS["source"], name="short", step_limit=8)
    recording = rollout(path, short, seed=1)
    assert recording.obs == "pixels" and recording.steps <= 8 and recording.task == short
    resimulate(recording)
    with pytest.raises(CheckpointError, match="is a pixels network .* cannot act on rays"):
        rollout(path, "source", seed=1, obs="rays")


def test_rollout_refuses_a_network_that_does_not_fit(tmp_path):
    path = _checkpoint(tmp_path / "mlp16.safetensors", ArchSpec("dueling_mlp", (19,), 7, (8,)))
    with pytest.raises(CheckpointError, match=r"shape \(19,\) but a rays game with 24 rays"):
        rollout(path, "source", seed=0)
    assert rollout(path, "source", seed=0, n_rays=16).n_rays == 16
    with pytest.raises(CheckpointError, match="does not exist"):
        rollout(tmp_path / "missing.safetensors", "source", seed=0)
