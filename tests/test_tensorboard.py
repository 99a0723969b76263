"""TensorBoard event files in every run (RUN_DIR/tb/), read back record by record."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from learner.tensorboard import EventWriter, crc32c, read_events


def test_crc32c_and_the_record_format(tmp_path: Path) -> None:
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    writer = EventWriter(tmp_path, "unit")
    writer.scalars(7, {"a/b": 1.5, "c": -2.0}, wall_time=100.0)
    writer.scalars(2**40, {"big": 3.0}, wall_time=101.0)
    writer.close()
    assert writer.path.name.startswith("events.out.tfevents.") and writer.path.parent.name == "tb"
    assert read_events(writer.path) == [(7, "a/b", 1.5, 100.0), (7, "c", -2.0, 100.0),
                                        (2**40, "big", 3.0, 101.0)]
    data = bytearray(writer.path.read_bytes())
    data[-6] ^= 1  # one flipped bit in the last record's payload
    writer.path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="damaged record"):
        read_events(writer.path)
    first = writer.path.read_bytes()
    assert struct.unpack("<Q", first[:8])[0] > 0 and b"brain.Event:2" in first


def test_a_run_writes_training_learner_and_evaluation_curves(tmp_path: Path) -> None:
    from experiment.design.config import quick_profile, with_overrides
    from experiment.runs.run import train
    from learner.metrics import read_episodes

    config = with_overrides(quick_profile(), **{
        "total_frames": 1_500, "learner.learning_starts": 300, "acting.weight_period": 100,
        "acting.weight_lag": 100, "learner.credit_window": 400, "eval.period": 500,
        "eval.episodes": 3, "eval.final_episodes": 0})
    run = tmp_path / "run"
    train(config, run, progress=False, backend="numpy-dqn", evaluate_after=False)
    events = {path.name.rsplit(".", 1)[-1]: read_events(path) for path in (run / "tb").iterdir()}
    assert set(events) == {"learner", "evaluator"}
    learner = events["learner"]
    tags = {tag for _, tag, _, _ in learner}
    assert {"train/return", "train/success", "train/length", "train/epsilon",
            "train/branch_explore", "learner/updates_per_s", "learner/loss",
            "learner/q_mean", "learner/bytes_in_per_s"} <= tags
    episodes = read_episodes(run / "episodes.jsonl")
    returns = [(step, value) for step, tag, value, _ in learner if tag == "train/return"]
    assert returns == [(e["frames"], pytest.approx(e["return"])) for e in episodes]
    evaluation = [(step, value) for step, tag, value, _ in events["evaluator"]
                  if tag == "eval/success_rate"]
    assert [step for step, _ in evaluation] == [500, 1000, 1500]
