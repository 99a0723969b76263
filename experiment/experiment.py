"""The paper's experiment: a source-task expert, then the target task under six configurations.

Configurations (section 5 of the paper)
    * ``bootstrap``: the student starts from random weights and follows ε-greedy;
    * ``copy_expert``: the student starts from the expert's weights and follows ε-greedy from ε = 1;
    * ``transfer_150k`` .. ``transfer_1m``: ε_T-greedy with β0 = 0.9 and T_tran of 150k, 300k, 700k
      and 1M paper frames; the student starts from the expert's weights (section 3.2), or from
      random weights with ``student_init="random"`` (the JSRL-style variant that separates the two
      effects).

Profiles
    * ``paper``: the paper's table, exactly (pixels, ε 1 → 0.1 over 1M frames, about 4.3M frames
      = 50,000 episodes per run, 10 seeds). For a GPU and days of compute.
    * ``quick``: rays, and every schedule's frame count (ε annealing, T_tran, the run's budget)
      scaled by one factor, 0.015, so each T_tran keeps its ratio to the annealing period. The
      replay capacity (50,000) and learning start (1,000 frames) are kept. 5 seeds.

Layout of the experiment directory
    ``experiment.json`` (profile, scale, seeds, configurations, the random and expert levels on the
    target task), ``expert/`` (the source-task run, unless an expert was given), and
    ``runs/<configuration>/seed_<s>/``, each an ordinary run directory (config, episodes,
    checkpoints, ``DONE`` once complete). Rerunning the same command skips complete runs and
    reruns the others from their start; ``print_commands`` lists one ``launch.py train`` command
    per run for a scheduler, and ``launch.py report`` merges whatever run directories exist.
"""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from experiment.config import (
    RunConfig, config_hash, paper_profile, quick_profile, save_config, with_overrides,
)
from experiment.run import DONE, ROOT
from game.policy import EpsilonSchedule, TransferSchedule
from protocol.progress import ProgressLine

PAPER_ANNEAL = 1_000_000  # [frames]
PAPER_BUDGET = 4_300_000  # [frames] about 50,000 episodes at the paper's ~87 frames an episode
PAPER_TRANSFER_PERIODS = {"150k": 150_000, "300k": 300_000, "700k": 700_000, "1m": 1_000_000}
TRANSFER_BELIEF = 0.9


@dataclass(frozen=True)
class ExperimentProfile:
    """How big an experiment is."""

    name: str
    frame_scale: float  # every schedule's frame count is the paper's times this
    seeds: int  # target-task runs per configuration
    base: RunConfig  # the source-task (expert) run's config; target runs derive from it
    backend: str = "torch-dqn"  # the learner backend of every run


PROFILES = {
    # numpy-dqn: the same dueling double DQN (a parity test holds it to torch's), about twice as
    # many updates/s as torch for the rays MLP on one CPU thread.
    "quick": ExperimentProfile("quick", 0.015, 5, quick_profile(), "numpy-dqn"),
    "paper": ExperimentProfile("paper", 1.0, 10, paper_profile(), "torch-dqn"),
}


@dataclass(frozen=True)
class Configuration:
    name: str
    label: str
    kind: str  # "bootstrap", "copy_expert" or "transfer"
    transfer_period: int = 0  # [frames] scaled T_tran, for kind "transfer"
    paper_transfer_period: int = 0  # [frames] the paper's T_tran


def configurations(profile: ExperimentProfile) -> list[Configuration]:
    found = [Configuration("bootstrap", "bootstrap", "bootstrap"),
             Configuration("copy_expert", "copy expert", "copy_expert")]
    for tag, frames in PAPER_TRANSFER_PERIODS.items():
        found.append(Configuration(f"transfer_{tag}", f"T_tran {tag}", "transfer",
                                   max(1, round(frames * profile.frame_scale)), frames))
    return found


