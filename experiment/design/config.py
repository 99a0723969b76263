"""A run's full configuration, its profiles, its JSON form and its hash.

A :class:`RunConfig` gathers the per-concern dataclasses (environment, acting, learner) with the
seed and the frame budget. Both processes of a run are started from the same config; the game
announces ``config_hash(config)`` in its Hello and the learner refuses a different one, so a split
run cannot silently mix two configurations. Process-local settings (endpoints, device, run
directory, progress display; ``experiment.runs.settings.ProcessSettings``) are not part of the
config: they do not change the results (except ``--device``, whose floating-point results may differ
between CPU and GPU). What the command line's options resolve to is ``experiment/runs/settings.py``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

from experiment.design import paper
from game.config import ActingConfig, EnvConfig
from game.policy import EpsilonSchedule
from learner.config import DQNConfig, LearnerConfig


@dataclass(frozen=True)
class EvalConfig:
    """The evaluator of a run (``experiment/runs/evaluator.py``) and the evaluation after
    training."""

    period: int = 0  # [frames] an evaluation point every this many frames, all games (0: none)
    episodes: int = 50  # [episodes] greedy episodes per evaluation point
    # Seed of the evaluation layouts: the same at every point and for every run of a task, and no
    # training seed (those are small ints, or 32-bit SeedSequence draws for games 1, 2, ...).
    layout_seed: int = 2_000_000_011
    final_episodes: int = 100  # [episodes] greedy episodes of the final weights after training

    def __post_init__(self) -> None:
        for name in ("period", "final_episodes", "layout_seed"):
            value = getattr(self, name)
            if type(value) is not int or value < 0:
                raise ValueError(f"EvalConfig.{name} must be an int >= 0, got {value!r}")
        if type(self.episodes) is not int or self.episodes < 1:
            raise ValueError(f"EvalConfig.episodes must be an int >= 1, got {self.episodes!r}")


@dataclass(frozen=True)
class RunConfig:
    """Everything that decides what a training run computes."""

    env: EnvConfig = field(default_factory=EnvConfig)
    acting: ActingConfig = field(default_factory=ActingConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    seed: int = 0  # seeds layouts, actions, network initialisation and replay sampling
    total_frames: int = 50_000  # [frames] training budget
    eval: EvalConfig = field(default_factory=EvalConfig)  # evaluation points and after training

    def __post_init__(self) -> None:
        if type(self.seed) is not int or not 0 <= self.seed < 2**63:
            # The Hello carries it as a msgpack int; 2**63 and above would not get there.
            raise ValueError(f"RunConfig.seed must be an int in [0, 2**63), got {self.seed!r}")
        if type(self.total_frames) is not int or self.total_frames < 1:
            raise ValueError(f"RunConfig.total_frames must be an int >= 1, got {self.total_frames!r}")
        frame = 84 * 84 if self.env.obs == "pixels" else 4 * (self.env.n_rays + 3)
        largest = 2 * self.acting.send_batch * (frame + 32) + 4096  # frames, first frames, fields
        if self.learner.max_message_bytes < largest:
            raise ValueError(f"RunConfig: learner.max_message_bytes ({self.learner.max_message_bytes:,})"
                             f" is below the game's largest message (~{largest:,} bytes with "
                             f"acting.send_batch {self.acting.send_batch}): raise it")
        if self.learner.credit_window < self.acting.send_batch:
            # A message larger than the credit window could never be sent: the game would stall.
            raise ValueError(f"RunConfig: learner.credit_window ({self.learner.credit_window}) "
                             f"must be >= acting.send_batch ({self.acting.send_batch})")


def quick_profile() -> RunConfig:
    """Rays, a budget that trains the source task in minutes on a CPU: 60,000 frames, ε annealed
    over the first 30,000, one update every 2 frames (16 samples per stored transition).

    Its DQN differs from the paper profile's where the evaluation curves said so (issue 11; the
    README gives the curves): advantage learning (alpha 0.9) against the tiny action gaps of a
    per-frame unicycle, a Polyak-averaged target (tau 0.005 every update) instead of a hard sync
    every 1,000 updates, and the games act with that averaged network. Adam 0.001, batch 32,
    replay 50,000, γ 0.99 and ε → 0.1 are the paper's, as in the paper profile. The second round
    (issue 24, README "Learning that holds") added 3-step returns: with them the runs held what
    they learned, where the levers beside them (a longer ε, larger batches, prioritised replay,
    a Munchausen target, acting with snapshot ensembles) did not."""
    dqn = DQNConfig(al_alpha=0.9, target_update_period=1, target_tau=0.005, policy_net="target",
                    n_step=3)
    return RunConfig(acting=ActingConfig(epsilon=EpsilonSchedule(paper.EPSILON_START,
                                                                 paper.EPSILON_FINAL, 30_000)),
                     learner=LearnerConfig(dqn=dqn, train_period=2), total_frames=60_000,
                     eval=EvalConfig(period=2_500, episodes=50))


def paper_profile() -> RunConfig:
    """The paper's table: pixels with the paper's network (``mnih2013_dueling_cnn``) and its
    squared TD error, replay 50,000, batch 32, γ 0.99, Adam 0.001, ε 1 → 0.1 over 1M frames. Its
    budget is for a GPU: the paper trains 50,000 episodes (about 4.3M frames)."""
    return RunConfig(env=EnvConfig(obs="pixels"),
                     acting=ActingConfig(epsilon=EpsilonSchedule(paper.EPSILON_START,
                                                                 paper.EPSILON_FINAL,
                                                                 paper.ANNEAL),
                                         weight_period=1_000, weight_lag=1_000, send_batch=50),
                     # A pixel state holds the 354 MB replay (1.6 s to write here): one every
                     # 25,000 frames; the game holds up to two periods of transitions that the
                     # oldest kept state lacks (50,000 x 7.2 kB, about 360 MB).
                     learner=LearnerConfig(dqn=DQNConfig(loss="squared",
                                                         network="mnih2013_dueling_cnn"),
                                           learning_starts=10_000, train_period=4,
                                           credit_window=4_000, state_period=25_000),
                     total_frames=paper.BUDGET, eval=EvalConfig(period=50_000, episodes=50))


def pixels_profile() -> RunConfig:
    """The quick profile's DQN on pixels with the paper's network (``mnih2013_dueling_cnn``), for
    the source-task expert of the pixel experiment: 60,000 frames, ε annealed over 100,000 (so
    it ends at 0.46) and an evaluation point every 2,500 frames (the best one is the expert).

    Two pixel runs decided the ε schedule, one seed each (README, "Pixels"): with ε over 100,000
    frames greedy success was 82% at 40,000 frames and 98% at 50,000; with ε over 30,000 (the
    quick profile's), at most 22% by 50,000. One update every 4 frames (Nature DQN's period: an
    update costs ~15x a rays one), the paper's replay of 50,000 frames, the first update at 5,000
    frames, acting weights refreshed every 1,000 frames, and a state every 20,000 frames (a pixel
    state holds the ~354 MB replay). The target runs take the quick profile's schedules
    (``experiment/design/plan.py``)."""
    quick = quick_profile()
    # One-step returns, as the pixel runs were measured with (3-step returns, the quick profile's
    # since the second round, were measured on rays only).
    dqn = replace(quick.learner.dqn, n_step=1)
    return replace(
        quick, env=EnvConfig(obs="pixels"),
        acting=replace(quick.acting, epsilon=EpsilonSchedule(paper.EPSILON_START,
                                                             paper.EPSILON_FINAL, 100_000),
                       weight_period=1_000, weight_lag=1_000),
        learner=replace(quick.learner, dqn=dqn, train_period=4, learning_starts=5_000,
                        credit_window=4_000, state_period=20_000))


PROFILES = {"quick": quick_profile, "pixels": pixels_profile, "paper": paper_profile}


# ------------------------------------------------------------------------------- JSON and hash
def to_dict(config: Any) -> Any:
    """A JSON-ready dict of a (nested) config dataclass; tuples become lists."""
    if is_dataclass(config):
        return {f.name: to_dict(getattr(config, f.name)) for f in fields(config)}
    if isinstance(config, tuple):
        return [to_dict(v) for v in config]
    return config


def from_dict(cls: type, data: Any, where: str = "") -> Any:
    """Rebuild ``cls`` from ``to_dict``'s output; unknown or mistyped keys are errors naming them."""
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(names)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if is_dataclass(hint):
            kwargs[name] = from_dict(hint, value, f"{where}.{name}")
        elif typing.get_origin(hint) is tuple:
            if not isinstance(value, list):
                raise ValueError(f"{where}.{name}: expected a list, got {value!r}")
            kwargs[name] = tuple(value)
        elif hint is float and isinstance(value, int) and not isinstance(value, bool):
            kwargs[name] = float(value)
        else:
            base = typing.get_origin(hint) or hint
            if isinstance(base, type) and base is not types.NoneType and not isinstance(value, base):
                raise ValueError(f"{where}.{name}: expected {base.__name__}, got {value!r}")
            kwargs[name] = value
    return cls(**kwargs)


