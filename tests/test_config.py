"""A run's config.json is written atomically: its readers never see half a file."""

from __future__ import annotations

import os
import stat
import threading
from pathlib import Path

import pytest

from experiment.config import load_config, quick_profile, save_config, with_overrides


def test_a_reader_never_sees_a_half_written_config(tmp_path: Path) -> None:
    # The learner rewrites config.json while the evaluator reads it (three runs of the clutter
    # experiment failed on "config.json is not valid JSON" before the write was atomic; with a
    # plain write_text, a thread reading beside a writer failed more than half its reads).
    path = tmp_path / "config.json"
    config = quick_profile()
    save_config(config, path)
    done = threading.Event()

    def writer() -> None:
        for _ in range(300):
            save_config(config, path)
        done.set()

    thread = threading.Thread(target=writer)
    thread.start()
    reads, bad = 0, 0
    while not done.is_set() or reads == 0:
        try:
            assert load_config(path) == config
        except ValueError:
            bad += 1
        reads += 1
    thread.join()
    assert bad == 0 and reads > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]  # no temporary left
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o644


def test_a_failed_write_leaves_the_old_config(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "config.json"
    save_config(quick_profile(), path)
    before = path.read_text()

    def broken(src, dst):  # type: ignore[no-untyped-def]
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        save_config(with_overrides(quick_profile(), seed=7), path)
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]


def test_an_edited_config_is_refused_with_the_way_through(tmp_path: Path) -> None:
    import json

    path = tmp_path / "config.json"
    save_config(quick_profile(), path)
    body = json.loads(path.read_text())
    body["config"]["seed"] = 7  # edited by hand; the hash still says seed 0
    path.write_text(json.dumps(body))
    with pytest.raises(ValueError, match='was it edited by hand.*delete its "config_hash" line'):
        load_config(path)
    del body["config_hash"]  # the documented way through
    path.write_text(json.dumps(body))
    assert load_config(path) == with_overrides(quick_profile(), seed=7)