def target_config(profile: ExperimentProfile, configuration: Configuration, seed: int,
                  expert: Path, student_init: str = "expert") -> RunConfig:
    """The RunConfig of one target-task run."""
    base = profile.base
    scale = profile.frame_scale
    epsilon = EpsilonSchedule(1.0, 0.1, round(PAPER_ANNEAL * scale))
    transfer, init = TransferSchedule(), ""
    if configuration.kind == "transfer":
        transfer = TransferSchedule(TRANSFER_BELIEF, configuration.transfer_period, 3)
        init = str(expert) if student_init == "expert" else ""
    elif configuration.kind == "copy_expert":
        init = str(expert)
    acting = replace(base.acting, epsilon=epsilon, transfer=transfer,
                     expert=str(expert) if configuration.kind == "transfer" else "")
    return with_overrides(base, **{
        "env.task": "target", "seed": seed, "total_frames": round(PAPER_BUDGET * scale),
        "acting": acting, "learner.init_from": init})


@dataclass
class Run:
    name: str  # "configuration/seed_s"
    config: RunConfig
    run_dir: Path
    backend: str = "torch-dqn"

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


def plan(exp_dir: Path, profile: ExperimentProfile, seeds: int, expert: Path,
         student_init: str) -> list[Run]:
    """Every target-task run, with its config written into its run directory."""
    runs = []
    for configuration in configurations(profile):
        for seed in range(seeds):
            run_dir = exp_dir / "runs" / configuration.name / f"seed_{seed}"
            config = target_config(profile, configuration, seed, expert, student_init)
            runs.append(Run(f"{configuration.name}/seed_{seed}", config, run_dir,
                            profile.backend))
    return runs


# Layouts for what is reported of the expert and for the target task's levels: from a seed that
# neither training (small seeds, SeedSequence draws) nor the evaluator (EvalConfig.layout_seed,
# which chose the best checkpoint) uses, so the expert's figures are not those it was selected on.
HELD_OUT_LAYOUT_SEED = 3_000_000_019


def random_return(task: str, n_rays: int, episodes: int = 300,
                  seed: int = HELD_OUT_LAYOUT_SEED) -> float:
    """Mean return of a uniform-random policy on ``task``."""
    from game.env import CollisionAvoidanceEnv

    env = CollisionAvoidanceEnv(task, "rays", n_rays=n_rays)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    returns = []
    for episode in range(episodes):
        if episode:
            env.reset()
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(int(rng.integers(7)))
            total += reward
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def target_levels(expert_eval: dict, n_rays: int) -> dict[str, float]:  # type: ignore[type-arg]
    """The target task's levels for competence: a uniform-random policy's mean return and the
    greedy expert's (from :func:`expert_summary`), on the same held-out layouts."""
    episodes, seed = int(expert_eval["episodes"]), int(expert_eval["layout_seed"])
    target = expert_eval["target"]
    return {"random_return": random_return("target", n_rays, episodes, seed),
            "expert_return": target["mean_return"], "expert_success_rate": target["success_rate"],
            "episodes": episodes, "layout_seed": seed}


def expert_summary(expert: Path, n_rays: int, episodes: int = 300,
                   seed: int = HELD_OUT_LAYOUT_SEED) -> dict[str, object]:
    """The expert's greedy success on the source and the target task, on held-out layouts, with
    95% Wilson intervals; and, if it is a best checkpoint, the evaluation point it came from."""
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
    for task in ("source", "target"):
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


def _clear(run_dir: Path) -> None:
    """An incomplete run restarts from its beginning: its old files would mix with the new."""
    if run_dir.exists():
        keep = run_dir / "config.json"
        for entry in run_dir.iterdir():
            if entry != keep:
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()


