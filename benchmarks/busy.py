"""Busy time per process of ``train`` runs: CPU seconds against wall seconds, read from /proc.

``runs`` ``launch.py train`` commands are started at once as children of this process (as
``experiment`` starts its runs, ``experiment/runs/execute.py``), and a sampler reads /proc every
``INTERVAL`` seconds until they have all exited: for the run's ``train`` process and every
descendant (its learner, games and evaluator, ``experiment/runs/run.py``) the CPU seconds (user +
system, fields 14 and 15 of ``/proc/PID/stat``), the start (field 22) and the peak resident memory
(``VmHWM`` of ``/proc/PID/status``). Nothing in the processes changes: what is measured is the
code that runs in an experiment.

* A process's **CPU s** is its last reading: up to ``INTERVAL`` of its CPU while it exits is
  missed. Its **wall s** runs from its start to its last reading; **busy %** is CPU over wall, so
  a process that waits on another shows as a low figure.
* The **machine** line sums every process's CPU against cores × the wall of the whole window
  (how busy the cores this process may use were, by these runs). **Others** is the CPU the rest
  of the machine used in that window (``/proc/stat``, less ours and the sampler's): the load that
  makes the figures noisy; "of what was left" is our CPU over the capacity less theirs.

Linux only (reads /proc).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

INTERVAL = 0.1  # [s] between two readings of /proc
TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100  # [ticks/s] of /proc's times
ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Seen:
    """One process as the sampler last saw it."""

    run: int  # which of the runs started at once (0, 1, ...)
    role: str  # train, learner, game, game-1, ..., evaluator (from its command line)
    start: float  # [s since boot]
    last: float  # [s since boot] the last reading that found it
    cpu: float  # [s] user + system
    peak_rss: int  # [bytes] VmHWM


def _uptime() -> float:
    """[s] since boot: the clock of /proc's start times."""
    return float(Path("/proc/uptime").read_text().split()[0])


def _stat(pid: int) -> tuple[int, float, float] | None:
    """(parent pid, CPU s, start s since boot) of ``pid``, or None once it is gone."""
    try:
        data = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = data[data.rindex(")") + 2:].split()  # the name may hold spaces and parentheses
    return int(rest[1]), (int(rest[11]) + int(rest[12])) / TICK, int(rest[19]) / TICK


