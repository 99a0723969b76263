"""Reading an experiment directory: the one way the report (and anyone else) reads runs.

Input (nothing else is read, so runs merged from several machines into one layout work):

  EXP_DIR/experiment.json        written by ``experiment/experiment.py``: profile, frame budget,
                                 configurations, experts, and the tasks with their seeds,
                                 configurations and levels
  EXP_DIR/runs/<task>/<configuration>/seed_<s>/episodes.jsonl   one record per finished episode
  EXP_DIR/runs/<task>/<configuration>/seed_<s>/eval.jsonl       one greedy evaluation point a line
  EXP_DIR/runs/<task>/<configuration>/seed_<s>/DONE             written last by a complete run

An experiment.json of the first edition (no ``tasks``; runs under ``runs/<configuration>/``) is
read as one main task, ``target``, taught by one expert. A run without DONE, without
episodes.jsonl, with an unreadable line or with no episodes is skipped and listed in ``missing``;
a run without evaluation points is kept (its greedy curve is absent).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiment.design.plan import DONE, Configuration


@dataclass(frozen=True)
class RunData:
    """One complete run: its episodes and its greedy evaluation points, in order."""

    config: str  # configuration name
    seed: int
    returns: np.ndarray  # (episodes,) total reward of each episode          [return]
    frames: np.ndarray  # (episodes,) cumulative frames at each episode's end [frames]
    success: np.ndarray  # (episodes,) bool: the episode reached the goal
    eval_frames: np.ndarray  # (points,) frame of each greedy evaluation point [frames]
    eval_success: np.ndarray  # (points,) greedy success rate at that point   [0, 1]


@dataclass(frozen=True)
class TaskData:
    """One target task: which runs it asked for and the complete ones it has."""

    task: str  # game.world task name
    role: str  # "main" or "sensitivity"
    seeds: tuple[int, ...]
    configurations: tuple[str, ...]  # names, in experiment.json's order
    levels: Mapping[str, float]  # random_return, straight_success_rate, ... (may be empty)
    runs: Mapping[str, Mapping[int, RunData]]  # configuration name -> seed -> run


@dataclass(frozen=True)
class Experiment:
    """What an experiment directory holds."""

    exp_dir: Path
    spec: Mapping  # type: ignore[type-arg] # experiment.json as read
    profile: str
    frame_scale: float | None  # our frame budgets / the paper's
    budget: int  # [frames] a target run's budget (from experiment.json, else the longest run)
    configurations: Mapping[str, Configuration]
    experts: tuple[Mapping, ...]  # type: ignore[type-arg] # experiment.json's expert entries
    tasks: tuple[TaskData, ...]
    missing: tuple[str, ...]  # one line per skipped run: which, and why
    command: str = ""  # the command that made the experiment, if recorded
    n_experts: int = 1

    def expert_of(self, seed: int) -> int:
        """The expert that taught target seed ``seed`` (seed mod the number of experts)."""
        return seed % self.n_experts

    def main(self) -> TaskData | None:
        return next((t for t in self.tasks if t.role == "main"), None)


class ExperimentUnreadable(ValueError):
    """A file of an experiment directory holds what no run writes (a success rate of 7, a
    string for a number, NaN, a manifest of the wrong shape); the message, one line, names the
    file and the field. The report refuses rather than compute from it."""


def _number(path: Path, number: int, record: object, name: str, low: float, high: float,
            integer: bool = False) -> float:
    """``record[name]``, checked: a finite int or float (never a bool or a string) in
    [``low``, ``high``]; ExperimentUnreadable naming the file, line and field otherwise."""
    value = record.get(name) if isinstance(record, dict) else None
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if not ok or isinstance(value, bool) or not low <= value <= high:  # NaN fails the range
        kind = "an int" if integer else "a number"
        raise ExperimentUnreadable(f"{path} line {number}: field {name!r} is {value!r:.60}, "
                                   f"not {kind} in [{low:g}, {high:g}]")
    return float(value)


def _read_jsonl(path: Path) -> list[dict] | str:  # type: ignore[type-arg]
    records = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except ValueError as error:
            return f"{path.name} line {number} unreadable ({error})"
    return records


def read_run(run_dir: Path, name: str, seed: int) -> RunData | str:
    """The run in ``run_dir``, or why it is skipped."""
    episodes = run_dir / "episodes.jsonl"
    if not run_dir.is_dir():
        return "no run directory"
    if not episodes.is_file():
        return "episodes.jsonl missing"
    if not (run_dir / DONE).exists():
        return "DONE marker absent (run incomplete)"
    found = _read_jsonl(episodes)
    if isinstance(found, str):
        return found
    # Ranges as the learner writes them: a return is at least -900 - step limit and at most
    # +200 per episode (generously bounded), frames never negative.
    rows = sorted((int(_number(episodes, i, r, "episode", 0, 2**53, integer=True)),
                   _number(episodes, i, r, "return", -1e9, 1e9),
                   _number(episodes, i, r, "frames", 0, 2**53, integer=True),
                   r.get("outcome") == "goal") for i, r in enumerate(found, start=1))
    if not rows:
        return "episodes.jsonl has no episodes"
    points: list[tuple[int, float]] = []
    eval_log = run_dir / "eval.jsonl"
    if eval_log.is_file():
        evaluated = _read_jsonl(eval_log)
        if isinstance(evaluated, str):
            return evaluated
        points = sorted((int(_number(eval_log, i, p, "frame", 0, 2**53, integer=True)),
                         _number(eval_log, i, p, "success_rate", 0.0, 1.0))
                        for i, p in enumerate(evaluated, start=1))
    return RunData(name, seed, np.array([r[1] for r in rows]), np.array([r[2] for r in rows]),
                   np.array([r[3] for r in rows], dtype=bool),
                   np.array([p[0] for p in points], dtype=float),
                   np.array([p[1] for p in points], dtype=float))


def _configuration(c: Mapping) -> Configuration:  # type: ignore[type-arg]
    return Configuration(c["name"], c.get("label", c["name"]), c.get("kind", c["name"]),
                         c.get("transfer_period"), c.get("paper_transfer_period"),
                         c.get("transfer_belief"), c.get("top_k"), c.get("twin_of", ""),
                         tuple(sorted((c.get("set") or {}).items())))


def load_experiment(exp_dir: Path) -> Experiment:
    """Read experiment.json and every run it names; incomplete runs go to ``missing``."""
    exp_dir = Path(exp_dir)
    path = exp_dir / "experiment.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: is {exp_dir} an experiment directory?")
    try:
        spec = json.loads(path.read_text())
        if not isinstance(spec, dict):
            raise TypeError(f"a JSON {type(spec).__name__}, not an object")
        return _load(exp_dir, spec)
    except ExperimentUnreadable:
        raise
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError) as exc:
        what = f"field {exc.args[0]!r} missing" if isinstance(exc, KeyError) else str(exc)
        raise ExperimentUnreadable(f"{path} is not an experiment manifest: "
                                   f"{type(exc).__name__}: {what[:200]}") from None


def _load(exp_dir: Path, spec: dict) -> Experiment:  # type: ignore[type-arg]
    configurations = {c["name"]: _configuration(c) for c in spec.get("configurations", [])}
    if "tasks" in spec:
        task_specs = spec["tasks"]
        experts = tuple(spec.get("experts", []))
        layout = "runs/{task}/{name}/seed_{seed}"
    else:  # the first edition: one task, one expert
        levels = dict(spec.get("levels") or {})
        task_specs = [{"task": "target", "role": "main", "seeds": spec.get("seeds", []),
                       "configurations": list(configurations), "levels": levels}]
        experts = ({"checkpoint": spec.get("expert", ""), "eval": spec.get("expert_eval")},) \
            if spec.get("expert_eval") else ()
        layout = "runs/{name}/seed_{seed}"
    missing: list[str] = []
    tasks = []
    longest = 0.0
    for t in task_specs:
        seeds = tuple(int(s) for s in t.get("seeds", []))
        names = tuple(n for n in t.get("configurations", []) if n in configurations)
        runs: dict[str, dict[int, RunData]] = {}
        for name in names:
            runs[name] = {}
            for seed in seeds:
                run_dir = exp_dir / layout.format(task=t["task"], name=name, seed=seed)
                run = read_run(run_dir, name, seed)
                if isinstance(run, str):
                    missing.append(f"{t['task']}/{name} seed {seed}: {run}")
                else:
                    runs[name][seed] = run
                    longest = max(longest, float(run.frames[-1]))
            listed = {f"seed_{s}" for s in seeds}
            parent = (exp_dir / layout.format(task=t["task"], name=name, seed=0)).parent
            extra = sorted(d.name for d in parent.glob("seed_*") if d.name not in listed)
            missing += [f"{t['task']}/{name} {d}: ignored, seed not listed in experiment.json"
                        for d in extra]
        levels = {k: v for k, v in (t.get("levels") or {}).items()
                  if isinstance(v, (int, float)) and not isinstance(v, bool)}
        tasks.append(TaskData(t["task"], t.get("role", "main"), seeds, names, levels, runs))
    budget = int(spec.get("budget_frames") or longest)
    n_experts = max(1, len(experts))
    return Experiment(exp_dir, spec, str(spec.get("profile", "?")), spec.get("frame_scale"),
                      budget, configurations, experts, tuple(tasks), tuple(missing),
                      str(spec.get("command", "")), n_experts)
