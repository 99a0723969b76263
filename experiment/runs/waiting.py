"""``train`` waiting for its children: until all have exited, or one has failed, saying what it
waits for once the training is over and only the evaluator is left.

The evaluator runs below the game and the learner in CPU priority (``nice 10``): on a busy
machine it falls behind the learner's snapshots and catches up only after the learner has
finished, sometimes for minutes. Those minutes are not training: :class:`Wall` keeps them apart
(the training's seconds, then the evaluator's after it), and while ``train`` waits for the
evaluator its progress line says so, with the snapshots left and, once one has been played
during the wait, how long the rest should take.

Once the training is over, nothing of the run's is left for the evaluator to yield to; only other
work on the machine, against which its lower priority would starve it (at nice 10 it gets about a
tenth of an ordinary process's share). So, with ``unniced`` and at least UNNICE_AT snapshots still
to start, the evaluator is stopped and started again at the ordinary priority. What that loses is
the point it was playing, which the new one plays again (the evaluator's crash rules,
``experiment/runs/evaluator.py``: a claimed snapshot goes back into the queue, a point's line is
written only once it is whole); what it changes is when the curve is done, never what it holds.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from protocol.checkpoint import EVAL_DIR, snapshots
from protocol.progress import ProgressLine

EVALUATOR = "evaluator"  # the name of the evaluator among train's children
UNNICE_AT = 2  # snapshots not yet started, at least, for the evaluator to be started again


@dataclass
class Wall:
    """[s] of wall time, from the children's start: until every child but the evaluator had
    exited (``training``), and from then until the evaluator exited too (``evaluator_after``,
    0 when it was done first or there is none)."""

    training: float = 0.0
    evaluator_after: float = 0.0


def unnice(procs: dict[str, subprocess.Popen], start: Callable[[], subprocess.Popen],
           grace: float = 5.0) -> None:
    """Stop the evaluator of ``procs`` and put ``start()``, its successor, in its place."""
    old = procs[EVALUATOR]
    old.terminate()
    try:
        old.wait(grace)
    except subprocess.TimeoutExpired:
        old.kill()
        old.wait()
    procs[EVALUATOR] = start()


def snapshots_left(run_dir: Path) -> int:
    """The evaluation snapshots not yet played: waiting, and the one being played."""
    folder = run_dir / EVAL_DIR
    playing = len(list(folder.glob(".playing-frames_*"))) if folder.is_dir() else 0
    return len(snapshots(run_dir)) + playing


def evaluator_line(left: int, waited: float, played: int, niced: bool = True) -> str:
    """The progress line while only the evaluator is running: ``left`` snapshots, ``played``
    of them in the ``waited`` seconds since the training ended; ``niced``: at its lower CPU
    priority still (else started again at the ordinary one)."""
    eta = f", ~{left * waited / played:.0f} s more at this pace" if played and left else ""
    why = "it runs at a lower CPU priority, so a busy machine slows it" if niced else \
        "it fell behind the training and goes on at the ordinary CPU priority"
    return (f"train: the training is over; waiting for the evaluator: {left} snapshot"
            f"{'' if left == 1 else 's'} left{eta} (waited {waited:.0f} s; {why})")


def wait_for(procs: dict[str, subprocess.Popen], run_dir: Path, progress: ProgressLine,
             poll: float = 0.1, unniced: Callable[[], subprocess.Popen] | None = None
             ) -> tuple[str, Wall]:
    """Until every child has exited (each has timeouts of its own, so this ends) or one has
    failed; returns (the failure, "" if none, and the wall times). ``unniced`` starts an
    evaluator at the ordinary priority, to take over from a niced one that has fallen behind
    when the training ends. KeyboardInterrupt passes."""
    started = time.monotonic()
    wall = Wall()
    training_over: float | None = None
    left_then, said, niced = 0, False, True
    while True:
        codes = {name: p.poll() for name, p in procs.items()}
        failed = {name: code for name, code in codes.items() if code not in (None, 0)}
        if failed:
            name, code = next(iter(failed.items()))
            progress.close()
            return (f"the {name} process exited with code {code} (its messages are above); "
                    f"the other processes were stopped"), wall
        now = time.monotonic()
        if training_over is None and all(code == 0 for name, code in codes.items()
                                         if name != EVALUATOR):
            training_over, left_then = now, snapshots_left(run_dir)
            wall.training = now - started
            if unniced is not None and codes.get(EVALUATOR) is None and \
                    len(snapshots(run_dir)) >= UNNICE_AT:
                progress.close()
                print(f"train: the training is over, and the evaluator has {left_then} snapshots "
                      f"left: it goes on at the ordinary CPU priority", file=sys.stderr,
                      flush=True)
                unnice(procs, unniced)
                niced = False
                continue
        if all(code == 0 for code in codes.values()):
            wall.evaluator_after = now - training_over if training_over is not None else 0.0
            if wall.evaluator_after >= 1.0:
                progress.close()
            return "", wall
        if training_over is not None:
            left = snapshots_left(run_dir)
            waited = now - training_over
            if waited >= 1.0:  # the evaluator's last point is usually a moment away: no line
                progress.update(evaluator_line(left, waited, max(left_then - left, 0), niced),
                                force=not said)  # at once in a log file too, then every 10 s
                said = True
        time.sleep(poll)
