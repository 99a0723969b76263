"""The Python API: train a run, load its network as a policy, evaluate it, play it into a video.

Four functions, each the code path of a command of ``launch.py`` (or ``trl``, the installed
entry point), so that what a script gets is what the command line gets:

==================  ============================  ===============================================
function            command                       code path
==================  ============================  ===============================================
:func:`train`       ``train``                     ``experiment.runs.settings.resumed`` (the
                                                  config of the options),
                                                  ``experiment.runs.run.train`` (a learner, a
                                                  game and an evaluator as child processes, then
                                                  the final evaluation)
:func:`load_policy` (``evaluate``'s loading)      ``experiment.runs.candidates.load_network``: a
                                                  weights file or a learner state, numpy only
:func:`evaluate`    ``evaluate``                  ``experiment.runs.evaluate.evaluate`` /
                                                  ``play``
:func:`record_video` ``replay --checkpoint``      ``experiment.runs.video.rollout``,
                                                  ``game.video``
==================  ============================  ===============================================

A one-minute example (2 cores; a numpy learner, no torch)::

    from experiment import api
    run = api.train(backend="numpy-dqn", frames=15_000, run_dir="runs/hello")
    policy = api.load_policy(run.best_checkpoint or run.final_checkpoint)
    print(api.evaluate(policy, task="source", episodes=100)["success_rate"])
    api.record_video(policy, "hello.mp4", task="source", seed=0)

Errors are the command line's, as exceptions: ``experiment.runs.run.RunFailed`` when a child
process of a run fails, ``protocol.checkpoint.CheckpointError`` for a missing or unfitting network,
ValueError naming the field for a config value a config refuses,
``experiment.runs.settings.OptionConflict`` for options that cannot go together.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from experiment.runs.evaluate import EVAL_SEED, obs_mode_of
from protocol.models import ArchSpec

PathLike = str | Path


# ------------------------------------------------------------------------------- train
@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` leaves: the run directory and ``train``'s summary (the learner's
    ``learner_summary.json`` plus ``"eval"``, the final weights' greedy evaluation, and
    ``"eval_best"``, the best evaluation point's on the same layouts, where there is one)."""

    run_dir: Path
    summary: dict[str, Any] = field(repr=False)

    @property
    def final_checkpoint(self) -> Path:
        """The final weights, ``RUN_DIR/checkpoints/final.safetensors``."""
        return self.run_dir / self.summary["final_checkpoint"]

    @property
    def best_checkpoint(self) -> Path | None:
        """The best evaluation point's weights (the evaluator's), or None for a run without an
        evaluator (``eval.period`` 0)."""
        from protocol.checkpoint import BEST

        return self.run_dir / BEST if (self.run_dir / BEST).is_file() else None

    def headline(self) -> list[str]:
        """The lines ``launch.py train`` ends with: times, the curve, final against best."""
        from experiment.analysis.headline import train_headline

        return train_headline(self.summary, self.run_dir)


def train(*, profile: str = "quick", task: str | None = None, obs: str | None = None,
          seed: int | None = None, frames: int | None = None, games: int | None = None,
          backend: str | None = None, run_dir: PathLike | None = None,
          settings: Mapping[str, Any] | None = None, config: PathLike | None = None,
          resume: PathLike | None = None, device: str | None = None,
          progress: bool = False) -> TrainResult:
    """Train one network, as ``launch.py train`` does with the same options, and return its run
    directory and summary. ``settings`` are ``--set`` fields, ``{"eval.period": 500}``;
    ``config`` a resolved config.json (then no other config option); ``resume`` a run directory
    to go on from (its own config; no config options, no ``run_dir``). ``progress``: the live
    progress line on stderr (off by default: a script's output stays its own).

    Example (about 10 s on 2 cores)::

        >>> run = train(backend="numpy-dqn", frames=1_500, settings={"eval.period": 500})
        >>> run.summary["frames"], run.final_checkpoint.is_file()
        (1500, True)
    """
    from experiment.runs.run import train as run_train
    from experiment.runs.settings import ConfigChoice, ProcessSettings, resumed
    from learner.backends import BACKENDS
    from learner.config import DEFAULT_DEVICE

    if backend is not None and backend not in BACKENDS:  # the command line's check_backend
        raise ValueError(f"unknown backend {backend!r}; known backends: "
                         f"{', '.join(sorted(BACKENDS))}")
    sets = tuple(f"{name}={json.dumps(value)}" for name, value in (settings or {}).items())
    choice = ConfigChoice(config_path=Path(config) if config else None, profile=profile,
                          task=task, obs=obs, seed=seed, frames=frames, games=games, sets=sets)
    resume_dir = Path(resume) if resume else None
    resolved, where, backend = resumed(choice, resume_dir, Path(run_dir) if run_dir else None,
                                       backend)
    process = ProcessSettings(device=device or DEFAULT_DEVICE, backend=backend, progress=progress)
    summary = run_train(resolved, where, process, resume=resume_dir is not None)
    return TrainResult(where, summary)


