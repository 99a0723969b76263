"""The paper's experiment: source-task experts, then target tasks under six configurations.

The design (configurations, experts and tasks, profiles) is ``experiment/design/plan.py``'s; running
the runs is ``experiment/runs/execute.py``'s; the levels and the experts' own figures are
``experiment/runs/levels.py``'s. This module puts them together.

Layout of the experiment directory
    ``experiment.json`` (profile, scale, the command, experts, tasks with their seeds and
    configurations, each task's levels, the machine and kernels of the process that wrote it;
    paths relative to the directory), ``experts/expert_<k>/``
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
from dataclasses import replace
from pathlib import Path

from experiment.design import paper
from experiment.design.config import save_config, with_overrides
from experiment.design.plan import (
    PROFILES, ExperimentProfile, Run, TargetTask, budget, configurations, plan,
)
from experiment.runs.execute import ExperimentRefused, OnRay, check_safe, execute
from experiment.design.spec import SCHEDULED
from experiment.runs.tally import Overall
from experiment.runs.levels import expert_digest, expert_summary, task_levels
from learner.config import DEFAULT_DEVICE
from protocol.checkpoint import CheckpointError
from protocol.progress import ProgressLine
from protocol.provenance import describe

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
                if c.kind in SCHEDULED else {}),
             **({"twin_of": c.twin_of} if c.twin_of else {}),
             **({"set": dict(c.overrides)} if c.overrides else {})}
            for c in configurations(profile)],
        "tasks": [{"task": t.task, "role": t.role, "seeds": list(range(t.seeds)),
                   "configurations": list(t.configurations),
                   **({"levels": levels[t.task]} if levels and t.task in levels else {})}
                  for t in tasks],
    }
    if levels and "source" in levels:
        manifest["source_levels"] = levels["source"]
    # This process's (it evaluates the experts); each run's learner records its own machine.json.
    manifest["machine"] = describe()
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
        from experiment.runs.evaluate import check_fits, obs_mode_of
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
    try:
        earlier = json.loads(manifest.read_text()) if manifest.is_file() else {}
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        earlier = exc
    if not isinstance(earlier, dict):
        raise ExperimentRefused(f"{manifest} is not this experiment's manifest (a JSON object): "
                                f"{str(earlier)[:200] or type(earlier).__name__}; move it away; "
                                "nothing was written")
    # A command that will be refused writes nothing: the manifest names the command that made
    # the runs, which a refused one did not.
    check_safe(own + runs)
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
    # One count and one ETA over both phases (experiment/runs/tally.py).
    overall = Overall([("experts", own), ("target runs", runs)] if own else [("runs", runs)])
    if own:
        failed = execute(own, parallel, line, on_ray, overall)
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
        if (not found or found.get("weights_sha256") != expert_digest(path)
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
    return execute(runs, parallel, line, on_ray, overall)
