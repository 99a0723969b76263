"""The experiment's design: its configurations, profiles, target runs and their configs.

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

"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from experiment.design import paper
from experiment.design.config import (
    RunConfig, config_hash, paper_profile, pixels_profile, quick_profile, with_overrides,
)
from experiment.design.spec import SCHEDULED, TWIN_SUFFIX
from game.policy import EpsilonSchedule, TransferSchedule
from learner.backends import DEFAULT_BACKEND

DONE = "DONE"  # marker file of a complete run directory, written last by ``train``


@dataclass(frozen=True)
class Configuration:
    """One configuration of a target task: what an experiment runs (from :func:`configurations`)
    and experiment.json records (read back by ``experiment/analysis/load.py``)."""

    name: str  # directory name under runs/<task>/
    label: str  # legend label
    # "bootstrap", "copy_expert", "transfer" or "copy_matched" (copy expert with ε-greedy's
    # random-action rate matched to ε_T-greedy's ε(1 − p(t)) under the transfer fields below)
    kind: str
    transfer_period: int | None = None  # [frames] as run (the paper's period × frame_scale)
    paper_transfer_period: int | None = None  # [frames] the paper's period it stands for
    transfer_belief: float | None = None  # β0
    top_k: int | None = None  # the transfer action is one of the expert's top k
    # A frozen twin: the configuration named here, with the student never updated (the same
    # schedule, seeds and layouts), so that learning = that configuration − this one.
    twin_of: str = ""
    # Run-config fields this configuration sets beside its kind's (a spec's ``set`` table, e.g.
    # the replay ablation's ``learner.replay_capacity``), as sorted (dotted path, value) pairs.
    overrides: tuple[tuple[str, object], ...] = ()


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
    # Its configurations, periods in paper frames (empty: the paper's, from
    # experiment/design/paper.py)
    configs: tuple[Configuration, ...] = ()
    student_start: str = "expert"  # where ε_T-greedy's student starts: "expert" or "random"
    main_task: str = "target"
    # Each configuration's frozen twin runs beside it (issue 26): ``NAME_frozen``, the same
    # schedule, seeds and layouts with the student never updated.
    twins: bool = False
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
    """The experiment a spec file describes (``experiment/design/spec.py``); SpecError names what is
    wrong with it."""
    from experiment.design.spec import SpecError, read_spec

    data = read_spec(path)
    if data["base"] not in BASES:
        raise SpecError(f"spec {path}: base must be one of {sorted(BASES)}, got "
                        f"{data['base']!r}")
    configs = tuple(Configuration(c["name"], c["label"], c["kind"], None,
                                  c.get("transfer_period"), c.get("transfer_belief"),
                                  c.get("top_k"), overrides=tuple(sorted(c.get("set", {}).items())))
                    for c in data["configurations"])
    for c in configs:  # a field that does not exist, or a value it refuses, is the spec's error
        try:
            with_overrides(BASES[data["base"]](), **dict(c.overrides))
        except (ValueError, TypeError) as exc:
            raise SpecError(f"spec {path}: configuration {c.name}'s set: {exc}") from None
    main, *others = data["tasks"]
    twins = bool(data.get("twins", False))
    # A task's configurations bring their twins with them.
    names = tuple(c.name for c in configs)
    with_twins = (lambda listed: tuple(n for name in listed for n in (name, twin_name(name)))) \
        if twins else tuple
    sensitivity = tuple(TargetTask(t["task"], t["role"], t.get("seeds", data["seeds"]),
                                   with_twins(t.get("configurations", names))) for t in others)
    try:
        return ExperimentProfile(
            data["name"], float(data["frame_scale"]), data["seeds"], BASES[data["base"]](),
            data["backend"], experts=data["experts"], sensitivity=sensitivity,
            eval_points=data["eval_points"], configs=configs,
            student_start=data["student_start"], main_task=main["task"], twins=twins,
            spec=str(path),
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
             if c.kind in SCHEDULED else c for c in found]
    if profile.twins:
        found = [t for c in found
                 for t in (c, replace(c, name=twin_name(c.name), label=f"{c.label}, frozen",
                                      twin_of=c.name))]
    return [c for c in found if names is None or c.name in names]


def twin_name(name: str) -> str:
    """The frozen twin of configuration ``name``."""
    return name + TWIN_SUFFIX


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
    transfer, matched, init = TransferSchedule(), TransferSchedule(), ""
    if configuration.kind in SCHEDULED:
        schedule = TransferSchedule(
            paper.TRANSFER_BELIEF if configuration.transfer_belief is None
            else configuration.transfer_belief, int(configuration.transfer_period or 0),
            paper.TOP_K if configuration.top_k is None else configuration.top_k)
        if configuration.kind == "transfer":
            transfer = schedule
            init = str(expert) if student_init == "expert" else ""
        else:  # copy_matched: copy expert, exploring as ε_T-greedy under ``schedule`` does
            matched, init = schedule, str(expert)
    elif configuration.kind == "copy_expert":
        init = str(expert)
    acting = replace(base.acting, epsilon=epsilon, transfer=transfer, explore_matched=matched,
                     expert=str(expert) if configuration.kind == "transfer" else "")
    frames = budget(profile)
    period = max(1, frames // profile.eval_points) if base.eval.period else 0
    overrides = {"env.task": task, "seed": seed, "total_frames": frames, "eval.period": period,
                 "acting": acting, "learner.init_from": init}
    overrides.update(configuration.overrides)
    if configuration.twin_of:  # frozen: the first update would come after the last frame
        overrides["learner.learning_starts"] = frames * base.learner.games + 1
    return with_overrides(base, **overrides)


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
    for target in tasks:  # seed by seed: a run stopped early leaves every arm with its seeds
        for seed in range(target.seeds):
            for configuration in configurations(profile, target.configurations):
                run_dir = exp_dir / "runs" / target.task / configuration.name / f"seed_{seed}"
                expert = experts[expert_index(seed, len(experts))]
                config = target_config(profile, configuration, seed, expert, student_init,
                                       target.task)
                runs.append(Run(f"{target.task}/{configuration.name}/seed_{seed}", config,
                                run_dir, profile.backend))
    return runs

def _shipped() -> dict[str, ExperimentProfile]:
    from experiment.design.spec import PROFILE_NAMES, shipped

    return {name: profile_from_spec(shipped(name)) for name in PROFILE_NAMES}


PROFILES = _shipped()
