"""The paper's experiment: source-task experts, then target tasks under six configurations.

Configurations (section 5 of the paper)
    * ``bootstrap``: the student starts from random weights and follows ε-greedy;
    * ``copy_expert``: the student starts from the expert's weights and follows ε-greedy from ε = 1;
    * ``transfer_150k`` .. ``transfer_1m``: ε_T-greedy with β0 = 0.9 and T_tran of 150k, 300k, 700k
      and 1M paper frames; the student starts from the expert's weights (section 3.2), or from
      random weights with ``student_init="random"`` (the JSRL-style variant that separates the two
      effects).

Experts and tasks
    ``experts`` source-task experts are trained independently (expert k with seed k); target run
    seed s learns from expert ``s % experts``, so with 3 experts and 10 seeds experts 0, 1 and 2
    teach seeds {0, 3, 6, 9}, {1, 4, 7} and {2, 5, 8}, the same in every configuration (runs of
    one seed share their expert, their layouts and their random streams: they are paired). The
    main target task is the paper's ``target`` (two obstacles); a profile may add sensitivity
    tasks (``clutter``: eight small obstacles, which the source experts solve less often than the
    target task) with fewer configurations.

Profiles
    * ``paper``: the paper's table, exactly (pixels, ε 1 → 0.1 over 1M frames, about 4.3M frames
      = 50,000 episodes per run, 10 seeds). For a GPU and days of compute.
    * ``quick``: rays, and every schedule's frame count (ε annealing, T_tran, the run's budget)
      scaled by one factor, 0.015, so each T_tran keeps its ratio to the annealing period. The
      replay capacity (50,000) and learning start (1,000 frames) are kept. 3 experts, 10 seeds on
      the target task; bootstrap, copy expert and T_tran 150k and 1M with 10 seeds on ``clutter``
      (at 5 seeds a paired sign-flip test cannot reach p < 0.05: its smallest p is 2/32).
    * ``smoke``: the quick profile's schedules with 1 expert and 2 seeds on the target task only:
      the whole pipeline in minutes (the README's test of the main job).
    * ``pixels``: the quick profile's question on pixels with the paper's network
      (``mnih2013_dueling_cnn``, torch-dqn): the same factor 0.015 (so every schedule, and the
      target runs' 64,500 frames, are the rays profile's and the two tables compare like with
      like), one source-task expert (the pixels run config: the quick expert's 60,000 frames)
      and 3 seeds on the target task: what fits in about 3 hours on 2 CPU cores.

Layout of the experiment directory
    ``experiment.json`` (profile, scale, the command, experts, tasks with their seeds and
    configurations, each task's levels; paths relative to the directory), ``experts/expert_<k>/``
    (the source-task runs), and ``runs/<task>/<configuration>/seed_<s>/``, each an ordinary run
    directory (config, episodes, evaluation points, checkpoints, ``DONE`` once complete). Rerunning
    the same command skips complete runs and reruns the others from their start;
    ``print_commands`` lists one ``launch.py train`` command per run for a scheduler, and
    ``launch.py report`` merges whatever run directories exist.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from experiment import paper
from experiment.config import (
    RunConfig, config_hash, paper_profile, pixels_profile, quick_profile, save_config,
    with_overrides,
)
from experiment.load import Configuration
from experiment.run import DONE, ROOT
from game.policy import EpsilonSchedule, TransferSchedule
from learner.backends import DEFAULT_BACKEND
from learner.config import DEFAULT_DEVICE
from protocol.checkpoint import CheckpointError, foreign_entries
from protocol.progress import ProgressLine

CONFIGURATION_NAMES = ("bootstrap", "copy_expert",
                       *(f"transfer_{tag}" for tag in paper.TRANSFER_PERIODS))


@dataclass(frozen=True)
class TargetTask:
    """One target task of an experiment and the runs it gets."""

    task: str  # a game.world task name
    role: str  # "main" (the paper's question) or "sensitivity"
    seeds: int  # runs per configuration (seeds 0 .. seeds - 1)
    configurations: tuple[str, ...] = CONFIGURATION_NAMES


@dataclass(frozen=True)
class ExperimentProfile:
    """How big an experiment is."""

    name: str
    frame_scale: float  # every schedule's frame count is the paper's times this
    seeds: int  # runs per configuration on the main target task
    base: RunConfig  # the source-task (expert) run's config; target runs derive from it
    backend: str = DEFAULT_BACKEND  # the learner backend of every run
    experts: int = 1  # independently trained source-task experts
    sensitivity: tuple[TargetTask, ...] = ()  # further target tasks
    eval_points: int = 50  # greedy evaluation points per target run (evenly spaced in frames)
    # Its configurations, periods in paper frames (empty: the paper's, from experiment/paper.py)
    configs: tuple[Configuration, ...] = ()
    student_start: str = "expert"  # where ε_T-greedy's student starts: "expert" or "random"
    main_task: str = "target"
    spec: str = ""  # the spec file it was read from, if any
    base_name: str = ""  # the spec's base run config: "quick", "pixels" or "paper"

    def __post_init__(self) -> None:
        names = [c.name for c in configurations(self)]
        for task in self.sensitivity:
            unknown = set(task.configurations) - set(names)
            if unknown:
                raise ValueError(f"TargetTask {task.task}: unknown configuration(s) "
                                 f"{sorted(unknown)}; the profile has {names}")

    def tasks(self, seeds: int | None = None) -> list[TargetTask]:
        """The main target task (with ``seeds`` seeds if given), then the sensitivity tasks
        (with at most that many)."""
        seeds = self.seeds if seeds is None else seeds
        names = tuple(c.name for c in configurations(self))
        return [TargetTask(self.main_task, "main", seeds, names),
                *(replace(t, seeds=min(t.seeds, seeds)) for t in self.sensitivity)]


BASES = {"quick": quick_profile, "pixels": pixels_profile, "paper": paper_profile}


def profile_from_spec(path: Path) -> ExperimentProfile:
    """The experiment a spec file describes (``experiment/spec.py``); SpecError names what is
    wrong with it."""
    from experiment.spec import SpecError, read_spec

    data = read_spec(path)
    if data["base"] not in BASES:
        raise SpecError(f"spec {path}: base must be one of {sorted(BASES)}, got "
                        f"{data['base']!r}")
    configs = tuple(Configuration(c["name"], c["label"], c["kind"], None,
                                  c.get("transfer_period"), c.get("transfer_belief"),
                                  c.get("top_k")) for c in data["configurations"])
    main, *others = data["tasks"]
    names = tuple(c.name for c in configs)
    sensitivity = tuple(TargetTask(t["task"], t["role"], t.get("seeds", data["seeds"]),
                                   tuple(t.get("configurations", names))) for t in others)
    try:
        return ExperimentProfile(
            data["name"], float(data["frame_scale"]), data["seeds"], BASES[data["base"]](),
            data["backend"], experts=data["experts"], sensitivity=sensitivity,
            eval_points=data["eval_points"], configs=configs,
            student_start=data["student_start"], main_task=main["task"], spec=str(path),
            base_name=data["base"])
    except ValueError as exc:
        raise SpecError(f"spec {path}: {exc}") from None


def configurations(profile: ExperimentProfile,
                   names: tuple[str, ...] | None = None) -> list[Configuration]:
    """The profile's configurations (those of ``names``), T_tran scaled to its frames."""
    found = list(profile.configs)
    if not found:  # a profile made in code: the paper's
        found = [Configuration("bootstrap", "bootstrap", "bootstrap"),
                 Configuration("copy_expert", "copy expert", "copy_expert")]
        for tag, frames in paper.TRANSFER_PERIODS.items():
            label = f"T_tran {tag.replace('m', 'M')}"  # the paper's spelling: 150k ... 1M
            found.append(Configuration(f"transfer_{tag}", label, "transfer", None, frames,
                                       paper.TRANSFER_BELIEF, paper.TOP_K))
    found = [replace(c, transfer_period=max(1, round(c.paper_transfer_period *
                                                     profile.frame_scale)))
             if c.kind == "transfer" else c for c in found]
    return [c for c in found if names is None or c.name in names]


