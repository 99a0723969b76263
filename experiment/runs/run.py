"""Starting a run's processes: the learner, the game, and ``train``, which runs both as children.

``train`` writes the resolved config into the run directory, starts ``launch.py learner`` and
``launch.py game`` as child processes on a free loopback port, and ``launch.py evaluator`` (when
``config.eval.period`` > 0; ``experiment/runs/evaluator.py``), and waits. If a child fails, the
others are stopped and the failure is reported plainly; Ctrl-C stops them all. Children watch their
parent and exit if it disappears, so no orphan outlives a killed ``train``. After training, the
final network is evaluated greedily, and the best point's network (the evaluator's) on the same
layouts, into ``eval.json`` (:func:`final_evaluation`). While only the evaluator is left, the
progress line says so (``experiment/runs/waiting.py``).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from experiment.design.config import RunConfig, config_hash, save_config
from experiment.design.plan import DONE
from experiment.runs.keys import KEYS_DIR, own_keys, run_keys  # noqa: F401 (run_keys: benchmarks)
from experiment.runs.settings import ProcessSettings
from learner.backends import DEFAULT_BACKEND
from learner.config import DEFAULT_DEVICE
from protocol.checkpoint import CheckpointError, clear_evaluation
from protocol.progress import ProgressLine
from protocol.provenance import record

ROOT = Path(__file__).resolve().parents[2]  # the repository (this is experiment/runs/run.py)
PARENT_ENV = "TRL_PARENT_PID"


class RunFailed(RuntimeError):
    """A child process of a run failed; the message says which and how."""


def watch_parent() -> None:
    """If started by ``train``, exit as soon as that parent process is gone (no orphans)."""
    parent = os.environ.get(PARENT_ENV)
    if not parent:
        return

    def watch() -> None:
        while True:
            if os.getppid() != int(parent):
                os._exit(3)
            time.sleep(0.5)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


# ------------------------------------------------------------------------------- the processes
def build_backend(config: RunConfig, arch, backend: str = DEFAULT_BACKEND,  # type: ignore[no-untyped-def]
                  device: str = DEFAULT_DEVICE):
    """The run's backend, its network initialised from the seed or from ``learner.init_from``."""
    from learner.backends import make_backend

    model = make_backend(backend, arch, config.learner.dqn, seed=config.seed, device=device)
    if config.learner.init_from:  # copy expert / ε_T-greedy: the student starts as the expert
        from protocol.checkpoint import load_weights

        init_arch, params, _ = load_weights(Path(config.learner.init_from))
        if init_arch != arch:
            raise CheckpointError(f"{config.learner.init_from} holds a {init_arch}, but this run "
                                  f"trains a {arch}")
        model.load_params(params)
    return model


def run_learner(config: RunConfig, run_dir: Path, settings: ProcessSettings | None = None, *,
                resume: bool = False, listening: Callable[[str], None] | None = None,
                **options: Any) -> dict:
    """The learner process: bind ``settings.endpoint`` and serve the games until they say Bye;
    returns the learner's summary. ``options`` replace fields of ``settings``
    (:meth:`ProcessSettings.of`). ``resume``: go on from the newest state in ``run_dir``
    (``learner/state.py``). ``listening`` is called with the endpoint once it is bound; the run's
    config.json is written only then, so a busy port or a refused run directory leaves nothing
    behind."""
    from game.config import env_spec  # pure: builds the EnvSpec, imports no pygame
    from learner.backends import BACKENDS
    from learner.server import LearnerServer
    from protocol.messages import arch_for
    from protocol.fields import DEFAULT_ENDPOINT

    settings = ProcessSettings.of(settings, **options)
    _more_descriptors()
    if "torch" in BACKENDS.get(settings.backend, ""):  # a numpy backend's process never loads torch
        import torch

        torch.set_num_threads(settings.threads)
    spec = env_spec(config.env)
    arch = arch_for(spec, config.learner.dqn.hidden, config.learner.dqn.network)
    model = build_backend(config, arch, settings.backend, settings.device)
    security, lock = settings.security, None
    if settings.own_keys:  # locked first: the keys are written into the run directory
        lock, security = own_keys(run_dir, resume, config.learner.games)
    try:
        server = LearnerServer(config.learner, spec, arch, model, seed=config.seed,
                               config_hash=config_hash(config), run_dir=run_dir,
                               endpoint=settings.endpoint or DEFAULT_ENDPOINT,
                               weight_period=config.acting.weight_period,
                               weight_lag=config.acting.weight_lag, mode=config.acting.mode,
                               total_frames=config.total_frames * config.learner.games,
                               progress=settings.progress, backend_name=settings.backend,
                               resume=resume, security=security,
                               eval_period=config.eval.period, lock=lock)
    except BaseException:
        if lock is not None:
            lock.release()
            if lock.made_dir:  # a busy port, say: the directory this call made goes again
                import shutil

                shutil.rmtree(run_dir, ignore_errors=True)
        raise
    if not resume:
        save_config(config, run_dir / "config.json")
    record(run_dir, resumed=resume)  # from the learner itself: its kernels make the weights
    if listening:
        listening(server.endpoint)
    server.serve()
    return json.loads((run_dir / "learner_summary.json").read_text())


