"""Episode recordings: what it takes to re-simulate an episode exactly, stored compactly. numpy.

The game is deterministic given a layout and the actions (``env.reset(options={"layout": ...})``
then the same actions give the same episode), so a recording stores those two and only what a
re-simulation cannot rebuild: the per-step ε, the branch that chose each action and, when the
acting code knew it, the largest Q-value. Rewards and poses are rebuilt by :func:`resimulate`,
which also checks that the rebuilt outcome and return equal the recorded ones exactly.

Storage
    One append-only JSON-lines file per kind under the run directory, ``recordings/train.jsonl``
    and ``recordings/eval.jsonl``, one line per recorded episode, flushed as it is written (a
    crash loses at most the episode being played; a torn last line is cut off when the file is
    next opened, and skipped when it is read). Training episodes are kept when
    ``episode % every == 0``; every evaluation episode is kept.

One line (format version 1)

    ============= ============================================================================
    key           value
    ============= ============================================================================
    version       1
    kind          "train" or "eval"
    episode       index of the episode in the run (0-based, per kind)
    frames        frames acted in the run before the episode's first step; of an "eval"
                  episode, the frames its weights were trained on (0: not known)
    task          task name; ``task_spec`` (``dataclasses.asdict`` of the Task) is added when
                  the task is not a built-in one
    obs, n_rays   the observation mode that acted, and its ray count
    layout        obstacles as [[x, y, radius], ...] [px]; Python floats round-trip exactly
    actions       one digit '0'..'6' per step
    epsilon       ε per step, rounded to 6 digits
    branch        one digit per step: 0 exploit, 1 explore, 2 transfer (``game.policy``)
    q_max         (optional) the largest Q-value per step, rounded to 4 digits, null if unknown
    outcome       "goal", "collision" or "timeout"; ``collided_with`` "wall", "obstacle" or null
    return        the episode's return (sum of its rewards)
    ============= ============================================================================
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from game.env import CollisionAvoidanceEnv, check_obs_mode
from game.policy import BRANCH_NAMES
from game.rays import DEFAULT_N_RAYS
from game.world import N_ACTIONS, OUTCOMES, TASKS, Layout, Task, get_task

FORMAT_VERSION = 1
KINDS = ("train", "eval")
RECORDINGS_DIR = "recordings"


class RecordingError(ValueError):
    """A recording that is missing, unreadable or does not reproduce; the message says which."""


@dataclass(frozen=True)
class Recording:
    """One recorded episode (module docstring); per-step tuples all have ``steps`` entries."""

    task: Task
    obs: str  # observation mode that acted: "pixels" or "rays"
    n_rays: int  # rays of the ray observation
    episode: int  # index of the episode in the run (per kind)
    frames: int  # [frames] acted in the run before this episode's first step (eval: trained on)
    kind: str  # "train" or "eval"
    layout: Layout
    actions: tuple[int, ...]
    epsilon: tuple[float, ...]  # ε at each step
    branch: tuple[int, ...]  # 0 exploit, 1 explore, 2 transfer
    q_max: tuple[float | None, ...]  # largest Q-value at each step, None where not computed
    outcome: str  # "goal", "collision" or "timeout"
    collided_with: str | None  # "wall" or "obstacle" for a collision
    episode_return: float  # sum of the episode's rewards

    def __post_init__(self) -> None:
        check_obs_mode(self.obs)
        n = len(self.actions)
        for ok, problem in (
            (self.kind in KINDS, f"kind must be one of {KINDS}, got {self.kind!r}"),
            (self.episode >= 0 and self.frames >= 0, "episode and frames must be >= 0"),
            (n > 0, "a recording needs at least one step"),
            (len(self.epsilon) == len(self.branch) == len(self.q_max) == n,
             f"per-step lists differ in length: actions {n}, epsilon {len(self.epsilon)}, "
             f"branch {len(self.branch)}, q_max {len(self.q_max)}"),
            (all(0 <= a < N_ACTIONS for a in self.actions), "actions must be in 0..6"),
            (all(0 <= b < len(BRANCH_NAMES) for b in self.branch), "branches must be in 0..2"),
            (self.outcome in OUTCOMES, f"outcome must be one of {OUTCOMES}, got {self.outcome!r}"),
            ((self.outcome == "collision") == (self.collided_with in ("wall", "obstacle")),
             f"outcome {self.outcome!r} does not go with collided_with {self.collided_with!r}"),
        ):
            if not ok:
                raise RecordingError(f"Recording: {problem}")

    @property
    def steps(self) -> int:
        return len(self.actions)


# ------------------------------------------------------------------------------- one JSON line
def encode(recording: Recording) -> str:
    """The recording as one line of JSON (no newline)."""
    r = recording
    line: dict[str, Any] = {"version": FORMAT_VERSION, "kind": r.kind, "episode": r.episode,
                            "frames": r.frames, "task": r.task.name}
    if TASKS.get(r.task.name) != r.task:  # a custom task travels as data
        line["task_spec"] = dataclasses.asdict(r.task)
    line.update(obs=r.obs, n_rays=r.n_rays, layout=r.layout.obstacles.tolist(),
                actions="".join(map(str, r.actions)), epsilon=[round(e, 6) for e in r.epsilon],
                branch="".join(map(str, r.branch)))
    if any(q is not None for q in r.q_max):
        line["q_max"] = [None if q is None else round(q, 4) for q in r.q_max]
    line.update({"outcome": r.outcome, "collided_with": r.collided_with,
                 "return": r.episode_return})
    return json.dumps(line, separators=(",", ":"))


def decode(text: str, where: str = "recording") -> Recording:
    """The recording in one JSON line; RecordingError naming ``where`` if it is not one."""
    try:
        d = json.loads(text)
        version = d.get("version")
    except (ValueError, AttributeError) as exc:
        raise RecordingError(f"{where}: not a JSON object ({exc})") from None
    if version != FORMAT_VERSION:
        raise RecordingError(f"{where}: recording format version {version!r}; this code reads "
                             f"version {FORMAT_VERSION}")
    try:
        if "task_spec" in d:
            task = Task(**{k: tuple(v) if isinstance(v, list) else v
                           for k, v in d["task_spec"].items()})
        else:
            task = get_task(d["task"])
        return Recording(
            task=task, obs=d["obs"], n_rays=int(d["n_rays"]), episode=int(d["episode"]),
            frames=int(d["frames"]), kind=d["kind"],
            layout=Layout(np.array(d["layout"], dtype=np.float64).reshape(-1, 3)),
            actions=tuple(int(c) for c in d["actions"]),
            epsilon=tuple(float(e) for e in d["epsilon"]),
            branch=tuple(int(c) for c in d["branch"]),
            q_max=tuple(None if q is None else float(q)
                        for q in d.get("q_max") or [None] * len(d["actions"])),
            outcome=d["outcome"], collided_with=d["collided_with"],
            episode_return=float(d["return"]))
    except KeyError as exc:
        raise RecordingError(f"{where}: not a valid recording: no {exc} field") from None
    except (ValueError, TypeError, AttributeError) as exc:
        raise RecordingError(f"{where}: not a valid recording: {exc}") from None


# ------------------------------------------------------------------------------- the recorder
class EpisodeRecorder:
    """Records the game's episodes into ``directory/recordings/{train,eval}.jsonl``.

    ``directory`` is the run directory. The game loop calls, per episode::

        obs, _ = env.reset()
        recorder.start(episode, frames, "train", env.layout)    # frames acted before this one
        ...  obs, reward, terminated, truncated, info = env.step(action)
        recorder.step(action, reward, epsilon, branch, q_max)   # q_max None if not computed
        ...  # when terminated or truncated:
        recorder.end(info["outcome"], info["collided_with"], episode_return)

    An episode that is not kept costs one attribute test per step. An episode started but never
    ended (the run stopped mid-episode) is dropped.
    """

    def __init__(self, directory: Path, every: int, *, task: str | Task, obs: str,
                 n_rays: int = DEFAULT_N_RAYS) -> None:
        if every < 1:
            raise ValueError(f"EpisodeRecorder.every must be >= 1, got {every}")
        self.directory = Path(directory) / RECORDINGS_DIR
        self.every = every
        self.task = get_task(task)
        self.obs = check_obs_mode(obs)
        self.n_rays = n_rays
        self.recorded = 0  # episodes written so far
        self._files: dict[str, TextIO] = {}
        self._head: tuple[int, int, str, Layout] | None = None  # None: not recording this episode
        self._actions: list[int] = []
        self._epsilon: list[float] = []
        self._branch: list[int] = []
        self._q_max: list[float | None] = []
        self._reward_sum = 0.0

    def wants(self, episode: int, kind: str) -> bool:
        """Whether episode ``episode`` of ``kind`` is kept."""
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        return kind == "eval" or episode % self.every == 0

    def start(self, episode: int, frames: int, kind: str, layout: Layout) -> None:
        """Episode ``episode`` of ``kind`` begins on ``layout``, ``frames`` into the run."""
        self._head = None
        if not self.wants(episode, kind):
            return
        obstacles = np.array(layout.obstacles, np.float64).reshape(-1, 3)  # a copy, kept as is
        self._head = (int(episode), int(frames), kind, Layout(obstacles))
        self._actions, self._epsilon, self._branch, self._q_max = [], [], [], []
        self._reward_sum = 0.0

    def step(self, action: int, reward: float, epsilon: float, branch: int,
             q_max: float | None = None) -> None:
        """One env step of the current episode: the action taken, its reward, ε and the branch."""
        if self._head is None:
            return
        self._actions.append(int(action))
        self._epsilon.append(float(epsilon))
        self._branch.append(int(branch))
        self._q_max.append(None if q_max is None else float(q_max))
        self._reward_sum += float(reward)

    def end(self, outcome: str, collided_with: str | None,
            episode_return: float) -> Recording | None:
        """The episode ended; write it if it is kept. Returns the recording written, or None."""
        if self._head is None:
            return None
        episode, frames, kind, layout = self._head
        self._head = None
        if float(episode_return) != self._reward_sum:
            # Rewards are small integers, so any summation order gives the same float: a
            # difference is a bug in the calling loop, and the recording would not re-simulate.
            raise ValueError(f"episode {episode}: episode_return {episode_return} is not the sum "
                             f"of the step rewards ({self._reward_sum})")
        recording = Recording(
            task=self.task, obs=self.obs, n_rays=self.n_rays, episode=episode, frames=frames,
            kind=kind, layout=layout, actions=tuple(self._actions), epsilon=tuple(self._epsilon),
            branch=tuple(self._branch), q_max=tuple(self._q_max), outcome=outcome,
            collided_with=collided_with, episode_return=float(episode_return))
        file = self._files.get(kind) or self._open(kind)
        file.write(encode(recording) + "\n")
        file.flush()  # a crash then loses at most the episode being played
        self.recorded += 1
        return recording

    def _open(self, kind: str) -> TextIO:
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"{kind}.jsonl"
        _cut_torn_tail(path)
        self._files[kind] = path.open("a", encoding="utf-8")
        return self._files[kind]

    def close(self) -> None:
        for file in self._files.values():
            file.close()
        self._files.clear()

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _cut_torn_tail(path: Path) -> None:
    """Cut a last line that a crash left without its newline, so appends start on a fresh line."""
    if not path.exists() or path.stat().st_size == 0:
        return
    with path.open("rb+") as f:
        f.seek(-1, 2)
        if f.read(1) != b"\n":
            f.seek(0)
            f.truncate(f.read().rfind(b"\n") + 1)


# ------------------------------------------------------------------------------- reading
def load_recordings(run_dir: Path, kind: str | None = None) -> list[Recording]:
    """Every recording of a run (train first, then eval, each in file order), or of one kind."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RecordingError(f"run directory {run_dir} does not exist")
    kinds = KINDS if kind is None else (kind,)
    if any(k not in KINDS for k in kinds):
        raise RecordingError(f"kind must be one of {KINDS}, got {kind!r}")
    recordings: list[Recording] = []
    for k in kinds:
        path = run_dir / RECORDINGS_DIR / f"{k}.jsonl"
        if not path.exists():
            continue
        text = path.read_text(encoding="utf-8")
        lines = text.split("\n")
        if not text.endswith("\n"):
            lines = lines[:-1]  # a torn last line (the run crashed while writing it)
        for number, line in enumerate(lines, 1):
            if line.strip():
                recordings.append(decode(line, f"{path}:{number}"))
    return recordings


