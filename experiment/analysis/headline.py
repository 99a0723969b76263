"""What ``train`` says at its end: how long the training and the evaluator took, the evaluation
curve in one line, and the greedy evaluation of the final weights beside the best point's.

Two things a newcomer was misled by (issue 29): "trained ... in 238 s" for a command that took
7 minutes (the rest was the evaluator catching up, at its lower CPU priority), and "0% success"
for the final weights of a run whose ``best.safetensors`` scored 100%. So the wall time is
split (training, then the evaluator after it), and where the best point's weights do better
than the final ones on the same layouts, the headline says so and names the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def _evaluation(ev: dict[str, Any]) -> str:
    return (f"{ev['success_rate']:.0%} success over {ev['episodes']} episodes on the {ev['task']} "
            f"task (mean return {ev['mean_return']:.1f})")


def train_headline(summary: dict[str, Any], run_dir: Path) -> list[str]:
    """The lines ``train`` ends with, from its summary (``experiment.runs.run.train``)."""
    wall = summary.get("wall", {})
    after = wall.get("evaluator_after_s", 0.0)
    took = (f"trained {summary['frames']:,} frames, {summary['updates']:,} updates, "
            f"{summary['episodes']:,} episodes in {summary['seconds']:.0f} s")
    if after >= 1.0:  # not the training's time: the evaluator's, catching up
        took += (f"; the evaluator finished {after:.0f} s after the training (it had fallen "
                 f"behind at its lower CPU priority), {wall['training_s'] + after:.0f} s in all")
    lines = [took]
    curve = curve_line(run_dir)
    if curve:
        lines.append(curve)
    if "eval" in summary:
        final = run_dir / summary["final_checkpoint"]
        lines.append(f"greedy evaluation of the final weights: {_evaluation(summary['eval'])}; "
                     f"network: {final}")
        from experiment.runs.evaluator import BEST, better

        best = summary.get("eval_best")
        if best and better(best, summary["eval"]):  # the evaluator's rule: success, then return
            lines.append(f"the best evaluation point did better on the same layouts: "
                         f"{_evaluation(best)}; network: {run_dir / BEST} (use it: python "
                         f"launch.py evaluate {run_dir / BEST})")
    return lines


def curve_line(run_dir: Path) -> str:
    """The evaluation curve in one line: its best point and file, and whether it collapsed ("" if
    the run has no points)."""
    from experiment.runs.evaluator import BEST, EVAL_LOG, read_points
    from experiment.analysis.holding import fall, holding

    points = read_points(run_dir / EVAL_LOG)
    if not points:
        return ""
    fig = holding(points)
    return (f"evaluation curve: {fig.points} points, best {fig.best:.0%} at frame "
            f"{fig.best_frame:,} ({run_dir / BEST}), {fall(fig)}")