def _peak_rss(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def role_of(argv: list[str]) -> str:
    """A process's role from its command line: the ``launch.py`` command (a game with
    ``--index I`` > 0 is ``game-I``), else the program's name."""
    names = [Path(arg).name for arg in argv]
    if "launch.py" not in names:
        return Path(argv[0]).name if argv else "?"
    rest = argv[names.index("launch.py") + 1:]
    role = rest[0] if rest else "launch.py"
    if role == "game" and "--index" in rest and rest[rest.index("--index") + 1] != "0":
        role = f"game-{rest[rest.index('--index') + 1]}"
    return role


def _argv(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")[:-1]
    except OSError:
        return []


def _machine_busy() -> float:
    """[s] of CPU the whole machine has spent (every cpu's non-idle ticks) since boot."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return (sum(fields[:8]) - idle) / TICK  # guest time is already counted in user


def sample(roots: dict[int, int], interval: float = INTERVAL) -> tuple[list[Seen], float]:
    """Read /proc until every root pid (pid -> run index) and its descendants have exited;
    returns what was seen and the window's wall seconds. The roots must be this process's
    children (they are reaped here)."""
    seen: dict[int, Seen] = {}
    begin = _uptime()
    while True:
        now = _uptime()
        parents = {}
        for entry in os.scandir("/proc"):
            if entry.name.isdigit():
                stat = _stat(int(entry.name))
                if stat:
                    parents[int(entry.name)] = stat
        runs = dict(roots)
        frontier = [pid for pid in roots if pid in parents]
        while frontier:  # every descendant of a root belongs to the root's run
            pid = frontier.pop()
            for child, (ppid, _, _) in parents.items():
                if ppid == pid and child not in runs:
                    runs[child] = runs[pid]
                    frontier.append(child)
        for pid, run in runs.items():
            if pid not in parents:
                continue
            _, cpu, start = parents[pid]
            if pid not in seen:
                seen[pid] = Seen(run, role_of(_argv(pid)), start, now, cpu, 0)
            seen[pid].last, seen[pid].cpu = now, cpu
            seen[pid].peak_rss = max(seen[pid].peak_rss, _peak_rss(pid))
        alive = [pid for pid in runs if pid in parents and
                 not (pid in roots and os.waitpid(pid, os.WNOHANG)[0] == pid)]
        if not alive:
            return list(seen.values()), _uptime() - begin
        time.sleep(interval)


def start_runs(runs: int, frames: int, backend: str, sets: list[str], out: Path) -> dict[int, int]:
    """``runs`` quick-profile ``launch.py train`` commands started at once (seeds 0, 1, ...), each
    in ``out/run-I`` with its output in ``out/run-I.log``; returns pid -> run index."""
    roots = {}
    for index in range(runs):
        command = [sys.executable, str(ROOT / "launch.py"), "train", "--profile", "quick",
                   "--frames", str(frames), "--seed", str(index), "--backend", backend,
                   "--run-dir", str(out / f"run-{index}"), "--no-progress",
                   *(arg for s in sets for arg in ("--set", s))]
        with (out / f"run-{index}.log").open("w") as log:
            proc = subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        roots[proc.pid] = index
    return roots


def measure(runs: int, frames: int, backend: str, sets: list[str], out: Path) -> dict:
    """Start ``runs`` runs at once and sample them; returns the processes seen, the window,
    the machine's CPU by others, and the load average before and after."""
    cores = len(os.sched_getaffinity(0))
    load_before = Path("/proc/loadavg").read_text().split()[:3]
    machine0, own0 = _machine_busy(), time.process_time()
    roots = start_runs(runs, frames, backend, sets, out)
    seen, wall = sample(roots)
    machine = _machine_busy() - machine0
    sampler = time.process_time() - own0
    ours = sum(s.cpu for s in seen)
    failed = [i for i in range(runs) if not (out / f"run-{i}" / "DONE").is_file()]
    if failed:
        raise RuntimeError(f"run(s) {failed} did not complete; see {out}/run-*.log")
    return {"runs": runs, "cores": cores, "wall": wall, "seen": seen, "sampler": sampler,
            "others": max(machine - ours - sampler, 0.0), "load_before": load_before,
            "load_after": Path("/proc/loadavg").read_text().split()[:3]}


def costs(seen: list[Seen]) -> dict[str, float]:
    """[cores] each role keeps busy over its run's life (its CPU over the wall of its run's
    ``train``, so that a run's roles add up to the cores the run keeps busy), the mean over the
    runs; games pooled as ``game``."""
    walls = {s.run: s.last - s.start for s in seen if s.role == "train"}
    runs = len(walls)
    by_role: dict[str, float] = {}
    for s in seen:
        role = "game" if s.role.startswith("game") else s.role
        by_role[role] = by_role.get(role, 0.0) + s.cpu / max(walls.get(s.run, 0.0), 1e-9) / runs
    return by_role


def table(result: dict) -> str:
    """The printed table: one line per process, then the machine and the others' load."""
    lines = [f"  {'run':>3}  {'process':<10} {'CPU s':>8} {'wall s':>8} {'busy %':>7} "
             f"{'peak MiB':>9}"]
    for s in sorted(result["seen"], key=lambda s: (s.run, s.start)):
        wall = s.last - s.start
        lines.append(f"  {s.run:>3}  {s.role:<10} {s.cpu:8.1f} {wall:8.1f} "
                     f"{100 * s.cpu / max(wall, 1e-9):7.0f} {s.peak_rss / 2**20:9.0f}")
    ours = sum(s.cpu for s in result["seen"])
    capacity = result["cores"] * result["wall"]
    lines.append(f"  all  {'machine':<10} {ours:8.1f} {capacity:8.1f} "
                 f"{100 * ours / capacity:7.0f}  (CPU of every process above against "
                 f"{result['cores']} cores x {result['wall']:.1f} s wall)")
    left = capacity - result["others"] - result["sampler"]
    lines.append(f"  others used {result['others']:.1f} CPU s in that window, the sampler "
                 f"{result['sampler']:.1f}: these runs used {100 * ours / max(left, 1e-9):.0f}% of "
                 f"what was left; load average before {' '.join(result['load_before'])}, after "
                 f"{' '.join(result['load_after'])}")
    return "\n".join(lines)


def experiment_eval_period() -> int:
    """[frames] between evaluation points in the quick experiment's target runs (most of its
    runs): the period that gives a bench run the same evaluation per training frame."""
    from experiment.design.plan import PROFILES, budget

    profile = PROFILES["quick"]
    return max(1, budget(profile) // profile.eval_points)


def main(frames: int, at_once: list[int], backend: str, eval_period: int | None = None) -> dict:
    """Print the busy table of ``n`` runs started at once, for each ``n`` in ``at_once``;
    returns {n: measure's result}."""
    import tempfile

    period = eval_period or experiment_eval_period()
    from benchmarks.common import cpu_model

    cpu = cpu_model()
    print(f"busy time per process, train --profile quick --frames {frames:,} --backend {backend}"
          f" --set eval.period={period} (the quick experiment's evaluation per frame); {cpu}, "
          f"{len(os.sched_getaffinity(0))} cores")
    results = {}
    for n in at_once:
        with tempfile.TemporaryDirectory() as tmp:
            result = measure(n, frames, backend, [f"eval.period={period}"], Path(tmp))
        parts = costs(result["seen"])
        print(f"{n} run(s) at once: {result['wall']:.1f} s wall; over its life a run kept "
              f"{sum(parts.values()):.2f} cores busy: " +
              ", ".join(f"{role} {c:.2f}" for role, c in parts.items()))
        print(table(result))
        results[n] = result
    if len(results) > 1:
        first, *rest = sorted(results)
        for n in rest:
            speedup = n * results[first]["wall"] / (first * results[n]["wall"])
            print(f"runs per hour, {n} at once against {first}: x{speedup:.2f}")
    return results