def find_recording(run_dir: Path, episode: int, kind: str = "train") -> Recording:
    """The recording of episode ``episode`` of ``kind`` (the newest if the run wrote it twice)."""
    recordings = load_recordings(run_dir, kind)
    for recording in reversed(recordings):
        if recording.episode == episode:
            return recording
    if not recordings:
        raise RecordingError(f"episode {episode} was not recorded; no {kind} episodes were "
                             f"recorded in {Path(run_dir) / RECORDINGS_DIR}")
    episodes = sorted({r.episode for r in recordings})
    shown = ", ".join(map(str, episodes[:10])) + (f", ..., {episodes[-1]}" if len(episodes) > 10
                                                  else "")
    raise RecordingError(f"episode {episode} was not recorded; recorded {kind} episodes: {shown} "
                         f"({len(episodes)} in all)")


# ------------------------------------------------------------------------------- re-simulation
@dataclass(frozen=True)
class Resimulation:
    """A re-simulated recording: the agent's pose before every step and after the last."""

    recording: Recording
    poses: np.ndarray  # (steps + 1, 3) float64 (x, y, θ): poses[t] is where action t was chosen
    rewards: np.ndarray  # (steps,) float64: reward of each step
    returns: np.ndarray  # (steps,) float64: cumulative reward after each step

    @property
    def task(self) -> Task:
        return self.recording.task

    @property
    def layout(self) -> Layout:
        return self.recording.layout

    @property
    def steps(self) -> int:
        return self.recording.steps