# ------------------------------------------------------------------------------- policy
@dataclass(frozen=True)
class Policy:
    """A saved network as a greedy policy, numpy only (``protocol.models.forward``): what the
    evaluator and ``replay --checkpoint`` play. ``source`` is the file it was loaded from."""

    arch: ArchSpec
    params: Mapping[str, np.ndarray] = field(repr=False)
    source: Path

    @property
    def obs(self) -> str:
        """The observation mode the network takes: "rays" (MLP) or "pixels" (CNN)."""
        return obs_mode_of(self.arch.name)

    @property
    def n_rays(self) -> int | None:
        """The rays of a rays network's observation (from its input size); None for pixels."""
        from game.rays import ray_dim

        return None if self.arch.is_cnn else self.arch.in_shape[0] - ray_dim(0)

    def q_values(self, observation: np.ndarray) -> np.ndarray:
        """The Q value of each action: (n_actions,) for one observation, (B, n_actions) for a
        batch of B. ValueError for an observation of another shape than the network's."""
        from protocol.models import forward

        obs = np.asarray(observation, dtype=np.uint8 if self.arch.is_cnn else np.float32)
        single = obs.shape == tuple(self.arch.in_shape)
        q = forward(self.arch, self.params, obs[None] if single else obs)
        return q[0] if single else q

    def act(self, observation: np.ndarray) -> int:
        """The greedy action of one observation (the lowest index on ties, as the game's)."""
        from game.policy import greedy

        return greedy(self.q_values(observation))


def load_policy(checkpoint: PathLike) -> Policy:
    """The network in ``checkpoint`` (a weights file, or a learner state's online network) as a
    :class:`Policy`. CheckpointError naming what the run holds instead where it is missing.

    Example, on an environment of the network's observation mode::

        >>> from game.env import CollisionAvoidanceEnv
        >>> policy = load_policy(run.final_checkpoint)
        >>> env = CollisionAvoidanceEnv("source", policy.obs)
        >>> observation, _ = env.reset(seed=0)
        >>> 0 <= policy.act(observation) < 7
        True
    """
    from experiment.runs.candidates import load_network
    from protocol.models import check_params

    arch, params, _ = load_network(Path(checkpoint))
    check_params(arch, params)
    return Policy(arch, params, Path(checkpoint))


# ------------------------------------------------------------------------------- evaluate
def evaluate(policy: Policy | PathLike, task: str = "source", episodes: int = 100,
             seed: int = EVAL_SEED, n_rays: int | None = None) -> dict[str, Any]:
    """Greedy episodes of a policy or a checkpoint on layouts drawn from ``seed``, as
    ``launch.py evaluate``: ``success_rate``, ``mean_return``, ``mean_length``, ``outcomes``
    (counts of goal, collision, timeout). ``n_rays``: the network's own unless given.

    Example::

        >>> result = evaluate(run.final_checkpoint, task="source", episodes=20, seed=1)
        >>> 0.0 <= result["success_rate"] <= 1.0, sum(result["outcomes"].values())
        (True, 20)
    """
    from experiment.runs.evaluate import check_fits, play

    if not isinstance(policy, Policy):
        policy = load_policy(policy)
    rays = n_rays if n_rays is not None else policy.n_rays
    if rays is None:
        from game.rays import DEFAULT_N_RAYS

        rays = DEFAULT_N_RAYS  # a pixels network: the game's rays are unused
    check_fits(policy.arch.in_shape, policy.obs, rays, policy.source)
    result = play(policy.arch, policy.params, task, episodes, seed, rays)
    return {"checkpoint": str(policy.source), **result}


# ------------------------------------------------------------------------------- video
def record_video(checkpoint: Policy | PathLike, path: PathLike, task: str = "source",
                 seed: int = 0, scale: float = 1.0, fps: int = 30) -> dict[str, Any]:
    """One fresh greedy episode of the network on the layout of ``seed``, written to ``path``
    (.mp4, .webm or .gif), as ``launch.py replay --checkpoint FILE --task TASK --seed SEED --out
    PATH``. Returns what the episode did: ``path``, ``steps``, ``outcome``, ``episode_return``,
    ``frames`` (video frames written).

    Example::

        >>> video = record_video(run.final_checkpoint, "greedy.gif", task="source", seed=0)
        >>> video["outcome"] in ("goal", "collision", "timeout"), video["path"].is_file()
        (True, True)
    """
    from experiment.runs.video import _short, rollout  # _short: the panel's width for the name
    from game.recording import resimulate
    from game.video import VIDEO_SUFFIXES, render_frames, write_video

    source = checkpoint.source if isinstance(checkpoint, Policy) else Path(checkpoint)
    out = Path(path)
    if out.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"record_video: {out}: use a .mp4, .webm or .gif file")
    rays = checkpoint.n_rays if isinstance(checkpoint, Policy) else None
    recording = rollout(source, task, seed, **({"n_rays": rays} if rays else {}))
    frames = write_video(render_frames(resimulate(recording), scale=scale, fps=fps,
                                       title=f"greedy, seed {seed}", source=_short(source.name)),
                         out, fps=fps)
    return {"path": out, "steps": recording.steps, "outcome": recording.outcome,
            "episode_return": recording.episode_return, "frames": frames}