DESCRIPTORS = 65_536  # the learner raises its soft limit on open files to this (or the hard one)


def _more_descriptors() -> None:
    """A learner holds one descriptor per connection, and connections that never complete their
    handshake for up to ``protocol.transport.HANDSHAKE_DEADLINE`` each: the soft limit (often
    1,024) is raised to the hard one, up to DESCRIPTORS, so that its own files still open."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = DESCRIPTORS if hard == resource.RLIM_INFINITY else min(hard, DESCRIPTORS)
    if soft != resource.RLIM_INFINITY and soft < want:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
        except (ValueError, OSError):
            pass  # as it was: the limit stands, and a fault says to raise it


def refuse_to_overwrite(run_dir: Path) -> None:
    """RunFailed, before anything is written, where a new run must not start
    (:func:`learner.state.refuse_new_run`)."""
    from learner.state import refuse_new_run

    try:
        refuse_new_run(run_dir, "launch.py train --resume")
    except CheckpointError as exc:
        raise RunFailed(str(exc)) from None


def game_seed(seed: int, index: int) -> int:
    """Game ``index``'s seed: the run's seed for game 0, an independent stream for the others."""
    if index == 0:
        return seed
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def reply_timeout(config: RunConfig) -> float:
    """[s] how long a run's game waits for any reply but the first Welcome (PROTOCOL.md section
    9's ``peer_timeout``): longer than the learner's idle timeout, so that with several games the
    learner drops a dead one before the others give up on it."""
    return 2 * config.learner.idle_timeout


def run_game(config: RunConfig, endpoint: str | None = None, index: int = 0,
             settings: ProcessSettings | None = None, **options: Any) -> dict:
    """Game ``index`` of the run (id ``game-INDEX``): play the run's frames against the learner
    at ``endpoint`` (else ``settings.endpoint``); ``options`` replace fields of ``settings``
    (:meth:`ProcessSettings.of`). With ``settings.record_dir``, every ``record_every``-th
    training episode is recorded there (for ``replay``'s videos)."""
    from game.client import GameClient
    from game.recording import EpisodeRecorder
    from protocol.fields import DEFAULT_ENDPOINT

    settings = ProcessSettings.of(settings, **options)
    endpoint = endpoint or settings.endpoint or DEFAULT_ENDPOINT
    recorder = EpisodeRecorder(settings.record_dir, settings.record_every, task=config.env.task,
                               obs=config.env.obs, n_rays=config.env.n_rays) \
        if settings.record_dir else None
    client = GameClient(config.env, config.acting, seed=game_seed(config.seed, index),
                        config_hash=config_hash(config), endpoint=endpoint,
                        game_id=f"game-{index}", reply_timeout=reply_timeout(config),
                        progress=settings.progress, recorder=recorder,
                        security=settings.security)
    return client.run(config.total_frames)


# ------------------------------------------------------------------------------- train
def launch_child(args: list[str], lock: Any = None, **popen: Any) -> subprocess.Popen:
    """``launch.py ARGS`` as a child that exits when this process is gone (watch_parent); with
    ``lock`` (a held ``learner.lock.RunLock``), the child holds the run directory's lock too.
    The child works in this process's directory, so that a relative run directory means the
    same to both (``trl train`` of an installed package runs anywhere, not only at ROOT)."""
    env = dict(os.environ, **{PARENT_ENV: str(os.getpid())})
    if lock is not None:
        env.update(lock.child_env())
        popen["pass_fds"] = (lock.fd,)
    return subprocess.Popen([sys.executable, str(ROOT / "launch.py"), *args], env=env, **popen)


def _stop(procs: dict[str, subprocess.Popen], grace: float = 5.0) -> None:
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace
    for proc in procs.values():
        try:
            proc.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _resume_hint(run_dir: Path, backend: str) -> str:
    from learner.state import list_states

    if not list_states(run_dir):
        return ""
    return (f". To go on from the learner's last state: launch.py train --resume {run_dir} "
            f"--backend {backend}")


def _collect_games(procs: dict, run_dir: Path, failure: str) -> str:  # type: ignore[type-arg]
    """Ray games: print what each said, append game 0's recordings to the run's, and name a
    task that Ray itself lost."""
    from game.recording import RECORDINGS_DIR

    for name, proc in procs.items():
        result = getattr(proc, "result", None)
        if isinstance(result, dict):
            if result.get("output"):
                print(result["output"], end="", flush=True)
            for file, data in result.get("recordings", {}).items():
                (run_dir / RECORDINGS_DIR).mkdir(exist_ok=True)
                with (run_dir / RECORDINGS_DIR / file).open("ab") as out:
                    out.write(data)
        if getattr(proc, "error", ""):  # Ray's own word on a task it lost
            failure = f"{failure + '; ' if failure else ''}{proc.error}" + \
                ("" if failure else "; the other processes were stopped")
    return failure


def train(config: RunConfig, run_dir: Path, settings: ProcessSettings | None = None, *,
          evaluate_after: bool = True, resume: bool = False,
          start_game: Callable[..., Any] | None = None,
          **options: Any) -> dict:
    """Train through two child processes; returns the learner summary plus the evaluation.
    ``settings`` (with ``options`` replacing its fields, :meth:`ProcessSettings.of`) go to the
    children: the endpoint (None: a free loopback port), device, backend, progress line, and
    how often game 0 records an episode.

    ``resume``: the learner goes on from the newest state in ``run_dir`` and the games start
    as new processes that go on from the learner's count (``learner/server.py``, "Faults"):
    nothing is lost or counted twice, but the rest of the run differs from an uninterrupted one.

    ``start_game`` (``experiment.runs.cluster.start_game`` with the connected Ray module bound): the
    games are Ray tasks placed by the cluster; the learner binds ``endpoint``, which they must
    reach. Given by the caller, so that this module does not import the cluster's, which
    starts its children through this one.
    """
    from learner.lock import LOCK_FILE, RunLock, RunLocked

    settings = ProcessSettings.of(settings, **options)
    if resume or not (run_dir / LOCK_FILE).exists():  # no lock file where nothing may start
        _refuse(run_dir, resume)
    try:  # one process per run directory (learner/lock.py); the learner child holds it too
        lock = RunLock.take(run_dir)
    except RunLocked as exc:
        raise RunFailed(str(exc)) from None
    try:
        _refuse(run_dir, resume)  # again, now that no other process can start here
        return _train(config, run_dir, settings, lock, evaluate_after, resume, start_game)
    finally:
        lock.release()


def final_evaluation(config: RunConfig, run_dir: Path, final: str) -> dict:  # type: ignore[type-arg]
    """``{"eval": ...}``: the final weights played greedily on the run's final layouts (recorded
    as "eval" recordings), and, where the evaluator kept a best point, ``"eval_best"``: its weights
    on the same layouts, so that the two are compared like for like. Both go to eval.json (the
    final's as before, best's under ``"best"``)."""
    from experiment.runs.evaluate import EVAL_SEED, evaluate
    from experiment.runs.evaluator import BEST

    def play(path: Path, record: bool) -> dict:  # type: ignore[type-arg]
        return evaluate(path, task=config.env.task, episodes=config.eval.final_episodes,
                        seed=config.seed + EVAL_SEED, n_rays=config.env.n_rays,
                        record_dir=run_dir if record else None)

    found = {"eval": play(run_dir / final, True)}
    if (run_dir / BEST).is_file():
        found["eval_best"] = play(run_dir / BEST, False)
    written = {**found["eval"], **({"best": found["eval_best"]} if "eval_best" in found else {})}
    (run_dir / "eval.json").write_text(json.dumps(written, indent=2) + "\n")
    return found


def _refuse(run_dir: Path, resume: bool) -> None:
    """RunFailed where ``train`` must not start: a new run over another's files, or a resume of
    a directory that cannot be written or holds a finished run."""
    from learner.state import refuse_finished, refuse_links_outside, refuse_unwritable

    try:
        refuse_links_outside(run_dir)
    except CheckpointError as exc:
        raise RunFailed(str(exc)) from None
    if not resume:
        refuse_to_overwrite(run_dir)
        return
    try:
        refuse_unwritable(run_dir)
        refuse_finished(run_dir)
    except CheckpointError as exc:
        raise RunFailed(str(exc)) from None


def _train(config: RunConfig, run_dir: Path, settings: ProcessSettings, lock: Any,
           evaluate_after: bool, resume: bool, start_game: Callable[..., Any] | None) -> dict:
    """:func:`train`, in a run directory it holds the lock of."""
    config_path = run_dir / "config.json"
    if not resume:
        save_config(config, config_path)
    settings = replace(settings, endpoint=settings.endpoint or free_endpoint())
    endpoint, record_every = settings.endpoint, settings.record_every
    # Before any child starts: the evaluator must not read an earlier run's files.
    clear_evaluation(run_dir, fresh=not resume)
    where = ["--resume", str(run_dir)] if resume else ["--config", str(config_path), "--run-dir",
                                                         str(run_dir)]
    learner_keys, game_keys = run_keys(run_dir, config.learner.games)
    procs = {
        "learner": launch_child(["learner", *where, *settings.learner_args(), *learner_keys],
                                lock=lock),
    }
    for index in range(config.learner.games):
        name = f"game-{index}" if index else "game"
        if start_game is not None:
            keys = run_dir / KEYS_DIR
            procs[name] = start_game(config_path.read_text(), endpoint, index,
                                     (keys / f"game-{index}.key_secret").read_text(),
                                     (keys / "learner.key").read_text(), record_every)
            continue
        # Game 0 records the episodes: one writer per recordings file.
        recording = ["--record-dir", str(run_dir), "--record-every", str(record_every)] \
            if index == 0 else []
        procs[name] = launch_child(
            ["game", "--config", str(config_path), "--connect", endpoint, "--no-progress",
             "--index", str(index), *recording, *game_keys[index]])
    if config.eval.period:
        # Below the game and the learner in CPU priority: it catches up when they leave time.
        # No idle limit: train watches its children (and they their parent).
        procs["evaluator"] = launch_child(["evaluator", str(run_dir), "--nice", "10",
                                           "--idle-timeout", "0"])
    from experiment.runs.waiting import Wall, wait_for

    failure, wall = "", Wall()
    try:  # an evaluator left behind when the training ends goes on un-niced (waiting.py)
        failure, wall = wait_for(procs, run_dir, ProgressLine(settings.progress), unniced=lambda:
                                 launch_child(["evaluator", str(run_dir), "--idle-timeout", "0"]))
    except KeyboardInterrupt:
        failure = "interrupted; the processes were stopped"
    finally:
        _stop(procs)  # a learner stopped by SIGTERM writes its state first
        if start_game is not None:
            failure = _collect_games(procs, run_dir, failure)
    if failure:
        raise RunFailed(f"{failure}. Run directory: {run_dir}{_resume_hint(run_dir, settings.backend)}")
    summary = json.loads((run_dir / "learner_summary.json").read_text())
    summary["wall"] = {"training_s": wall.training, "evaluator_after_s": wall.evaluator_after}
    if evaluate_after and config.eval.final_episodes:
        summary.update(final_evaluation(config, run_dir, summary["final_checkpoint"]))
    # Written last: a run directory with DONE is complete (experiments skip it when resumed).
    (run_dir / DONE).write_text(json.dumps({"config_hash": config_hash(config),
                                            "backend": settings.backend}) + "\n")
    return summary
