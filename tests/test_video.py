"""Videos of episodes: frame count, size, codec, pixel format and what a decoded frame shows."""

import re
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image, ImageSequence

from experiment.runs.video import replay as replay_command
from game.policy import EXPLOIT, EXPLORE, TRANSFER
from game.recording import EpisodeRecorder, Recording, resimulate
from game.render import AGENT, GOAL, OBSTACLE
from game.video import (BRANCH_COLOURS, PANEL_HEIGHT, PATH_SHADE, gif_duration, render_frames,
                        write_video)
from game.world import TASKS, Layout
from launch import cli
from protocol.checkpoint import save_weights
from protocol.models import ArchSpec, init_params
from tests.test_candidates import ARCH, finished_run

ROOT = Path(__file__).resolve().parents[1]
STEPS = 30  # straight up at 10 px per frame from y = 40: the goal (y >= 340) at step 30
OBSTACLES = np.array([[80.0, 200.0, 30.0], [320.0, 200.0, 30.0]])


@pytest.fixture(scope="module")
def recording():
    branch = tuple((EXPLOIT, EXPLORE, TRANSFER)[t % 3] for t in range(STEPS))
    return Recording(
        task=TASKS["target"], obs="rays", n_rays=24, episode=40, frames=12_000, kind="train",
        layout=Layout(OBSTACLES), actions=(3,) * STEPS, epsilon=(0.25,) * STEPS, branch=branch,
        q_max=(None,) * STEPS, outcome="goal", collided_with=None,
        episode_return=-(STEPS - 1) + 200.0)


def decode(path):
    """(frames, stderr of ``ffmpeg -i``) with the ffmpeg that imageio-ffmpeg ships."""
    ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
    info = subprocess.run([ffmpeg, "-hide_banner", "-i", str(path)], capture_output=True,
                          text=True).stderr
    size = re.search(r"Video: .*?, (\d+)x(\d+)", info)
    width, height = int(size[1]), int(size[2])
    raw = subprocess.run([ffmpeg, "-v", "error", "-i", str(path), "-f", "rawvideo", "-pix_fmt",
                          "rgb24", "-"], capture_output=True, check=True).stdout
    return np.frombuffer(raw, np.uint8).reshape(-1, height, width, 3), info


def test_mp4_has_every_step_and_the_hold_in_h264_yuv420p(recording, tmp_path):
    path = tmp_path / "episode.mp4"
    fps = 10
    written = write_video(render_frames(resimulate(recording), fps=fps), path, fps)
    frames, info = decode(path)
    assert written == len(frames) == STEPS + fps
    assert frames.shape[1:] == (400 + PANEL_HEIGHT, 400, 3)
    assert re.search(r"Video: h264 .*yuv420p", info), info

    def near(frame, col, row, rgb):
        return np.abs(frame[row, col].astype(int) - rgb).max() <= 40

    for t in (0, 12, STEPS - 1):
        frame, y = frames[t], 40 + 10 * t  # frame t: the pose where action t was chosen
        assert near(frame, 200, 400 - y + 5, AGENT), t  # below the centre: clear of the heading
        assert near(frame, 80, 200, OBSTACLE) and near(frame, 320, 200, OBSTACLE)
        assert near(frame, 200, 400 - 362, GOAL)
    # Behind the agent, its path: each move in the colour of its branch (dimmed).
    path_pixel = frames[20][400 - 45, 200].astype(int)
    assert np.abs(path_pixel - PATH_SHADE * np.array(BRANCH_COLOURS[EXPLOIT])).max() <= 40
    # The held frames all show the outcome band over the middle of the scene.
    assert np.abs(frames[-1].astype(int) - frames[-fps]).mean() < 1.0
    assert not np.array_equal(frames[STEPS - 1, :400], frames[STEPS, :400])


def test_frames_scale_and_stay_even_sized(recording):
    frames = list(render_frames(resimulate(recording), scale=1.25, hold_seconds=0.5, fps=4))
    assert len(frames) == STEPS + 2
    assert frames[0].shape == (500 + 80, 500, 3) and frames[0].dtype == np.uint8
    with pytest.raises(ValueError, match="scale must be >= 1"):
        next(render_frames(resimulate(recording), scale=0.5))


def test_gif_has_every_second_frame(recording, tmp_path):
    path = tmp_path / "episode.gif"
    written = write_video(render_frames(resimulate(recording), hold_seconds=1.0, fps=10), path, 10)
    with Image.open(path) as gif:
        durations = [frame.info["duration"] for frame in ImageSequence.Iterator(gif)]
        assert gif.size == (400, 400 + PANEL_HEIGHT)
    # Identical frames (the hold) are one frame of their summed duration, and the count
    # returned is the file's (issue 29: a message said 72 frames of a 58-frame file).
    assert written == len(durations) == STEPS // 2 + 1
    assert sum(durations) == (STEPS + 10) // 2 * 200
    frames = iio.imread(path, index=None)
    assert np.abs(frames[0][200, 80, :3].astype(int) - OBSTACLE).max() <= 40
    assert np.abs(frames[0][400 - 362, 200, :3].astype(int) - GOAL).max() <= 40


def test_gif_timing_is_exact_at_30_fps(recording, tmp_path):
    # 66.7 ms a GIF frame cannot be stored (centiseconds): the delays alternate so that the
    # running total stays on the clock, instead of 60 ms each (11% fast).
    assert [gif_duration(i, 30) for i in range(6)] == [70, 60, 70, 70, 60, 70]
    path = tmp_path / "episode.gif"
    frames = list(render_frames(resimulate(recording), hold_seconds=1.0, fps=30))
    written = write_video(frames, path, 30)
    with Image.open(path) as gif:
        durations = [frame.info["duration"] for frame in ImageSequence.Iterator(gif)]
    assert written == len(durations)
    kept = (len(frames) + 1) // 2  # every second video frame
    assert abs(sum(durations) - kept * 2000 / 30) < 10  # within one centisecond overall