def resimulate(recording: Recording) -> Resimulation:
    """Re-run the episode; RecordingError unless outcome and return equal the recorded ones."""
    r = recording
    # Physics does not depend on the observation mode: rays keep pygame out of re-simulation.
    env = CollisionAvoidanceEnv(r.task, obs="rays", n_rays=r.n_rays)
    _, info = env.reset(options={"layout": r.layout})
    poses, rewards = [info["pose"]], []
    outcome: str | None = None
    for t, action in enumerate(r.actions):
        if outcome is not None:
            raise RecordingError(f"{r.kind} episode {r.episode}: the re-simulated episode ended "
                                 f"({outcome}) after {t} steps, the recording has {r.steps}")
        _, reward, _, _, info = env.step(action)
        poses.append(info["pose"])
        rewards.append(reward)
        outcome = info["outcome"]
    total = sum(rewards, 0.0)
    got = (outcome, info["collided_with"], total)
    want = (r.outcome, r.collided_with, r.episode_return)
    if got != want:
        raise RecordingError(f"{r.kind} episode {r.episode} does not reproduce: re-simulated "
                             f"outcome {got[0]} ({got[1]}) with return {got[2]}, recorded "
                             f"{want[0]} ({want[1]}) with return {want[2]}")
    rewards_array = np.array(rewards, dtype=np.float64)
    return Resimulation(recording=r, poses=np.array(poses, dtype=np.float64),
                        rewards=rewards_array, returns=np.cumsum(rewards_array))
