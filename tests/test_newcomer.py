"""Issue 29's newcomer findings: start-up waits that say what they wait for, and how long."""

from __future__ import annotations

import pytest

import game.uplink
from experiment.design.config import quick_profile
from experiment.runs.keys import KEYS_WAIT
from game.client import HANDSHAKE_WAIT, GameClient
from protocol.transport import PeerTimeout
from experiment.runs.run import free_endpoint


def test_start_up_waits_are_long_enough_for_a_loaded_machine() -> None:
    # Issue 29: "waiting for the learner ... (45 of 60 s)" on a loaded machine; 15 s more and
    # train failed. Minutes, and the same for the keys as for the Welcome.
    assert HANDSHAKE_WAIT >= 180 and KEYS_WAIT == HANDSHAKE_WAIT


def test_a_game_without_its_learner_counts_the_whole_wait_to_the_deadline_it_keeps(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(game.uplink, "WAIT_NOTICE", 0.4)
    config = quick_profile()
    client = GameClient(config.env, config.acting, seed=0, config_hash="x",
                        endpoint=free_endpoint(), handshake_timeout=2.0, progress=False)
    with pytest.raises(PeerTimeout):
        client.run(10)
    lines = [line for line in capsys.readouterr().err.splitlines() if "waiting for" in line]
    assert len(lines) >= 2, lines
    # Every notice names the same total, the one waited; the waited part grows.
    assert all(line.endswith("of 2 s)") for line in lines), lines
    waited = [float(line.rsplit("(", 1)[1].split()[0]) for line in lines]
    assert waited == sorted(waited) and waited[-1] <= 2


# --------------------------------------------------------------------- train waits for the evaluator
class FakeChild:
    """A child process that exits with ``code`` once ``until()`` is true."""

    def __init__(self, until, code: int = 0) -> None:  # type: ignore[no-untyped-def]
        self.until, self.code = until, code

        self.terminated = False

    def poll(self) -> int | None:
        return self.code if self.until() else None

    def terminate(self) -> None:
        self.terminated, self.code, self.until = True, -15, lambda: True

    def wait(self, timeout: float | None = None) -> int:
        return self.code


def test_train_says_it_waits_for_the_evaluator_and_keeps_that_time_apart(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import io
    import time

    from experiment.runs.waiting import wait_for
    from protocol.checkpoint import snapshot_path
    from protocol.progress import ProgressLine

    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    for frame in (2_500, 5_000, 7_500):
        snapshot_path(run, frame).write_bytes(b"")
    (run / "eval" / ".playing-frames_000001000.safetensors").write_bytes(b"")
    t0 = time.monotonic()
    trained = lambda: time.monotonic() - t0 > 0.3  # noqa: E731
    evaluated = lambda: time.monotonic() - t0 > 2.0  # noqa: E731
    out = io.StringIO()
    failure, wall = wait_for({"learner": FakeChild(trained), "game": FakeChild(trained),
                              "evaluator": FakeChild(evaluated)}, run,
                             ProgressLine(stream=out, log_interval=10.0), poll=0.05)
    assert failure == ""
    assert 0.3 <= wall.training < 1.0 and 1.0 <= wall.evaluator_after < 2.5
    said = out.getvalue()
    assert "waiting for the evaluator: 4 snapshots left" in said, said


def test_an_evaluator_left_behind_goes_on_at_the_ordinary_priority(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    import time

    from experiment.runs.waiting import wait_for
    from protocol.checkpoint import snapshot_path
    from protocol.progress import ProgressLine

    for frames in ((2_500, 5_000), (2_500,)):
        run = tmp_path / str(len(frames))
        (run / "eval").mkdir(parents=True)
        for frame in frames:
            snapshot_path(run, frame).write_bytes(b"")
        niced = FakeChild(lambda: False)
        started: list[FakeChild] = []

        def unniced() -> FakeChild:
            t0 = time.monotonic()
            started.append(FakeChild(lambda: time.monotonic() - t0 > 0.2))
            return started[-1]

        procs = {"learner": FakeChild(lambda: True), "evaluator": niced}
        if len(frames) == 1:  # one snapshot left: not worth the point it would lose
            niced.until = (lambda t0: lambda: time.monotonic() - t0 > 0.2)(time.monotonic())
        failure, _ = wait_for(procs, run, ProgressLine(False), poll=0.02, unniced=unniced)
        assert failure == ""
        if len(frames) == 2:
            assert niced.terminated and procs["evaluator"] is started[0]
            assert "it goes on at the ordinary CPU priority" in capsys.readouterr().err
        else:
            assert not niced.terminated and not started


def test_a_failed_child_is_named_at_once(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from experiment.runs.waiting import wait_for
    from protocol.progress import ProgressLine

    failure, _ = wait_for({"learner": FakeChild(lambda: False), "game": FakeChild(lambda: True, 3),
                           "evaluator": FakeChild(lambda: False)}, tmp_path, ProgressLine(False))
    assert failure.startswith("the game process exited with code 3")


def test_the_evaluator_line_gives_a_pace_once_a_point_was_played_in_the_wait() -> None:
    from experiment.runs.waiting import evaluator_line

    assert "~" not in evaluator_line(9, 30.0, 0)
    assert "9 snapshots left, ~90 s more" in evaluator_line(9, 30.0, 3)
    assert "1 snapshot left" in evaluator_line(1, 5.0, 0)
    assert "lower CPU priority" in evaluator_line(1, 5.0, 0)
    assert "goes on at the ordinary CPU priority" in evaluator_line(1, 5.0, 0, niced=False)


# --------------------------------------------------------------------- the end-of-train headline
def _summary(final: float, best: float | None, after: float = 0.0) -> dict:  # type: ignore[type-arg]
    ev = lambda rate: {"success_rate": rate, "episodes": 100, "task": "source",  # noqa: E731
                       "mean_return": 100 * rate}
    return {"frames": 20_000, "updates": 4_000, "episodes": 90, "seconds": 238.0,
            "final_checkpoint": "checkpoints/final.safetensors",
            "wall": {"training_s": 250.0, "evaluator_after_s": after}, "eval": ev(final),
            **({"eval_best": ev(best)} if best is not None else {})}


def test_the_headline_names_best_when_it_beat_the_final_weights(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from experiment.analysis.headline import train_headline

    lines = train_headline(_summary(0.0, 1.0), tmp_path)
    assert "final weights: 0% success" in lines[-2]
    assert "did better" in lines[-1] and "100% success" in lines[-1]
    assert str(tmp_path / "checkpoints" / "best.safetensors") in lines[-1]
    # Not when best was no better (the final weights are the best point, say).
    assert not any("did better" in line for line in train_headline(_summary(1.0, 1.0), tmp_path))
    assert not any("did better" in line for line in train_headline(_summary(0.5, None), tmp_path))


def test_the_headline_does_not_count_the_evaluators_wait_as_training(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from experiment.analysis.headline import train_headline

    first = train_headline(_summary(1.0, None, after=183.0), tmp_path)[0]
    assert "in 238 s; the evaluator finished 183 s after the training" in first
    assert "433 s in all" in first
    assert "evaluator" not in train_headline(_summary(1.0, None, after=0.2), tmp_path)[0]


# --------------------------------------------------------------------- the config-mismatch hint
def test_a_refused_games_hint_names_a_config_file_that_exists(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import shlex
    import tempfile

    from click.testing import CliRunner

    from experiment.design.config import config_hash, save_config, with_overrides
    from experiment.options import game_refused
    from launch import cli
    from protocol.messages import Error
    from protocol.transport import RemoteError

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    learners = quick_profile()
    save_config(learners, tmp_path / "config.json")
    games = with_overrides(learners, seed=5)
    refusal = RemoteError(Error(code="mismatch", in_reply_to="hello", message=(
        f"config hash differs: game {config_hash(games)}, learner {config_hash(learners)}; start "
        f"both from the same config (the fields that differ: launch.py config-diff "
        f"{tmp_path / 'config.json'} THE_GAMES_CONFIG)")))
    said = game_refused(refusal, games)
    assert "THE_GAMES_CONFIG" not in said
    command = shlex.split(said.split("launch.py ", 1)[1].rstrip(")"))
    result = CliRunner().invoke(cli, command)  # the hint, run as it stands
    assert result.exit_code == 0, result.output
    assert "seed: 0 -> 5" in result.output, result.output
    # Any other failure is passed on as it was.
    assert game_refused(ValueError("no"), games) == "game: no"