def test_an_unknown_extension_is_a_clear_error(recording, tmp_path):
    with pytest.raises(ValueError, match=r"unknown extension '\.avi'; use \.mp4, \.webm or \.gif"):
        write_video(render_frames(resimulate(recording)), tmp_path / "episode.avi")


def test_replay_command_lists_renders_and_explains_errors(tmp_path):
    from tests.test_recording import play

    with EpisodeRecorder(tmp_path, every=2, task="source", obs="rays") as recorder:
        play(recorder, episodes=5)
    runner = CliRunner()
    listed = runner.invoke(replay_command, [str(tmp_path), "--list"])
    assert listed.exit_code == 0, listed.output
    assert [line.split()[:2] for line in listed.output.splitlines()[1:]] == [
        ["train", "0"], ["train", "2"], ["train", "4"]]
    only = runner.invoke(replay_command, [str(tmp_path), "--list", "--kind", "train"])
    assert only.exit_code == 0 and len(only.output.splitlines()) == 4
    none = runner.invoke(replay_command, [str(tmp_path), "--list", "--kind", "eval"])
    assert none.exit_code == 1 and "no eval episodes were recorded" in none.output
    out = tmp_path / "e2.gif"
    made = runner.invoke(replay_command, [str(tmp_path), "--episode", "2", "--out", str(out),
                                          "--hold", "0"])
    assert made.exit_code == 0 and out.stat().st_size > 0, made.output
    missing = runner.invoke(replay_command, [str(tmp_path), "--episode", "3", "--out", str(out)])
    assert missing.exit_code == 1
    assert "Error: episode 3 was not recorded; recorded train episodes: 0, 2, 4 (3 in all)" in \
        missing.output
    nodir = runner.invoke(replay_command, [str(tmp_path / "nope"), "--list"])
    assert nodir.exit_code == 1 and "does not exist" in nodir.output
    cnn = tmp_path / "cnn.safetensors"
    arch = ArchSpec("nature_dueling_cnn", (4, 84, 84), 7)
    save_weights(cnn, arch, init_params(arch, np.random.default_rng(0)), {})
    wrong = runner.invoke(replay_command, ["--checkpoint", str(cnn), "--obs", "rays", "--out",
                                           str(tmp_path / "x.mp4")])
    assert wrong.exit_code == 1 and "is a pixels network" in wrong.output
    absent = runner.invoke(replay_command, ["--checkpoint", str(tmp_path / "no.safetensors"),
                                            "--out", str(tmp_path / "x.mp4")])
    assert absent.exit_code == 1 and "does not exist" in absent.output
    assert runner.invoke(replay_command, ["--help"]).exit_code == 0


def test_webm_is_vp9_and_reads_back(recording, tmp_path):
    path = tmp_path / "episode.webm"
    written = write_video(render_frames(resimulate(recording), hold_seconds=0.0, fps=30), path)
    assert path.read_bytes()[:4] == b"\x1a\x45\xdf\xa3"  # EBML: a Matroska/WebM file
    reader = imageio.get_reader(str(path), format="FFMPEG")
    try:
        assert reader.get_meta_data()["codec"] == "vp9"
        assert sum(1 for _ in reader) == written
    finally:
        reader.close()


def test_replay_command_plays_a_fresh_greedy_episode(tmp_path):
    mlp = tmp_path / "mlp.safetensors"
    arch = ArchSpec("dueling_mlp", (27,), 7, (16,))
    save_weights(mlp, arch, init_params(arch, np.random.default_rng(1)), {})
    out = tmp_path / "greedy.mp4"
    made = CliRunner().invoke(replay_command, ["--checkpoint", str(mlp), "--task", "target",
                                               "--seed", "4", "--out", str(out)])
    assert made.exit_code == 0, made.output
    # Labelled by what played it: the checkpoint and the layout's seed, not "eval episode 0".
    assert made.output.startswith(f"{out}: a fresh greedy episode of {mlp} (trained 0 frames), "
                                  "layout seed 4,") and out.stat().st_size > 0
    from experiment.runs.video import rollout
    from game.recording import resimulate
    from game.video import render_frames

    episode = resimulate(rollout(mlp, "target", 4))
    plain = next(render_frames(episode))
    labelled = next(render_frames(episode, title="greedy, seed 4", source=mlp.name))
    assert plain.shape == labelled.shape and (plain != labelled).any()
    clutter = CliRunner().invoke(replay_command, ["--checkpoint", str(mlp), "--task", "clutter",
                                                  "--out", str(tmp_path / "c.gif"), "--hold", "0"])
    assert clutter.exit_code == 0, clutter.output


def test_rendering_loads_pygame_quietly():
    code = ("import game.video, game.recording, sys; "
            "print('torch' in sys.modules, 'pygame' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False True" and "pygame" not in out.stdout + out.stderr.lower()
    code = "import game.recording, sys; print('pygame' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"  # recording and re-simulation need no pygame


def test_replay_list_shows_the_frames_the_evaluated_weights_were_trained_on(tmp_path):
    from experiment.runs.evaluate import evaluate, play  # greedy episodes, recorded

    run, weights = finished_run(tmp_path)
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