def _start(run: Run) -> subprocess.Popen:
    _clear(run.run_dir)
    run.run_dir.mkdir(parents=True, exist_ok=True)
    save_config(run.config, run.run_dir / "config.json")
    with (run.run_dir / "train.log").open("w") as log:  # the child keeps its own descriptor
        return subprocess.Popen(run.command(), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def execute(runs: list[Run], parallel: int, progress: ProgressLine) -> list[str]:
    """Run every run not yet complete, ``parallel`` at a time; returns the names that failed."""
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
                running[run.name] = (run, _start(run), time.monotonic())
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
                        print(f"experiment: run {name} failed (exit {proc.returncode}); "
                              f"see {run.run_dir / 'train.log'}", flush=True)
            done = total - len(todo) - len(running)
            mean = float(np.mean(durations)) if durations else float("nan")
            left = (len(todo) + len(running)) * mean / parallel if durations else float("nan")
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


def write_manifest(exp_dir: Path, profile: ExperimentProfile, seeds: int, expert: Path,
                   student_init: str, levels: dict[str, float] | None,
                   expert_eval: dict[str, object] | None = None) -> None:
    manifest = {
        "profile": profile.name, "frame_scale": profile.frame_scale, "seeds": list(range(seeds)),
        "student_init": student_init, "expert": str(expert), "backend": profile.backend,
        "transfer_belief": TRANSFER_BELIEF,
        "configurations": [
            {"name": c.name, "label": c.label, "kind": c.kind,
             **({"transfer_period": c.transfer_period,
                 "paper_transfer_period": c.paper_transfer_period,
                 "transfer_belief": TRANSFER_BELIEF} if c.kind == "transfer" else {})}
            for c in configurations(profile)],
    }
    if levels:
        manifest["levels"] = levels
    if expert_eval:
        manifest["expert_eval"] = expert_eval
    (exp_dir / "experiment.json").write_text(json.dumps(manifest, indent=2) + "\n")


def expert_run(exp_dir: Path, profile: ExperimentProfile) -> Run:
    base = profile.base
    return Run("expert", base, exp_dir / "expert", profile.backend)


def run_experiment(exp_dir: Path, profile_name: str | ExperimentProfile = "quick",
                   seeds: int | None = None, backend: str | None = None,
                   parallel: int = 2, expert: Path | None = None, student_init: str = "expert",
                   print_commands: bool = False, progress: bool = True) -> list[str]:
    """Train (or reuse) the expert, then every target run not yet complete; returns failures.

    With ``print_commands`` nothing is trained: the configs are written and one command is
    printed per run not yet complete (the expert's first, when it is to be trained here)."""
    profile = PROFILES[profile_name] if isinstance(profile_name, str) else profile_name
    if backend:
        profile = replace(profile, backend=backend)
    seeds = profile.seeds if seeds is None else seeds
    # Absolute paths: the expert's path is part of every target run's config (and hash), so the
    # same directory spelled another way must not make complete runs look incomplete.
    exp_dir = Path(exp_dir).resolve()
    expert = Path(expert).resolve() if expert is not None else None
    exp_dir.mkdir(parents=True, exist_ok=True)
    line = ProgressLine(progress)
    own_expert = expert is None
    # The expert is the best source-task checkpoint by the source run's evaluator (its path is
    # fixed before the run, since every target run's config names it).
    base = profile.base
    evaluated = base.eval.period and base.total_frames * base.learner.games >= base.eval.period
    expert_path = (exp_dir / "expert" / "checkpoints" /
                   ("best.safetensors" if evaluated else "final.safetensors")) if own_expert \
        else Path(expert)
    runs = plan(exp_dir, profile, seeds, expert_path, student_init)
    manifest = exp_dir / "experiment.json"
    earlier = json.loads(manifest.read_text()) if manifest.is_file() else {}
    write_manifest(exp_dir, profile, seeds, expert_path, student_init, None)
    if print_commands:
        listed = ([expert_run(exp_dir, profile)] if own_expert else []) + runs
        for run in (run for run in listed if not run.done):
            run.run_dir.mkdir(parents=True, exist_ok=True)
            save_config(run.config, run.run_dir / "config.json")
            print(" ".join(shlex.quote(arg) for arg in run.command("python", "auto")))
        return []
    if own_expert:
        failed = execute([expert_run(exp_dir, profile)], 1, line)
        if failed:
            return failed
    if not expert_path.is_file():
        raise FileNotFoundError(f"expert checkpoint {expert_path} does not exist")
    n_rays = profile.base.env.n_rays
    expert_eval, levels = earlier.get("expert_eval"), earlier.get("levels")
    if not expert_eval or expert_eval.get("weights_sha256") != _digest(expert_path) or not levels:
        expert_eval = expert_summary(expert_path, n_rays)  # a few seconds; not again on a rerun
        levels = target_levels(expert_eval, n_rays)
    write_manifest(exp_dir, profile, seeds, expert_path, student_init, levels, expert_eval)
    return execute(runs, parallel, line)
