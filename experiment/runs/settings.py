"""What a command line decides besides the computation: which config, which run directory, and
how the run's processes run.

Two things, both pure (no click, no sockets), so that they can be checked table by table:

* **Config resolution.** A :class:`ConfigChoice` is what the config options of ``launch.py
  train``, ``learner`` and ``game`` said (``--config``, ``--profile``, ``--task``, ``--obs``,
  ``--seed``, ``--frames``, ``--games``, ``--async``, ``--set``). :func:`resolve_config` turns it
  into a :class:`RunConfig`: a config file as written, or a profile with the options applied, then
  the ``--set`` fields. :func:`resumed` does the same for ``--resume RUN_DIR``, where the run's
  own config.json is the config and the backend is the saved state's. A choice that contradicts
  itself (a file and options, a resume and options) raises :class:`OptionConflict`; a value a
  config refuses raises ValueError naming the field. The command line turns the first into a
  usage error and the second into a bad-parameter error.
* **Process settings.** A :class:`ProcessSettings` holds the options that do not change what a run
  computes and are not in its config or hash (``experiment/design/config.py``): the endpoint, the
  device, the backend, threads, the progress line, the recording of episodes, the CURVE keys.
  ``train`` passes its settings on to its children as command-line options
  (:meth:`ProcessSettings.learner_args`), which the children parse back into settings.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from experiment.design.config import (
    PROFILES, RunConfig, apply_settings, load_config, with_overrides,
)
from learner.backends import DEFAULT_BACKEND
from learner.config import DEFAULT_DEVICE

if TYPE_CHECKING:  # a type only: the security module loads zmq
    from protocol.security import Security


class OptionConflict(Exception):
    """Options that cannot be given together; the message says which to drop."""


@dataclass(frozen=True)
class ConfigChoice:
    """The config options of one command line; None (or empty): not given."""

    config_path: Path | None = None  # a resolved config.json; then no other option but --set
    profile: str = "quick"  # a name of experiment.design.config.PROFILES
    task: str | None = None  # env.task
    obs: str | None = None  # env.obs
    seed: int | None = None  # seed
    frames: int | None = None  # [frames] total_frames
    games: int | None = None  # learner.games
    async_mode: bool | None = None  # acting.mode "async" when true
    sets: tuple[str, ...] = ()  # SECTION.FIELD=VALUE, applied last, in order

    def overrides(self) -> dict[str, Any]:
        """The given options as dotted config fields."""
        changes = {"env.task": self.task, "env.obs": self.obs, "seed": self.seed,
                   "total_frames": self.frames, "learner.games": self.games,
                   "acting.mode": "async" if self.async_mode else None}
        return {k: v for k, v in changes.items() if v is not None}


def resolve_config(choice: ConfigChoice) -> RunConfig:
    """The config that ``choice`` names. OptionConflict for a file given with options; ValueError
    for a file that cannot be read or a value that a config refuses."""
    from experiment.runs.limits import check_memory

    overrides = choice.overrides()
    if choice.config_path is not None:
        if overrides:
            raise OptionConflict(f"--config cannot be combined with {sorted(overrides)}; use --set")
        config = apply_settings(load_config(choice.config_path), choice.sets)
    else:
        config = apply_settings(with_overrides(PROFILES[choice.profile](), **overrides),
                                choice.sets)
    check_memory(config)  # before anything is allocated, written or forked
    return config


def default_run_dir(config: RunConfig) -> Path:
    """runs/TASK-OBS-sSEED-TIME, the run directory of a run that was given none."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{config.env.task}-{config.env.obs}-s{config.seed}-{stamp}"


def resumed(choice: ConfigChoice, resume_dir: Path | None, run_dir: Path | None,
            backend: str | None) -> tuple[RunConfig, Path, str]:
    """(config, run directory, backend) of a command: without ``resume_dir``, the chosen config,
    ``run_dir`` or the default one, ``backend`` or the default one; with it, the run's own
    config.json, that directory, and ``backend`` or the one its newest state was trained with.
    OptionConflict when a resume is given config options or a run directory."""
    if resume_dir is None:
        config = resolve_config(choice)
        return config, run_dir or default_run_dir(config), backend or DEFAULT_BACKEND
    # Truthiness, as the options arrive from the command line: --seed 0 reads as not given.
    given = [name for name, v in (("--config", choice.config_path), ("--task", choice.task),
                                  ("--obs", choice.obs), ("--seed", choice.seed),
                                  ("--frames", choice.frames), ("--games", choice.games),
                                  ("--async", choice.async_mode), ("--run-dir", run_dir),
                                  ("--set", choice.sets)) if v]
    if given:
        raise OptionConflict(f"--resume takes the run's own config; drop {', '.join(given)}")
    from learner.state import peek  # reads a state's JSON only (safetensors, no framework)

    config = resolve_config(ConfigChoice(config_path=resume_dir / "config.json"))
    return config, resume_dir, backend or peek(resume_dir).get("backend") or DEFAULT_BACKEND


@dataclass(frozen=True)
class ProcessSettings:
    """How a run's processes run; none of it is in the config or changes what a run computes
    (``device`` aside: CPU and GPU floating point may differ)."""

    endpoint: str | None = None  # the learner's ZeroMQ endpoint (train: None picks a free port)
    device: str = DEFAULT_DEVICE  # where the learner trains: auto, cpu or cuda
    backend: str = DEFAULT_BACKEND  # the learner backend (learner.backends.BACKENDS)
    threads: int = 1  # torch threads of the learner (1 where game and learner share 2 cores)
    progress: bool = True  # a live progress line on stderr
    record_dir: Path | None = None  # a game records episodes into this run directory
    record_every: int = 100  # [episodes] every N-th training episode is recorded
    security: Security | None = None  # CURVE keys of this process (None: plain, loopback only)
    # A learner makes the run's own CURVE keys in RUN_DIR/keys and admits only games holding
    # them (a hand-started learner's default; security is then ignored).
    own_keys: bool = False

    def __post_init__(self) -> None:
        if type(self.threads) is not int or self.threads < 1:
            raise ValueError(f"ProcessSettings.threads must be an int >= 1, got {self.threads!r}")
        if type(self.record_every) is not int or self.record_every < 1:
            raise ValueError(f"ProcessSettings.record_every must be an int >= 1, got "
                             f"{self.record_every!r}")

    @classmethod
    def of(cls, settings: ProcessSettings | None = None, **options: Any) -> ProcessSettings:
        """``settings`` (or the defaults) with the named fields replaced; TypeError naming an
        option that is not a field (the keyword arguments of ``experiment.runs.run``'s entry
        points)."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise TypeError(f"unknown process setting(s) {unknown}; known: {sorted(names)}")
        return replace(settings or cls(), **options)

    def learner_args(self) -> list[str]:
        """The ``launch.py learner`` options that give a child learner these settings."""
        return ["--endpoint", str(self.endpoint), "--device", self.device, "--backend",
                self.backend, "--progress" if self.progress else "--no-progress"]
