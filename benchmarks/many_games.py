"""Many games, one learner: total frames/s with 2 rays games against 1, and pixel bytes on the wire.

Both runs use the quick profile (one update every 2 frames of all games together), so with 2
games the learner does the same updates per frame; the game side doubles. On a 2-core machine the
learner is the slower stage, so the total rate cannot double: the figure shows what one learner
sustains. Bytes per transition: a short pixel run's bytes in (game to learner) over its frames,
messages of 50 transitions, envelope and all.
"""

from __future__ import annotations

import json
import statistics
import tempfile
from pathlib import Path

from experiment.design.config import quick_profile, with_overrides
from experiment.runs.run import train


def _rate(games: int, frames: int) -> float:
    config = with_overrides(quick_profile(), **{"learner.games": games,
                                               "total_frames": frames // games,
                                               "eval.final_episodes": 0})
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        train(config, run_dir, device="cpu", progress=False, evaluate_after=False)
        rows = [json.loads(line) for line in (run_dir / "learner_metrics.jsonl").open()]
    first = next(r for r in rows if r["frames"] >= 5_000)
    last = rows[-1]
    return (last["frames"] - first["frames"]) / (last["seconds"] - first["seconds"])


def pixel_bytes_per_transition(frames: int = 600) -> float:
    config = with_overrides(quick_profile(), **{"env.obs": "pixels", "total_frames": frames,
                                               "learner.learning_starts": frames,
                                               "eval.final_episodes": 0})
    with tempfile.TemporaryDirectory() as tmp:
        summary = train(config, Path(tmp) / "px", device="cpu", progress=False,
                        evaluate_after=False)
    return summary["bytes_in"] / summary["frames"]


def main(frames: int = 30_000, repeats: int = 3) -> dict[str, float]:
    print(f"rays, quick profile, {frames:,} frames in all per run, median of {repeats} "
          "(runs alternate)")
    one, two = [], []
    for _ in range(repeats):
        one.append(_rate(1, frames))
        two.append(_rate(2, frames))
    r1, r2 = statistics.median(one), statistics.median(two)
    print(f"  1 game : {r1:8,.0f} frames/s in all (runs {', '.join(f'{r:,.0f}' for r in one)})")
    print(f"  2 games: {r2:8,.0f} frames/s in all (runs {', '.join(f'{r:,.0f}' for r in two)})"
          f"  ratio {r2 / r1:.2f}")
    per = pixel_bytes_per_transition()
    print(f"pixels: {per:,.0f} bytes per transition on the wire (frame 7,056 bytes; "
          f"{per / 7056:.3f} x)")
    return {"one_game": r1, "two_games": r2, "ratio": r2 / r1, "pixel_bytes": per}
