"""Soak: a long quick-profile ``train`` run, watching the resident memory of its processes.

Starts ``launch.py train`` (quick profile, rays, the given frames and backend) and every
``interval`` seconds reads VmRSS of the learner and the game from /proc, with the learner's
frame count from ``learner_metrics.jsonl``. Reports the resident memory at the start (the first
sample after 1,000 frames), when replay fills (the first sample at or past its capacity), at the
end, the peak, and the least-squares slope after the fill in MB per 100,000 frames: flat memory
means a slope near 0. Every sample goes to ``RUN_DIR/soak.jsonl``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _children(pid: int) -> dict[str, int]:
    """{"learner": pid, "game": pid} among the direct children of ``pid``."""
    found = {}
    for stat in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = stat.read_bytes().split(b"\0")
            ppid = int((stat.parent / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid and len(args) > 2 and args[1].endswith(b"launch.py"):
            found[args[2].decode()] = int(stat.parent.name)
    return found


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _frames(metrics: Path) -> int:
    try:
        with metrics.open("rb") as f:
            f.seek(max(0, metrics.stat().st_size - 4096))
            last = f.read().splitlines()[-1]
        return int(json.loads(last)["frames"])
    except (OSError, IndexError, ValueError, KeyError):
        return 0


def main(frames: int, backend: str, run_dir: Path, interval: float, capacity: int = 50_000) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    log = (run_dir / "soak.jsonl").open("w")
    cmd = [sys.executable, str(ROOT / "launch.py"), "train", "--profile", "quick", "--frames",
           str(frames), "--run-dir", str(run_dir), "--backend", backend, "--no-progress"]
    print(" ".join(cmd[1:]), flush=True)
    started = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT)
    samples: list[dict[str, float]] = []
    try:
        while proc.poll() is None:
            time.sleep(interval)
            kids = _children(proc.pid)
            if set(kids) < {"learner", "game"}:
                continue
            try:
                sample = {"seconds": round(time.monotonic() - started, 1),
                          "frames": _frames(run_dir / "learner_metrics.jsonl"),
                          **{f"{name}_rss_mb": round(_rss_mb(pid), 1)
                             for name, pid in kids.items() if name in ("learner", "game")}}
            except OSError:  # a child just exited
                continue
            samples.append(sample)
            log.write(json.dumps(sample) + "\n")
            log.flush()
    finally:
        log.close()
        if proc.poll() is None:
            proc.kill()
    if proc.returncode:
        raise SystemExit(f"train failed with exit code {proc.returncode}")
    report(samples, capacity)


def report(samples: list[dict[str, float]], capacity: int) -> None:
    def first(pred):  # type: ignore[no-untyped-def]
        return next((s for s in samples if pred(s)), None)

    points = {"start": first(lambda s: s["frames"] >= 1_000),
              "replay full": first(lambda s: s["frames"] >= capacity), "end": samples[-1]}
    print(f"{'point':12s} {'frames':>9s} {'learner MB':>11s} {'game MB':>8s}")
    for name, s in points.items():
        if s:
            print(f"{name:12s} {s['frames']:9,d} {s['learner_rss_mb']:11.1f} {s['game_rss_mb']:8.1f}")
    after = [s for s in samples if s["frames"] >= capacity]
    for proc in ("learner", "game"):
        peak = max(s[f"{proc}_rss_mb"] for s in samples)
        if len(after) >= 3:
            x = np.array([s["frames"] for s in after], float) / 100_000
            y = np.array([s[f"{proc}_rss_mb"] for s in after])
            slope = float(np.polyfit(x, y, 1)[0])
            print(f"{proc}: peak {peak:.1f} MB; after replay filled: {after[0][f'{proc}_rss_mb']:.1f}"
                  f" -> {after[-1][f'{proc}_rss_mb']:.1f} MB, slope {slope:+.2f} MB per 100k "
                  f"frames over {len(after)} samples")