def budget(profile: ExperimentProfile) -> int:
    """A target run's frame budget."""
    return round(paper.BUDGET * profile.frame_scale)


def target_config(profile: ExperimentProfile, configuration: Configuration, seed: int,
                  expert: Path, student_init: str = "expert", task: str = "target") -> RunConfig:
    """The RunConfig of one target-task run."""
    base = profile.base
    scale = profile.frame_scale
    epsilon = EpsilonSchedule(paper.EPSILON_START, paper.EPSILON_FINAL,
                              round(paper.ANNEAL * scale))
    transfer, init = TransferSchedule(), ""
    if configuration.kind == "transfer":
        transfer = TransferSchedule(
            paper.TRANSFER_BELIEF if configuration.transfer_belief is None
            else configuration.transfer_belief, int(configuration.transfer_period or 0),
            paper.TOP_K if configuration.top_k is None else configuration.top_k)
        init = str(expert) if student_init == "expert" else ""
    elif configuration.kind == "copy_expert":
        init = str(expert)
    acting = replace(base.acting, epsilon=epsilon, transfer=transfer,
                     expert=str(expert) if configuration.kind == "transfer" else "")
    frames = budget(profile)
    period = max(1, frames // profile.eval_points) if base.eval.period else 0
    return with_overrides(base, **{
        "env.task": task, "seed": seed, "total_frames": frames, "eval.period": period,
        "acting": acting, "learner.init_from": init})


@dataclass
class Run:
    name: str  # "configuration/seed_s"
    config: RunConfig
    run_dir: Path
    backend: str = DEFAULT_BACKEND

    @property
    def done(self) -> bool:
        marker = self.run_dir / DONE
        if not marker.is_file():
            return False
        try:
            done = json.loads(marker.read_text())
            return (done["config_hash"] == config_hash(self.config)
                    and done.get("backend", self.backend) == self.backend)
        except (ValueError, KeyError, TypeError):
            return False

    def command(self, python: str = sys.executable, device: str = "cpu") -> list[str]:
        """``launch.py train`` for this run (from the repository root)."""
        return [python, "launch.py", "train", "--config", str(self.run_dir / "config.json"),
                "--run-dir", str(self.run_dir), "--device", device, "--backend", self.backend,
                "--no-progress"]


def expert_index(seed: int, experts: int) -> int:
    """The expert that target run ``seed`` learns from (the same in every configuration)."""
    return seed % experts


def plan(exp_dir: Path, profile: ExperimentProfile, tasks: list[TargetTask],
         experts: list[Path], student_init: str) -> list[Run]:
    """Every target-task run, with its config written into its run directory."""
    runs = []
    for target in tasks:
        for configuration in configurations(profile, target.configurations):
            for seed in range(target.seeds):
                run_dir = exp_dir / "runs" / target.task / configuration.name / f"seed_{seed}"
                expert = experts[expert_index(seed, len(experts))]
                config = target_config(profile, configuration, seed, expert, student_init,
                                       target.task)
                runs.append(Run(f"{target.task}/{configuration.name}/seed_{seed}", config,
                                run_dir, profile.backend))
    return runs


# Layouts for what is reported of the experts and of each task's levels: from a seed that
# neither training (small seeds, SeedSequence draws) nor the evaluator (EvalConfig.layout_seed,
# which chose the best checkpoint) uses, so the experts' figures are not those they were selected on.
HELD_OUT_LAYOUT_SEED = 3_000_000_019
STRAIGHT = 3  # action a4: full speed straight ahead


def scripted(task: str, n_rays: int, action: int | None, episodes: int = 300,
             seed: int = HELD_OUT_LAYOUT_SEED) -> dict[str, float]:
    """Success rate and mean return on ``task`` of a policy that always takes ``action``, or of a
    uniform-random one for ``None``."""
    from experiment.evaluate import constant_policy, play_episodes, random_policy
    from game.env import CollisionAvoidanceEnv

    env = CollisionAvoidanceEnv(task, "rays", n_rays=n_rays)
    # The actions' stream is seeded as the layouts' is, but is a generator of its own.
    policy = random_policy(np.random.default_rng(seed)) if action is None \
        else constant_policy(action)
    returns, wins = [], 0
    for episode in play_episodes(env, policy, episodes, seed):
        returns.append(episode.episode_return)
        wins += episode.info["outcome"] == "goal"
    return {"success_rate": wins / episodes, "mean_return": float(np.mean(returns))}


def task_levels(task: str, n_rays: int, episodes: int = 300,
                seed: int = HELD_OUT_LAYOUT_SEED) -> dict[str, object]:
    """What a task asks, on held-out layouts: a uniform-random policy's success and return, and
    the share of layouts solved by driving straight ahead (the task's easy part)."""
    rnd, straight = (scripted(task, n_rays, a, episodes, seed) for a in (None, STRAIGHT))
    return {"random_return": rnd["mean_return"], "random_success_rate": rnd["success_rate"],
            "straight_success_rate": straight["success_rate"],
            "straight_return": straight["mean_return"], "episodes": episodes, "layout_seed": seed}


def expert_summary(expert: Path, n_rays: int, episodes: int = 300,
                   seed: int = HELD_OUT_LAYOUT_SEED,
                   tasks: tuple[str, ...] = ("source", "target")) -> dict[str, object]:
    """The expert's greedy success on each of ``tasks``, on held-out layouts, with 95% Wilson
    intervals; and, if it is a best checkpoint, the evaluation point it came from."""
    from experiment.evaluate import check_fits, obs_mode_of, play, wilson_interval
    from experiment.evaluator import weights_digest
    from protocol.checkpoint import load_weights

    arch, params, meta = load_weights(expert)
    check_fits(arch.in_shape, obs_mode_of(arch.name), n_rays, expert)
    summary: dict[str, object] = {"checkpoint": str(expert), "weights_sha256": weights_digest(params),
                                  "episodes": episodes, "layout_seed": seed}
    if "eval_frame" in meta:
        summary["selected_at_frame"] = int(meta["eval_frame"])
        summary["selection_success_rate"] = float(meta["eval_success_rate"])
    for task in tasks:
        result = play(arch, params, task, episodes, seed, n_rays)
        wins = int(result["outcomes"].get("goal", 0))
        low, high = wilson_interval(wins, episodes)
        summary[task] = {"success_rate": result["success_rate"], "ci95": [low, high],
                         "mean_return": result["mean_return"], "outcomes": result["outcomes"]}
    return summary


def _digest(checkpoint: Path) -> str:
    from experiment.evaluator import weights_digest
    from protocol.checkpoint import load_weights

    return weights_digest(load_weights(checkpoint)[1])


class ExperimentRefused(RuntimeError):
    """Going on would destroy something that is not this experiment's to destroy."""


def _clear(run_dir: Path) -> None:
    """An incomplete run restarts from its beginning: its old files would mix with the new.
    Only a run's own files go; anything else in the directory stops the experiment first
    (:func:`check_safe`)."""
    if run_dir.exists():
        keep = {"config.json", *foreign_entries(run_dir)}
        for entry in run_dir.iterdir():
            if entry.name not in keep:
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()


def complete_elsewise(run: Run) -> str | None:
    """Why ``run``'s directory holds a *complete* run of another config or backend (which a
    rerun would wipe), or None."""
    marker = run.run_dir / DONE
    if not marker.is_file() or run.done:
        return None
    try:
        done = json.loads(marker.read_text())
        backend = done.get("backend", run.backend)
        if backend != run.backend:
            return f"is complete with backend {backend}, not {run.backend}"
        return "is complete with another config" if done["config_hash"] != \
            config_hash(run.config) else None
    except (ValueError, KeyError, TypeError):
        return None  # an unreadable marker: an incomplete run


def check_safe(runs: list[Run]) -> None:
    """ExperimentRefused, before anything is started, if running ``runs`` would delete a file
    that no run wrote, or a run complete under another config or backend."""
    problems = []
    for run in runs:
        if run.done:
            continue
        foreign = foreign_entries(run.run_dir)
        if foreign:
            problems.append(f"{run.run_dir} holds {', '.join(foreign)}, which no run writes")
        why = complete_elsewise(run)
        if why:
            problems.append(f"{run.run_dir} {why}")
    if problems:
        shown = "; ".join(problems[:3]) + (f"; and {len(problems) - 3} more"
                                            if len(problems) > 3 else "")
        raise ExperimentRefused(f"not going on, to destroy nothing: {shown}. Use another --out, "
                                "or move those away yourself")


@dataclass(frozen=True)
class OnRay:
    """Where ``execute`` runs: on the Ray cluster ``ray`` (the connected module), each run a
    task of ``cpus`` CPUs and ``gpus`` GPUs (``--device cuda`` when it has one)."""

    ray: Any
    cpus: float = 1.0
    gpus: float = 0.0


def _start(run: Run, on_ray: OnRay | None = None):  # type: ignore[no-untyped-def]
    _clear(run.run_dir)
    run.run_dir.mkdir(parents=True, exist_ok=True)
    save_config(run.config, run.run_dir / "config.json")
    if on_ray is not None:
        from experiment.cluster import start_train

        command = run.command(device="cuda" if on_ray.gpus else "cpu")[2:]  # after launch.py
        return start_train(on_ray.ray, command, run.run_dir / "train.log", on_ray.cpus,
                           on_ray.gpus)
    with (run.run_dir / "train.log").open("w") as log:  # the child keeps its own descriptor
        return subprocess.Popen(run.command(), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def execute(runs: list[Run], parallel: int, progress: ProgressLine,
            on_ray: OnRay | None = None) -> list[str]:
    """Run every run not yet complete, ``parallel`` at a time (here, or as Ray tasks with
    ``on_ray``); returns the names that failed. ExperimentRefused first if that would destroy
    anything that is not an incomplete run's."""
    check_safe(runs)
    todo = [run for run in runs if not run.done]
    total, skipped = len(runs), len(runs) - len(todo)
    running: dict[str, tuple[Run, subprocess.Popen, float]] = {}
    durations: list[float] = []
    failed: list[str] = []
    started = time.monotonic()
    try:
        while todo or running:
            while todo and len(running) < parallel:
                run = todo.pop(0)
                running[run.name] = (run, _start(run, on_ray), time.monotonic())
            for name, (run, proc, t0) in list(running.items()):
                if proc.poll() is not None:
                    del running[name]
                    if proc.returncode == 0 and run.done:
                        durations.append(time.monotonic() - t0)
                        # A complete run is never resumed: its learner states (two replays'
                        # worth) would only fill the disk, 31 runs over.
                        shutil.rmtree(run.run_dir / "state", ignore_errors=True)
                    else:
                        failed.append(name)
                        progress.close()
                        why = getattr(proc, "error", "")  # a Ray task's own failure
                        print(f"experiment: run {name} failed (exit {proc.returncode}); "
                              f"see {run.run_dir / 'train.log'}" + (f"; {why}" if why else ""),
                              flush=True)
            done = total - len(todo) - len(running)
            mean = float(np.mean(durations)) if durations else _projected(running)
            left = (len(todo) + len(running)) * mean / parallel
            eta = "?" if np.isnan(left) else time.strftime("%M:%S", time.gmtime(left)) \
                if left < 3600 else f"{left / 3600:.1f} h"
            progress.update(
                f"experiment | runs {done}/{total} done ({skipped} skipped, {len(failed)} failed)"
                f" | running: {', '.join(running) or '-'} | elapsed "
                f"{time.strftime('%H:%M:%S', time.gmtime(time.monotonic() - started))} | left ~{eta}")
            time.sleep(0.5)
    except KeyboardInterrupt:
        for _, proc, _ in running.values():
            proc.terminate()
        for _, proc, _ in running.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        raise
    progress.close()
    return failed


def _frames_done(run_dir: Path) -> int:
    """The frames a running run's learner has processed, from its metrics file's last line."""
    path = run_dir / "learner_metrics.jsonl"
    try:
        with path.open("rb") as f:
            f.seek(max(path.stat().st_size - 8192, 0))
            last = f.read().splitlines()[-1]
        return int(json.loads(last)["frames"])
    except (OSError, IndexError, ValueError, KeyError, TypeError):
        return 0


def _projected(running: dict) -> float:  # type: ignore[type-arg]
    """[s] a run's length before any has ended, from how far the running ones have got (NaN
    until one has processed 5% of its frames)."""
    guesses = []
    for run, _, t0 in running.values():
        total = run.config.total_frames * run.config.learner.games
        frames = _frames_done(run.run_dir)
        if total and frames >= 0.05 * total:
            guesses.append((time.monotonic() - t0) * total / frames)
    return float(np.median(guesses)) if guesses else float("nan")


def _relative(path: Path, exp_dir: Path) -> str:
    return os.path.relpath(path, exp_dir)


def write_manifest(exp_dir: Path, profile: ExperimentProfile, tasks: list[TargetTask],
                   experts: list[Path], student_init: str, command: str = "",
                   experts_eval: list | None = None,  # type: ignore[type-arg]
                   levels: dict | None = None) -> None:  # type: ignore[type-arg]
    """experiment.json: what the report needs to read the runs (paths relative to EXP_DIR)."""
    manifest: dict[str, object] = {
        "edition": 2, "profile": profile.name, "frame_scale": profile.frame_scale,
        "budget_frames": budget(profile), "eval_points": profile.eval_points,
        "student_init": student_init, "backend": profile.backend,
        "transfer_belief": paper.TRANSFER_BELIEF, "top_k": paper.TOP_K,
        "command": command,
        "expert_of_seed": f"seed % {len(experts)}",
        "experts": [{"name": p.parents[1].name, "seed": k, "checkpoint": _relative(p, exp_dir),
                     **({"eval": experts_eval[k]} if experts_eval else {})}
                    for k, p in enumerate(experts)],
        "configurations": [
            {"name": c.name, "label": c.label, "kind": c.kind,
             **({"transfer_period": c.transfer_period,
                 "paper_transfer_period": c.paper_transfer_period,
                 "transfer_belief": c.transfer_belief, "top_k": c.top_k}
                if c.kind == "transfer" else {})}
            for c in configurations(profile)],
        "tasks": [{"task": t.task, "role": t.role, "seeds": list(range(t.seeds)),
                   "configurations": list(t.configurations),
                   **({"levels": levels[t.task]} if levels and t.task in levels else {})}
                  for t in tasks],
    }
    if levels and "source" in levels:
        manifest["source_levels"] = levels["source"]
    (exp_dir / "experiment.json").write_text(json.dumps(manifest, indent=2) + "\n")


def expert_runs(exp_dir: Path, profile: ExperimentProfile) -> list[Run]:
    """The source-task experts: expert k is the base config with seed k."""
    return [Run(f"expert_{k}", with_overrides(profile.base, seed=k),
                exp_dir / "experts" / f"expert_{k}", profile.backend)
            for k in range(profile.experts)]


def run_experiment(exp_dir: Path, profile_name: str | ExperimentProfile = "quick",
                   seeds: int | None = None, backend: str | None = None,
                   parallel: int = 2, expert: Path | None = None, student_init: str | None = None,
                   print_commands: bool = False, progress: bool = True,
                   command: str = "", on_ray: OnRay | None = None) -> list[str]:
    """Train (or reuse) the experts, then every target run not yet complete; returns failures.

    With ``expert`` that one checkpoint teaches every run (no expert is trained). With
    ``print_commands`` nothing is trained: the configs are written and one command is printed
    per run not yet complete (the experts' first, when they are to be trained here)."""
    profile = PROFILES[profile_name] if isinstance(profile_name, str) else profile_name
    student_init = student_init or profile.student_start
    if backend:
        profile = replace(profile, backend=backend)
    if expert is not None:  # before anything is written: a missing or damaged one stops here
        from experiment.evaluate import check_fits, obs_mode_of
        from protocol.checkpoint import load_weights

        if not Path(expert).is_file():
            raise FileNotFoundError(f"expert checkpoint {expert} does not exist")
        arch, _, _ = load_weights(Path(expert))  # CheckpointError if it is not a network
        if obs_mode_of(arch.name) != profile.base.env.obs:
            raise CheckpointError(f"expert {expert} is a {obs_mode_of(arch.name)} network, but "
                                  f"the {profile.name} profile plays {profile.base.env.obs}")
        check_fits(arch.in_shape, profile.base.env.obs, profile.base.env.n_rays, Path(expert))
    # Absolute paths: the expert's path is part of every target run's config (and hash), so the
    # same directory spelled another way must not make complete runs look incomplete.
    exp_dir = Path(exp_dir).resolve()
    exp_dir.mkdir(parents=True, exist_ok=True)
    line = ProgressLine(progress)
    tasks = profile.tasks(seeds)
    own = expert_runs(exp_dir, profile) if expert is None else []
    # An expert is the best source-task checkpoint by its run's evaluator (its path is fixed
    # before the run, since every target run's config names it).
    base = profile.base
    evaluated = base.eval.period and base.total_frames * base.learner.games >= base.eval.period
    name = "best.safetensors" if evaluated else "final.safetensors"
    experts = [run.run_dir / "checkpoints" / name for run in own] or [Path(expert).resolve()]
    runs = plan(exp_dir, profile, tasks, experts, student_init)
    manifest = exp_dir / "experiment.json"
    earlier = json.loads(manifest.read_text()) if manifest.is_file() else {}
    write_manifest(exp_dir, profile, tasks, experts, student_init, command)
    if print_commands:
        groups = [("# 1. the experts: run these first, every run below learns from them", own),
                  ("# 2. the target runs: after the experts, in any order or all at once", runs)]
        if not any(not run.done for run in own + runs):
            return []
        for title, group in groups:
            todo = [run for run in group if not run.done]
            if todo:
                print(title)
            for run in todo:
                run.run_dir.mkdir(parents=True, exist_ok=True)
                save_config(run.config, run.run_dir / "config.json")
                print(" ".join(shlex.quote(arg) for arg in run.command("python", DEFAULT_DEVICE)))
        print(f"# then: python launch.py report {shlex.quote(str(exp_dir))}")
        return []
    if own:
        failed = execute(own, parallel, line, on_ray)
        if failed:
            return failed
    for path in experts:
        if not path.is_file():
            raise FileNotFoundError(f"expert checkpoint {path} does not exist")
    n_rays = profile.base.env.n_rays
    names = ("source", *(t.task for t in tasks))
    # A few seconds each; not again on a rerun with the same experts and tasks.
    before = {e.get("checkpoint"): e.get("eval") for e in earlier.get("experts", [])}
    experts_eval = []
    for path in experts:
        found = before.get(_relative(path, exp_dir))
        if (not found or found.get("weights_sha256") != _digest(path)
                or any(task not in found for task in names)):
            found = expert_summary(path, n_rays, tasks=names)
        found["checkpoint"] = _relative(path, exp_dir)
        experts_eval.append(found)
    levels = {t["task"]: t["levels"] for t in earlier.get("tasks", []) if "levels" in t}
    if "source_levels" in earlier:
        levels["source"] = earlier["source_levels"]
    for task in names:
        if task not in levels:
            levels[task] = task_levels(task, n_rays)
    write_manifest(exp_dir, profile, tasks, experts, student_init, command, experts_eval, levels)
    return execute(runs, parallel, line, on_ray)


# The shipped experiments: each is its spec file, experiment/specs/NAME.toml. numpy-dqn (quick,
# smoke): the same dueling double DQN (a parity test holds it to torch's), about twice as many
# updates/s as torch for the rays MLP on one CPU thread.
PROFILE_NAMES = ("quick", "smoke", "pixels", "paper")


def _shipped() -> dict[str, ExperimentProfile]:
    from experiment.spec import shipped

    return {name: profile_from_spec(shipped(name)) for name in PROFILE_NAMES}


PROFILES = _shipped()
