"""Per-episode metrics rebuilt from the transition stream, written as JSON lines.

The learner writes them (not the game) because it owns the run directory and sees every
transition whichever machine the game runs on. One line per finished episode:

    {"episode": 0, "return": -923.0, "length": 24, "outcome": "collision", "collided_with": "wall",
     "epsilon": 0.99, "frames": 24, "game": "game-0",
     "branches": {"exploit": 0, "explore": 24, "transfer": 0}}

``return`` is the undiscounted sum of the game's rewards; ``epsilon`` is ε at the episode's last
step; ``frames`` is the learner's frame count (all games together) when the episode ended;
``game`` is the id of the game that played it.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

from protocol.messages import OUTCOME_CODES

BRANCH_NAMES = ("exploit", "explore", "transfer")


class _Open:
    """The running episode of one game."""

    def __init__(self) -> None:
        self.ret = 0.0
        self.length = 0
        self.branches = np.zeros(len(BRANCH_NAMES), dtype=np.int64)


class EpisodeLog:
    """Accumulates each game's episodes from its transitions; appends finished ones to ``path``.

    Episodes are numbered in the order they finish, across games; each record names its game.
    """

    def __init__(self, path: Path | None, window: int = 100) -> None:
        self._file: IO[str] | None = path.open("a", encoding="utf-8") if path else None
        self.episodes = 0
        self.recent_goals: deque[bool] = deque(maxlen=window)
        self.recent_returns: deque[float] = deque(maxlen=window)
        self._open: dict[str, _Open] = {}
        self.on_episode: Callable[[dict[str, Any]], None] | None = None  # each finished one

    def start(self, game: str = "game-0") -> None:
        """A new episode of ``game`` begins (an unfinished one before it is dropped: it has no
        outcome, and a partial episode is not an episode)."""
        self._open[game] = _Open()

    def step(self, reward: float, branch: int, epsilon: float, outcome: int, frames: int,
             game: str = "game-0") -> None:
        episode = self._open.setdefault(game, _Open())
        episode.ret += reward
        episode.length += 1
        episode.branches[branch] += 1
        if outcome:
            name, collided_with = OUTCOME_CODES[outcome]
            record = {"episode": self.episodes, "return": episode.ret, "length": episode.length,
                      "outcome": name, "collided_with": collided_with,
                      "epsilon": round(float(epsilon), 6), "frames": frames, "game": game,
                      "branches": dict(zip(BRANCH_NAMES, map(int, episode.branches)))}
            if self._file:
                self._file.write(json.dumps(record) + "\n")
            if self.on_episode:
                self.on_episode(record)
            self.episodes += 1
            self.recent_goals.append(name == "goal")
            self.recent_returns.append(episode.ret)
            self.start(game)

    @property
    def file(self) -> IO[str] | None:
        """The open log (the learner's state flushes and fsyncs it first), or None."""
        return self._file

    def state(self) -> dict[str, object]:
        """What a resumed learner needs to go on counting (JSON-ready)."""
        return {"episodes": self.episodes, "recent_goals": list(self.recent_goals),
                "recent_returns": list(self.recent_returns),
                "open": {game: [e.ret, e.length, e.branches.tolist()]
                         for game, e in self._open.items()}}

    def load_state(self, state: dict) -> None:  # type: ignore[type-arg]
        self.episodes = int(state["episodes"])
        self.recent_goals.clear()
        self.recent_goals.extend(bool(g) for g in state["recent_goals"])
        self.recent_returns.clear()
        self.recent_returns.extend(float(r) for r in state["recent_returns"])
        self._open = {}
        for game, (ret, length, branches) in state["open"].items():
            episode = self._open[game] = _Open()
            episode.ret, episode.length = float(ret), int(length)
            episode.branches[:] = branches

    @property
    def success_rate(self) -> float:
        """Share of goals over the last ``window`` episodes (nan before the first)."""
        return float(np.mean(self.recent_goals)) if self.recent_goals else float("nan")

    def close(self) -> None:
        if self._file:
            self._file.close()
            self._file = None


def read_episodes(path: Path) -> list[dict[str, object]]:
    """The records of an ``episodes.jsonl`` file."""
    with path.open(encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]