def _hashed(config: Any) -> Any:
    """``to_dict`` without the fields marked ``later`` that hold their default: a field added
    after runs were kept leaves those runs' hashes as they were."""
    if is_dataclass(config):
        return {f.name: _hashed(getattr(config, f.name)) for f in fields(config)
                if not (f.metadata.get("later") and getattr(config, f.name) == f.default)}
    return to_dict(config)


def config_hash(config: RunConfig) -> str:
    """A short, stable hash of the config (sorted-key JSON, SHA-256, 16 hex digits)."""
    text = json.dumps(_hashed(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_config(config: RunConfig, path: Path) -> None:
    """Write ``config`` to ``path`` atomically (a temporary file beside it, renamed over it): the
    learner rewrites its run's config.json while the evaluator and the games may be reading it,
    and a reader must see the old file or the new one, never a half-written one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {"config_hash": config_hash(config), "config": to_dict(config)}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)  # mkstemp's 0600 would hide the config from a group's readers
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(json.dumps(body, indent=2) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_config(path: Path) -> RunConfig:
    """The RunConfig in ``path`` (as written by :func:`save_config`), its hash checked."""
    path = Path(path)
    try:
        body = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"config file {path} does not exist") from None
    except IsADirectoryError:
        raise ValueError(f"config file {path} is a directory") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"config file {path} is not valid JSON: {exc}") from None
    except RecursionError:  # a run writes four levels; thousands are an attack or an accident
        raise ValueError(f"config file {path} is nested too deeply to be a run's config") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"config file {path} is not UTF-8 text: {exc.reason}") from None
    if not isinstance(body, dict):
        raise ValueError(f"config file {path} holds a JSON {type(body).__name__}, not the object "
                         f"{{\"config_hash\": ..., \"config\": {{...}}}} that a run writes")
    config = from_dict(RunConfig, body.get("config"), "RunConfig")
    if body.get("config_hash") not in (None, config_hash(config)):
        raise ValueError(f"config file {path}: its config_hash {body['config_hash']} does not match "
                         f"its contents ({config_hash(config)}); was it edited by hand? To use "
                         f"the edited config, delete its \"config_hash\" line (the hash is then "
                         f"computed from the contents); a run that already has states must go on "
                         f"with the config it started with")
    return config


def apply_settings(config: RunConfig, settings: tuple[str, ...] | list[str]) -> RunConfig:
    """``config`` with ``--set SECTION.FIELD=VALUE`` settings applied, in order, type-checked
    against the dataclasses. VALUE is read as JSON when it parses (``0.5``, ``true``,
    ``[64, 64]``, ``"text"``), else taken as a string (``target``). ValueError naming the field
    for an unknown field, a section set as a value, or a value of the wrong type or range."""
    data = to_dict(config)
    for setting in settings:
        path, sep, text = setting.partition("=")
        if not sep or not path:
            raise ValueError(f"--set {setting!r}: expected SECTION.FIELD=VALUE, e.g. "
                             f"learner.dqn.lr=0.0005")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        node, parts = data, path.split(".")
        for depth, part in enumerate(parts):
            where = ".".join(parts[:depth]) or "the config"
            if not isinstance(node, dict) or part not in node:
                known = sorted(node) if isinstance(node, dict) else []
                raise ValueError(f"--set {path}: {where} has no field {part!r}; known: {known}")
            if depth < len(parts) - 1:
                node = node[part]
        if isinstance(node[parts[-1]], dict):
            raise ValueError(f"--set {path}: {path} is a section; set one of its fields: "
                             f"{sorted(node[parts[-1]])}")
        node[parts[-1]] = value
    try:
        return from_dict(RunConfig, data, "RunConfig")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--set: {exc}") from None


def config_diff(a: RunConfig, b: RunConfig) -> list[str]:
    """The fields in which two configs differ, as ``path: value_a -> value_b`` lines (what makes
    two config hashes differ)."""
    lines: list[str] = []

    def walk(x: Any, y: Any, path: str) -> None:
        if isinstance(x, dict) and isinstance(y, dict):
            for key in sorted(set(x) | set(y)):
                walk(x.get(key), y.get(key), f"{path}.{key}" if path else key)
        elif x != y:
            lines.append(f"{path}: {json.dumps(x)} -> {json.dumps(y)}")

    walk(to_dict(a), to_dict(b), "")
    return lines


def with_overrides(config: RunConfig, **changes: Any) -> RunConfig:
    """``config`` with dotted-path fields replaced, e.g. ``{"env.obs": "pixels"}``."""
    for path, value in changes.items():
        config = _replace_path(config, path.split("."), value)
    return config


def _replace_path(obj: Any, parts: list[str], value: Any) -> Any:
    name = parts[0]
    if not dataclasses.is_dataclass(obj) or name not in {f.name for f in fields(obj)}:
        raise ValueError(f"unknown config field {name!r} in {type(obj).__name__}")
    if len(parts) == 1:
        return replace(obj, **{name: value})
    return replace(obj, **{name: _replace_path(getattr(obj, name), parts[1:], value)})
