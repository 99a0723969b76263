"""Wire accounting: what the learner reports in its progress line and ``learner_metrics.jsonl``.

Per line (about once a second): elapsed seconds, frames in (all games), updates, episodes, bytes
in and out, and derived rates over the whole run so far and over the last interval:
transitions/s in, bytes/s in and out, updates/s, the live samples-per-insert ratio (updates x
batch / frames), and per game: frames, weight-version lag (its frames received minus the version
of the weights it was last sent) and what it reports about itself with every Transitions message
(``Transitions.reports``: the seconds it has spent blocked on credits, ...).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import IO

from protocol.messages import Transitions


@dataclass
class GameCounters:
    frames: int = 0  # transitions received from this game
    served_version: int = 0  # version of the weights last sent to it
    # What it reports about itself with every Transitions (``Transitions.reports``: its time
    # blocked on credits, ...), as it last did; 0 until it has.
    reported: dict[str, float] = field(
        default_factory=lambda: dict.fromkeys(Transitions.reports(), 0.0))

    def report(self, batch: Transitions) -> None:
        """Keep what ``batch`` reports."""
        self.reported.update((name, getattr(batch, name)) for name in self.reported)


@dataclass
class Accounting:
    batch_size: int
    started: float = field(default_factory=time.monotonic)
    games: dict[str, GameCounters] = field(default_factory=dict)
    _last: tuple[float, int, int, int, int] = (0.0, 0, 0, 0, 0)

    def game(self, game_id: str) -> GameCounters:
        return self.games.setdefault(game_id, GameCounters())

    def record(self, frames: int, updates: int, episodes: int, bytes_in: int,
               bytes_out: int) -> dict[str, object]:
        """A metrics record; the ``*_per_s`` rates cover the interval since the previous one."""
        now = time.monotonic() - self.started
        t0, f0, u0, i0, o0 = self._last
        dt = max(now - t0, 1e-9)
        self._last = (now, frames, updates, bytes_in, bytes_out)
        return {
            "seconds": round(now, 3), "frames": frames, "updates": updates, "episodes": episodes,
            "bytes_in": bytes_in, "bytes_out": bytes_out,
            "transitions_per_s": round((frames - f0) / dt, 1),
            "updates_per_s": round((updates - u0) / dt, 1),
            "bytes_in_per_s": round((bytes_in - i0) / dt, 1),
            "bytes_out_per_s": round((bytes_out - o0) / dt, 1),
            "samples_per_insert": round(updates * self.batch_size / frames, 3) if frames else 0.0,
            "games": {gid: {"frames": g.frames, "weight_lag": g.frames - g.served_version,
                            **{name: round(value, 3) for name, value in g.reported.items()}}
                      for gid, g in sorted(self.games.items())},
        }

    def state(self, bytes_in: int, bytes_out: int) -> dict[str, object]:
        """What a learner state keeps of this (``learner/resume.py``): a resumed learner's
        seconds and byte counts go on from here, and its first interval's rates are not taken
        over the frames it restored."""
        return {"seconds": time.monotonic() - self.started, "last": list(self._last),
                "bytes": [bytes_in, bytes_out],
                "games": {gid: [g.served_version, *g.reported.values()]
                          for gid, g in self.games.items()}}

    def load_state(self, state: dict) -> tuple[int, int]:  # type: ignore[type-arg]
        """Go on from ``state``; returns the byte counts (in, out) to go on from. The time the
        learner was down is not counted: ``seconds`` is the learner's running time."""
        self.started = time.monotonic() - float(state["seconds"])
        t, frames, updates, bytes_in, bytes_out = state["last"]
        self._last = (float(t), int(frames), int(updates), int(bytes_in), int(bytes_out))
        for gid, (served, *reported) in state["games"].items():
            counters = self.game(gid)
            counters.served_version = int(served)
            # A state written before a report existed lacks it: it stays 0 until the game says.
            counters.reported.update(zip(counters.reported, map(float, reported)))
        bytes_in, bytes_out = state["bytes"]
        return int(bytes_in), int(bytes_out)

    def line(self, record: dict[str, object], total_frames: int | None,
             success: float) -> str:
        elapsed = float(record["seconds"])  # type: ignore[arg-type]
        frames = int(record["frames"])  # type: ignore[call-overload]
        total = f"/{total_frames:,}" if total_frames else ""
        games: dict[str, dict[str, float]] = record["games"]  # type: ignore[assignment]
        lags = [g["weight_lag"] for g in games.values()]
        blocked = sum(g["blocked_seconds"] for g in games.values())
        return (f"learner | frames {frames:,}{total} | episodes {record['episodes']:,} | "
                f"success(100) {'-' if math.isnan(success) else f'{success:.0%}'} | "
                f"{frames / max(elapsed, 1e-9):,.0f} frames/s | "
                f"{int(record['updates']) / max(elapsed, 1e-9):,.0f} updates/s | "  # type: ignore[call-overload]
                f"in {float(record['bytes_in_per_s']) / 1e6:.1f} MB/s, "  # type: ignore[arg-type]
                f"out {float(record['bytes_out_per_s']) / 1e6:.1f} MB/s | "  # type: ignore[arg-type]
                f"samples/insert {record['samples_per_insert']} | games {len(games)}, "
                f"lag {max(lags, default=0):,} | blocked {blocked:.1f} s")

    @staticmethod
    def write(file: IO[str], record: dict[str, object]) -> None:
        file.write(json.dumps(record) + "\n")
        file.flush()
