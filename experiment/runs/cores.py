"""How many runs ``experiment`` starts at once here: enough to keep every core busy, no more
than memory holds.

A run is a ``train`` process with its learner, games and evaluator (``experiment/runs/run.py``);
each keeps part of a core busy and waits the rest (the learner and the games on each other's
messages, the evaluator on checkpoints, ``train`` on its children). ``MEASURED`` holds those parts
in cores, over a run's life, as ``launch.py bench pipeline`` (``benchmarks/busy.py``) measured them.

The choice, :func:`runs_at_once`: the fewest runs that together keep every core busy,
``ceil(cores / cores per run)`` (one fewer leaves a core partly idle; more only share the cores
and take memory), at least 1, and at most the runs whose memory fits in what the machine has
free: the learner's estimate (``experiment/runs/limits.py``) plus each process's measured resident
memory. An explicit ``--parallel N`` is not asked.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunCost:
    """What one run's processes keep busy, each over the run's life."""

    learner: float  # [cores]
    game: float  # [cores] each game
    evaluator: float  # [cores] 0 where the run has none
    train: float  # [cores] the parent: polling, and the evaluation after training
    resident: int  # [bytes] peak resident memory of one process besides the learner's estimate
    measured: str  # where the figures come from

    def __post_init__(self) -> None:
        for name in ("learner", "game", "evaluator", "train"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 <= value < math.inf):
                raise ValueError(f"RunCost.{name} must be a finite number >= 0 [cores], "
                                 f"got {value!r}")
        if self.learner + self.game <= 0:
            raise ValueError("RunCost: a run's learner and game must keep something busy")

    def cores(self, games: int = 1, evaluator: bool = True) -> float:
        """[cores] a run of ``games`` games (and an evaluator or not) keeps busy."""
        return self.learner + games * self.game + (self.evaluator if evaluator else 0.0) \
            + self.train


# Measured with `python launch.py bench pipeline --no-rates --frames 10000 --busy 1 --busy 2`
# (rays, numpy-dqn, the quick experiment's evaluation period) on issue 25's 2-core Intel Xeon KVM
# guest: the one-run table of four that others' load squeezed least (they used 6.9 of its 22.4
# CPU s; the run used 88% of what they left). Load only lowers these figures (0.64 to 1.01 cores
# a run in the other three), so the least squeezed is the nearest to what a run asks for.
# resident: the largest process's peak (the learner's 61 MiB, its replay included).
MEASURED = {
    # one quick run of 10,000 frames alone, after the batched evaluator and the flushed update
    # (`bench pipeline --frames 10000 --repeats 1`, a quiet 2-core Xeon)
    "rays": RunCost(learner=0.83, game=0.17, evaluator=0.19, train=0.07, resident=64 * 2**20,
                    measured="bench pipeline, issue 25, 2-core Xeon"),
}


def runs_at_once(cores: int, per_run: float, memory_free: int | None = None,
                 memory_per_run: int = 0) -> int:
    """The fewest runs that keep ``cores`` busy when each keeps ``per_run`` [cores] busy, at
    least 1 and at most ``memory_free // memory_per_run`` [bytes] (no bound where either is
    None or 0)."""
    if cores < 1 or not per_run > 0:
        raise ValueError(f"runs_at_once: cores must be >= 1 and per_run > 0, got {cores}, "
                         f"{per_run}")
    wanted = math.ceil(cores / per_run - 1e-9)  # 2 cores / 1.0 per run is 2 runs, not 3
    if memory_free and memory_per_run:
        wanted = min(wanted, memory_free // memory_per_run)
    return max(1, wanted)


def memory_free() -> int | None:
    """[bytes] MemAvailable of /proc/meminfo, or None where there is none."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def choose(config, cores: int | None = None,  # type: ignore[no-untyped-def]
           memory: int | None = None) -> tuple[int, str]:
    """(runs at once, the sentence that says why) for runs of ``config`` on this machine
    (``cores``: the CPUs this process may use; ``memory``: MemAvailable; both read here unless
    given)."""
    from experiment.runs.limits import estimated_bytes

    cores = cores or len(os.sched_getaffinity(0))
    memory = memory if memory is not None else memory_free()
    cost = MEASURED.get(config.env.obs)
    if cost is None:  # pixels: not measured; the learner's convolutions keep a core busy
        rays = MEASURED["rays"]
        cost = RunCost(1.0, rays.game, rays.evaluator, rays.train, rays.resident,
                       f"{config.env.obs} not measured: the rays figures, the learner 1.0")
    games, evaluator = config.learner.games, bool(config.eval.period)
    per_run = cost.cores(games, evaluator)
    processes = 2 + games + int(evaluator)
    per_run_memory = sum(estimated_bytes(config)) + processes * cost.resident
    n = runs_at_once(cores, per_run, memory, per_run_memory)
    parts = f"learner {cost.learner:.2f}, {'game' if games == 1 else f'{games} games'} " \
            f"{games * cost.game:.2f}" + \
            (f", evaluator {cost.evaluator:.2f}" if evaluator else "") + f", train {cost.train:.2f}"
    bound = ""
    if memory and n < math.ceil(cores / per_run - 1e-9):
        bound = f"; memory holds {n} (about {per_run_memory / 2**30:.1f} GiB a run, " \
                f"{memory / 2**30:.1f} GiB free)"
    return n, (f"{cores} cores; a run keeps {per_run:.2f} cores busy ({parts}; {cost.measured})"
               f"{bound}; starting {n} run(s) at a time (--parallel N to choose)")
