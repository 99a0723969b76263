"""benchmarks/busy.py: which process is which, and what the /proc sampler reads of a real
process tree (a busy child and its idle grandchild)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks.busy import Seen, costs, role_of, sample, table


@pytest.mark.parametrize("argv, role", [
    (["python", "/r/launch.py", "train", "--profile", "quick"], "train"),
    (["python", "/r/launch.py", "learner", "--config", "c.json"], "learner"),
    (["python", "/r/launch.py", "game", "--config", "c", "--index", "0"], "game"),
    (["python", "/r/launch.py", "game", "--config", "c", "--index", "2"], "game-2"),
    (["python", "launch.py", "evaluator", "run", "--nice", "10"], "evaluator"),
    (["/usr/bin/python3", "-c", "pass"], "python3"),
])
def test_role_of(argv, role):
    assert role_of(argv) == role


def test_costs_add_up_to_the_run_over_its_trains_wall():
    seen = [Seen(0, "train", 0.0, 10.0, 1.0, 0), Seen(0, "learner", 1.0, 8.0, 7.0, 0),
            Seen(0, "game", 1.0, 8.0, 1.0, 0), Seen(0, "game-1", 1.0, 8.0, 2.0, 0),
            Seen(1, "train", 0.0, 20.0, 2.0, 0), Seen(1, "learner", 1.0, 18.0, 10.0, 0)]
    parts = costs(seen)
    assert parts == pytest.approx({"train": (0.1 + 0.1) / 2, "learner": (0.7 + 0.5) / 2,
                                   "game": 0.3 / 2})
    assert sum(parts.values()) == pytest.approx((11 / 10 + 12 / 20) / 2)


BUSY_PARENT = """
import subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.6)"])
while time.process_time() < 0.5:  # 0.5 CPU s, however long that takes on a loaded machine
    pass
child.wait()
"""


def test_sample_reads_a_busy_child_and_its_idle_grandchild():
    proc = subprocess.Popen([sys.executable, "-c", BUSY_PARENT])
    start = time.monotonic()
    seen, wall = sample({proc.pid: 0}, interval=0.05)
    assert proc.poll() is not None  # reaped by the sampler
    assert [s.role for s in seen] == [Path(sys.executable).name] * 2  # found both, named
    busy, idle = sorted(seen, key=lambda s: -s.cpu)
    assert busy.cpu >= 0.3  # 0.5 s less what it did after the last reading
    assert idle.cpu < 0.5 * (idle.last - idle.start)  # it slept
    assert idle.last - idle.start >= 0.3
    assert all(s.run == 0 and s.peak_rss > 0 for s in seen)
    assert 0.5 <= wall <= time.monotonic() - start + 0.1
    text = table({"seen": seen, "cores": 2, "wall": wall, "sampler": 0.0, "others": 0.0,
                  "load_before": ["0", "0", "0"], "load_after": ["0", "0", "0"]})
    assert len(text.splitlines()) == 1 + 2 + 2 and "machine" in text
