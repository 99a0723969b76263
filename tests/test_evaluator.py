"""The evaluator: snapshots at fixed frame counts, eval.jsonl, the best checkpoint, resumes."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiment.design.config import EvalConfig, save_config
from experiment.runs.evaluate import play, wilson_interval
from experiment.runs.evaluator import (
    BEST, EVAL_LOG, Evaluator, better, pending, read_points, snapshot_path, weights_digest,
)
from experiment.runs.run import train
from protocol.checkpoint import load_weights, save_weights
from protocol.models import ArchSpec, init_params
from tests.test_resume import BACKEND, episode_rows, interrupted_run, resume_config
from tests.test_split_training import params_bytes, short_config

ROOT = Path(__file__).resolve().parents[1]
RAYS = ArchSpec("dueling_mlp", (27,), 7, (32, 32))


def write_snapshot(run_dir: Path, frame: int, seed: int) -> dict[str, np.ndarray]:
    params = init_params(RAYS, np.random.default_rng(seed))
    save_weights(snapshot_path(run_dir, frame), RAYS, params, {"version": frame, "updates": frame // 2})
    return params


def evaluator(run_dir: Path, episodes: int = 4) -> Evaluator:
    return Evaluator(run_dir, "source", 24, episodes, EvalConfig().layout_seed)


# ------------------------------------------------------------------------------- pure parts
@pytest.mark.parametrize("successes, n, low, high", [
    (0, 50, 0.0, 0.0714), (50, 50, 0.9286, 1.0), (25, 50, 0.3664, 0.6336), (45, 50, 0.7864, 0.9565),
])
def test_wilson_interval_table(successes, n, low, high):
    got = wilson_interval(successes, n)
    assert got == pytest.approx((low, high), abs=1e-4)


def test_wilson_interval_of_nothing_is_nan():
    assert all(np.isnan(wilson_interval(0, 0)))


@pytest.mark.parametrize("point, than, want", [
    ({"success_rate": 0.9, "mean_return": 0.0}, None, True),
    ({"success_rate": 0.9, "mean_return": 0.0}, {"success_rate": 0.8, "mean_return": 50.0}, True),
    ({"success_rate": 0.9, "mean_return": 10.0}, {"success_rate": 0.9, "mean_return": 5.0}, True),
    ({"success_rate": 0.9, "mean_return": 5.0}, {"success_rate": 0.9, "mean_return": 5.0}, False),
    ({"success_rate": 0.8, "mean_return": 99.0}, {"success_rate": 0.9, "mean_return": 5.0}, False),
])
def test_best_tie_rule_success_then_return_then_the_earlier(point, than, want):
    assert better(point, than) is want


def test_the_same_weights_give_the_same_result_and_layouts_do_not_depend_on_the_network():
    a, b = init_params(RAYS, np.random.default_rng(1)), init_params(RAYS, np.random.default_rng(2))
    first, again = play(RAYS, a, episodes=6, seed=11), play(RAYS, a, episodes=6, seed=11)
    assert first == again
    from game.recording import EpisodeRecorder  # noqa: F401  (the recorder sees the layouts)

    class Layouts:
        def __init__(self):
            self.seen = []

        def start(self, episode, frames, kind, layout):
            self.seen.append(repr(layout))

        def step(self, *args):
            pass

        def end(self, *args):
            pass

    la, lb = Layouts(), Layouts()
    play(RAYS, a, episodes=6, seed=11, recorder=la)
    play(RAYS, b, episodes=6, seed=11, recorder=lb)
    assert la.seen == lb.seen and len(set(la.seen)) == 6


# ------------------------------------------------------------------------------- the evaluator
def test_points_in_frame_order_with_their_fields_and_snapshots_consumed(tmp_path):
    for frame, seed in ((1_000, 1), (500, 2), (1_500, 3)):
        write_snapshot(tmp_path, frame, seed)
    (tmp_path / "eval" / "not-a-snapshot.txt").write_text("x")
    points = evaluator(tmp_path).run(follow=False)
    assert [p["frame"] for p in points] == [500, 1_000, 1_500]
    assert read_points(tmp_path / EVAL_LOG) == points
    for p in points:
        assert p["updates"] == p["frame"] // 2 and p["episodes"] == 4
        assert sum(p["outcomes"].values()) == 4
        assert p["success_rate"] == p["outcomes"].get("goal", 0) / 4
    assert pending(tmp_path) == []
    # best.safetensors holds the best point's weights, named in its metadata
    _, params, meta = load_weights(tmp_path / BEST)
    best = max(points, key=lambda p: (p["success_rate"], p["mean_return"], -p["frame"]))
    assert int(meta["eval_frame"]) == best["frame"]
    assert weights_digest(params) == best["weights_sha256"]


def test_a_snapshot_written_again_is_not_evaluated_twice(tmp_path):
    write_snapshot(tmp_path, 500, 1)
    write_snapshot(tmp_path, 1_000, 2)
    evaluator(tmp_path).run(follow=False)
    before = (tmp_path / EVAL_LOG).read_text()
    write_snapshot(tmp_path, 1_000, 2)  # a resumed learner writes the same weights again
    write_snapshot(tmp_path, 1_500, 3)
    points = evaluator(tmp_path).run(follow=False)  # a restarted evaluator, too
    assert [p["frame"] for p in points] == [500, 1_000, 1_500]
    assert (tmp_path / EVAL_LOG).read_text().startswith(before)


def test_other_weights_at_a_known_frame_drop_the_points_from_there(tmp_path):
    for frame, seed in ((500, 1), (1_000, 2), (1_500, 3)):
        write_snapshot(tmp_path, frame, seed)
    old = evaluator(tmp_path).run(follow=False)
    new = write_snapshot(tmp_path, 1_000, 9)  # the run took another course from 1,000 frames
    points = evaluator(tmp_path).run(follow=False)
    assert [p["frame"] for p in points] == [500, 1_000]
    assert points[0] == old[0] and points[1]["weights_sha256"] == weights_digest(new)


def test_a_line_cut_short_by_a_crash_is_dropped_and_the_point_played_again(tmp_path):
    write_snapshot(tmp_path, 500, 1)
    evaluator(tmp_path).run(follow=False)
    whole = (tmp_path / EVAL_LOG).read_text()
    write_snapshot(tmp_path, 1_000, 2)
    with (tmp_path / EVAL_LOG).open("a") as f:
        f.write('{"frame": 1000, "succ')  # the crash
    points = evaluator(tmp_path).run(follow=False)
    assert [p["frame"] for p in points] == [500, 1_000]
    assert (tmp_path / EVAL_LOG).read_text().startswith(whole)


def test_follow_waits_for_the_learners_end_and_times_out_without_it(tmp_path):
    write_snapshot(tmp_path, 500, 1)
    with pytest.raises(TimeoutError, match="no new snapshot"):
        evaluator(tmp_path).run(follow=True, idle_timeout=0.3, poll=0.05)
    (tmp_path / "eval" / "END").write_text("{}")
    assert [p["frame"] for p in evaluator(tmp_path).run(follow=True, idle_timeout=5)] == [500]


# ------------------------------------------------------------------------------- in a real run
@pytest.fixture(scope="module")
def with_and_without(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    runs = {}
    for name, period in (("on", 500), ("off", 0), ("again", 500)):
        config = short_config(**{"eval.period": period, "eval.episodes": 5})
        runs[name] = root / name
        train(config, runs[name], device="cpu", backend=BACKEND, progress=False,
              evaluate_after=False)
    return runs


def test_evaluation_never_changes_what_is_trained(with_and_without):
    on, off = with_and_without["on"], with_and_without["off"]
    assert episode_rows(on) == episode_rows(off)
    final = "checkpoints/final.safetensors"
    assert params_bytes(on / final) == params_bytes(off / final)
    assert not (off / EVAL_LOG).exists() and not (off / BEST).exists()


def test_every_run_has_its_curve_and_the_same_run_the_same_curve(with_and_without):
    on, again = with_and_without["on"], with_and_without["again"]
    points = read_points(on / EVAL_LOG)
    assert [p["frame"] for p in points] == list(range(500, 3_001, 500))
    # The weights after exactly 3,000 frames are the final ones.
    _, final, _ = load_weights(on / "checkpoints" / "final.safetensors")
    assert points[-1]["weights_sha256"] == weights_digest(final)
    assert points[-1]["updates"] == len(range(500, 3_001, 2))
    assert (on / EVAL_LOG).read_bytes() == (again / EVAL_LOG).read_bytes()
    assert params_bytes(on / BEST) == params_bytes(again / BEST)
    assert pending(on) == [] and (on / "eval" / "END").is_file()


def test_a_killed_learner_resumed_gives_the_same_curve_without_gaps_or_duplicates(tmp_path):
    config = resume_config(**{"eval.period": 500, "eval.episodes": 5})

    def evaluate_what_is_there(run_dir: Path) -> None:  # between the kill and the resume
        Evaluator.of(config, run_dir).run(follow=False)

    run_dir, _, resumed_out, _ = interrupted_run(tmp_path, lambda p: p.send_signal(signal.SIGKILL),
                                                 config=config, after_stop=evaluate_what_is_there)
    assert "resumed from" in resumed_out
    points = Evaluator.of(config, run_dir).run(follow=False)
    assert [p["frame"] for p in points] == list(range(500, 6_001, 500))
    reference = tmp_path / "reference"
    train(config, reference, device="cpu", backend=BACKEND, progress=False, evaluate_after=False)
    assert (run_dir / EVAL_LOG).read_bytes() == (reference / EVAL_LOG).read_bytes()


def test_evaluator_command_by_hand(tmp_path):
    config = short_config(**{"eval.period": 500, "eval.episodes": 3})
    save_config(config, tmp_path / "config.json")
    write_snapshot(tmp_path, 500, 1)
    (tmp_path / "eval" / "END").write_text("{}")
    out = subprocess.run([sys.executable, str(ROOT / "launch.py"), "evaluator", str(tmp_path)],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "1 points" in out.stderr and "best.safetensors" in out.stderr
    bad = subprocess.run([sys.executable, str(ROOT / "launch.py"), "evaluator",
                          str(tmp_path / "nowhere")], capture_output=True, text=True, timeout=120,
                         cwd=ROOT)
    assert bad.returncode == 1 and "error: evaluator:" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_the_progress_line_shows_the_latest_point(tmp_path):
    from learner.output import EvalPoint

    latest = EvalPoint(tmp_path)
    assert latest.line() == ""
    write_snapshot(tmp_path, 2_500, 1)
    point = evaluator(tmp_path).run(follow=False)[-1]
    shown = latest.line()
    assert shown == f" | eval {point['success_rate']:.0%} at 2,500"
    with (tmp_path / EVAL_LOG).open("a") as f:
        f.write('{"frame": 5000, "succ')  # being written: the last whole point stays shown
    import os
    os.utime(tmp_path / EVAL_LOG, (1, 1))
    assert latest.line() == shown


def test_plot_draws_one_run_or_several(with_and_without, tmp_path):
    on, off = with_and_without["on"], with_and_without["off"]
    launch = [sys.executable, str(ROOT / "launch.py"), "plot"]
    out = tmp_path / "curve.png"
    done = subprocess.run([*launch, str(on), str(off), "--out", str(out), "--label", "eval on",
                           "--label", "eval off"], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    # the run without an evaluator is named, with what to do, instead of an empty panel alone
    assert f"note: {off} has no evaluation points" in done.stderr
    assert f"note: {on} " not in done.stderr
    single = tmp_path / "one.png"
    assert subprocess.run([*launch, str(on), "--out", str(single)], capture_output=True,
                          timeout=120, cwd=ROOT).returncode == 0 and single.is_file()
    labels = subprocess.run([*launch, str(on), str(off), "--label", "a"], capture_output=True,
                            text=True, timeout=120, cwd=ROOT)
    assert labels.returncode == 2 and "1 --label for 2 run directories" in labels.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = subprocess.run([*launch, str(empty), "--out", str(tmp_path / "x.png")],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode == 1 and "not a run directory" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_a_snapshot_written_again_while_it_is_played_is_not_lost(tmp_path):
    """A resumed learner (new games) writes frame 500 again while the old one is being played:
    the new file is played in its turn and replaces the old course's point."""
    write_snapshot(tmp_path, 500, 1)
    ev = evaluator(tmp_path)
    real_play = ev.evaluate_snapshot

    def play_while_rewritten(frame, path):
        new = write_snapshot(tmp_path, 500, 9)  # the learner, meanwhile
        play_while_rewritten.new = new
        return real_play(frame, path)

    ev.evaluate_snapshot = play_while_rewritten
    assert ev.step()
    ev.evaluate_snapshot = real_play
    assert [p["frame"] for p in ev.run(follow=False)] == [500]
    assert ev.points[0]["weights_sha256"] == weights_digest(play_while_rewritten.new)
    assert pending(tmp_path) == []


def test_a_snapshot_left_half_played_goes_back_in_the_queue(tmp_path):
    write_snapshot(tmp_path, 500, 1)
    snapshot = snapshot_path(tmp_path, 500)
    snapshot.rename(snapshot.with_name(".playing-" + snapshot.name))  # an evaluator died here
    assert [p["frame"] for p in evaluator(tmp_path).run(follow=False)] == [500]
    assert list((tmp_path / "eval").iterdir()) == []
