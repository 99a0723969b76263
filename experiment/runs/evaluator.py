"""The evaluator: greedy play of the learner's weights at fixed frame counts, beside training.

A run is judged by its evaluation curve, not by its training return (in a transfer run largely
the expert's driving) nor by where it happens to stop. The roles (Acme's evaluator actor):

* **The learner** writes a snapshot of the weights it has after processing exactly F frames
  (all games together; F a multiple of ``eval.period``), after the updates that frame triggers:
  ``RUN_DIR/eval/frames_F.safetensors`` (atomic, with its update count in the metadata). Writing
  a file changes nothing of what is trained: a run with evaluation on and off gives the same
  episodes and weights (tested). At its finish it writes one more snapshot if its last frame is
  not a multiple (the end of a run is a point too), then ``RUN_DIR/eval/END``. A resumed
  learner deletes the snapshots past its state first: it writes its own.
* **The evaluator** (this module; a process of its own, numpy only, started by ``train`` at a
  lower CPU priority than the game and the learner, or by hand with ``launch.py evaluator``)
  takes the snapshots in frame order. Each is played greedily for ``eval.episodes`` episodes on
  the task's evaluation layouts, drawn from ``eval.layout_seed``: the same layouts at every point
  and for every run of that task, all episodes together (``experiment/runs/evaluate.py``: exactly
  the episodes of one at a time, at about a fifth of the CPU time). One line per point goes to
  ``RUN_DIR/eval.jsonl``:

  ``frame``, ``updates``, ``success_rate``, ``mean_return``, ``mean_length``, ``outcomes`` (counts
  per outcome), ``episodes``, ``weights_sha256`` (of the parameters). No timings: the same run
  gives a byte-identical ``eval.jsonl``.

  A snapshot is renamed (``.playing-frames_F...``) before it is played and deleted after, so a
  snapshot that the learner writes again meanwhile is never deleted unplayed. When ``END`` is
  there and no snapshot is left, it exits. ``train`` clears what an earlier run left (END; for a
  new run also the points, best and snapshots) before it starts any process.

**Best checkpoint.** ``checkpoints/best.safetensors`` holds the weights of the best point so
far: the highest success rate; among equal rates the highest mean return; among those the
earliest point (a later point must be strictly better to replace it). Its metadata names the
point (``eval_frame``, ``eval_success_rate``).

**Crashes and resumes**, without gaps or duplicates. The order of the steps is: play, write
``best`` if better, append the line (flushed, fsynced), delete the snapshot. A snapshot whose frame
already has a line is not played again if its weights are the same (a learner resumed with its
games alive writes bit-identical snapshots): it is deleted. If they differ (a resume whose games
came back as new processes: the run goes on differently from that frame), the lines from that
frame on are dropped, as the learner drops its episodes past its state, and the snapshot is
played; ``best`` is then chosen among the points of the new course only if the old best is among
the dropped ones (its weights are gone with them). A line cut short by a crash is dropped.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.checkpoint import (  # noqa: F401  (the layout's names, for the evaluator's users)
    BEST, EVAL_DIR, EVAL_END, EVAL_LOG, load_weights, save_weights, snapshot_path,
)
from protocol.checkpoint import snapshots as pending

CLAIMED = ".playing-"  # prefix of the snapshot being played


def weights_digest(params: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name, array in params.items():
        h.update(name.encode())
        h.update(np.ascontiguousarray(array, dtype=np.float32).tobytes())
    return h.hexdigest()


def read_points(path: Path) -> list[dict]:  # type: ignore[type-arg]
    """The evaluation points of an ``eval.jsonl``; a last line cut short by a crash is skipped."""
    if not path.is_file():
        return []
    points = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            points.append(json.loads(line))
        except json.JSONDecodeError:
            break  # only the last line can be partial: lines are written whole and fsynced
    return points


def better(point: Mapping, than: Mapping | None) -> bool:  # type: ignore[type-arg]
    """The tie rule of the best checkpoint: success, then mean return; equal is not better."""
    if than is None:
        return True
    return (point["success_rate"], point["mean_return"]) > (than["success_rate"],
                                                            than["mean_return"])


@dataclass
class Evaluator:
    """Evaluates a run directory's snapshots; see the module docstring."""

    run_dir: Path
    task: str
    n_rays: int
    episodes: int
    layout_seed: int

    def __post_init__(self) -> None:
        self._tb = None
        self.log = self.run_dir / EVAL_LOG
        self.points = read_points(self.log)
        self._rewrite(self.points)  # drops a partial last line
        self.best = self._best_on_disk()
        folder = self.run_dir / EVAL_DIR
        for claimed in folder.glob(CLAIMED + "frames_*") if folder.is_dir() else []:
            # Left by an evaluator that died while playing it: back in the queue, unless the
            # learner has written that frame again since.
            again = folder / claimed.name[len(CLAIMED):]
            claimed.unlink() if again.exists() else os.replace(claimed, again)

    @classmethod
    def of(cls, config, run_dir: Path) -> Evaluator:  # type: ignore[no-untyped-def]
        return cls(run_dir, config.env.task, config.env.n_rays, config.eval.episodes,
                   config.eval.layout_seed)

    # ------------------------------------------------------------------------------- one point
    def step(self) -> bool:
        """Evaluate the oldest waiting snapshot, if any; True if there was one."""
        waiting = pending(self.run_dir)
        if not waiting:
            return False
        frame, path = waiting[0]
        claimed = path.with_name(CLAIMED + path.name)
        try:
            # Renamed first: a snapshot the learner writes again meanwhile (a resume) is a new
            # file under the old name, evaluated in its turn, never deleted unplayed.
            os.replace(path, claimed)
        except FileNotFoundError:
            return True
        self.evaluate_snapshot(frame, claimed)
        return True

    def evaluate_snapshot(self, frame: int, path: Path) -> dict | None:  # type: ignore[type-arg]
        from experiment.runs.evaluate import check_fits, obs_mode_of, play

        arch, params, meta = load_weights(path)
        check_fits(arch.in_shape, obs_mode_of(arch.name), self.n_rays, path)
        digest = weights_digest(params)
        done = {p["frame"]: p for p in self.points}
        if frame in done:
            if done[frame]["weights_sha256"] == digest:  # the same weights again: a resume
                path.unlink(missing_ok=True)
                return None
            self._drop_from(frame)  # the run took another course from here
        result = play(arch, params, self.task, self.episodes, self.layout_seed, self.n_rays)
        point = {"frame": frame, "updates": int(meta.get("updates", -1)),
                 "success_rate": result["success_rate"], "mean_return": result["mean_return"],
                 "mean_length": result["mean_length"], "outcomes": result["outcomes"],
                 "episodes": self.episodes, "weights_sha256": digest}
        if better(point, self.best):
            save_weights(self.run_dir / BEST, arch, params,
                         {**meta, "eval_frame": frame, "eval_success_rate": point["success_rate"],
                          "eval_mean_return": point["mean_return"], "eval_sha256": digest})
            self.best = point
        with self.log.open("a", encoding="utf-8") as f:
            f.write(json.dumps(point) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.points.append(point)
        if self._tb is None:  # TensorBoard's copy of the curve (learner/tensorboard.py)
            from learner.tensorboard import EventWriter

            self._tb = EventWriter(self.run_dir, "evaluator")
        self._tb.scalars(frame, {"eval/success_rate": point["success_rate"],
                                 "eval/mean_return": point["mean_return"],
                                 "eval/mean_length": point["mean_length"]})
        path.unlink(missing_ok=True)
        return point

    # ------------------------------------------------------------------------------- the loop
    def run(self, follow: bool = True, idle_timeout: float = 600.0,
            poll: float = 0.2) -> list[dict]:  # type: ignore[type-arg]
        """Evaluate every snapshot; with ``follow``, go on until the learner's END and no
        snapshot left (a TimeoutError after ``idle_timeout`` s with neither a new snapshot nor
        END; 0: no limit). Returns the points, in frame order."""
        last = time.monotonic()
        while True:
            if self.step():
                last = time.monotonic()
                continue
            if not follow or (self.run_dir / EVAL_DIR / EVAL_END).is_file():
                if not pending(self.run_dir):  # END is written after the last snapshot
                    return self.points
                continue
            if idle_timeout and time.monotonic() - last > idle_timeout:
                raise TimeoutError(f"evaluator: no new snapshot in {self.run_dir / EVAL_DIR} "
                                   f"and no END for {idle_timeout:g} s; is the learner running?")
            time.sleep(poll)

    # ------------------------------------------------------------------------------- internals
    def _best_on_disk(self) -> dict | None:  # type: ignore[type-arg]
        """The point whose weights ``best.safetensors`` holds, if it is one of ours."""
        path = self.run_dir / BEST
        if not path.is_file():
            return None
        _, _, meta = load_weights(path)
        return next((p for p in self.points if p["weights_sha256"] == meta.get("eval_sha256")
                     and p["frame"] == int(meta.get("eval_frame", -1))), None)

    def _drop_from(self, frame: int) -> None:
        kept = [p for p in self.points if p["frame"] < frame]
        self._rewrite(kept)
        self.points = kept
        if self.best is not None and self.best["frame"] >= frame:
            (self.run_dir / BEST).unlink(missing_ok=True)
            self.best = None

    def _rewrite(self, points: list[dict]) -> None:  # type: ignore[type-arg]
        if not self.log.is_file():
            return
        text = "".join(json.dumps(p) + "\n" for p in points)
        if self.log.read_text(encoding="utf-8") == text:
            return
        tmp = self.log.with_name(f".{self.log.name}.tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, self.log)
