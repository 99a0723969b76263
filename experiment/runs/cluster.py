"""Ray as the cluster engine: an experiment's runs, or a run's games, as Ray tasks.

* ``experiment --ray [ADDRESS]``: every incomplete run is one Ray task that starts
  ``launch.py train`` for it on whichever node Ray picks, with the run's resources (CPUs, and a
  GPU for a run on ``--device cuda``). The experts run first, then the rest, as without Ray.
  The task writes the run directory itself, so the experiment directory and the repository must
  be at the same paths on every node (a shared file system, as on a Slurm cluster).
* ``train --games N --ray [ADDRESS]``: the learner (and the evaluator) run where the command
  runs; each game is a Ray task that needs nothing on its node but the repository: its config,
  its CURVE secret key and the learner's public key travel as the task's arguments, are written
  to a private temporary directory (0700) on the node and removed when the game ends; game 0's
  episode recordings come back as the task's result and are appended to RUN_DIR/recordings.

What Ray's own channel protects: a task's arguments and results travel over Ray's gRPC and
object store, which are encrypted and authenticated only when the cluster is started with TLS
(``RAY_USE_TLS=1`` and its certificates). Without TLS, whoever can reach the cluster's ports can
read a game's secret key on its way. The learner's secret key never leaves the learner's machine,
and the games' traffic to the learner is always CURVE-encrypted (``protocol/security.py``).

A local instance (no ADDRESS) uses this machine alone. Ray looks for the machine's outside
address and ignores a loopback one; the tests run it in a network namespace that has only
loopback (``tests/test_cluster.py``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from experiment.runs.run import ROOT, launch_child

GAME_DIR_PREFIX = "trl-game-"  # + the worker's pid: a game task's private directory


class ClusterError(RuntimeError):
    """Ray is missing or cannot be reached."""


def connect(address: str | None) -> Any:
    """The ``ray`` module, connected to the cluster at ``address`` (None or "local": start a
    local instance on this machine)."""
    try:
        import ray
    except ImportError:
        raise ClusterError("--ray needs Ray: pip install 'ray==2.61.0'") from None
    if ray.is_initialized():
        return ray
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        if address in (None, "", "local"):
            ray.init(include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
        else:
            ray.init(address=address, log_to_driver=False,
                     runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    except Exception as exc:  # ConnectionError, RuntimeError, ...: Ray's own words
        raise ClusterError(f"cannot start or reach Ray at {address or 'a local instance'}: "
                           f"{exc}") from None
    return ray


def node_address(ray: Any) -> str:
    """This machine's address as the cluster sees it (where the games reach the learner)."""
    return str(ray.util.get_node_ip_address())


STOP_GRACE_S = 30.0  # [s] a cancelled task's child gets this long to stop before it is killed


def _wait(proc: subprocess.Popen) -> int:
    """The child's exit code. Polled, not a blocking wait: Ray cancels a task by raising
    KeyboardInterrupt in it, which only a running interpreter can take, not one blocked in a
    system call. Cancelled, the child gets Ctrl-C (``train`` then stops its learner with
    SIGTERM, which writes its state; a game says Bye-less goodbye) and STOP_GRACE_S to go."""
    try:
        while proc.poll() is None:
            time.sleep(0.2)
        return proc.returncode
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()


def _clear_stale(prefix: str) -> None:
    """Remove the private directories of this node's game tasks whose worker is gone (a task
    killed outright cannot clean up after itself; each holds a game's secret key)."""
    import shutil

    for path in Path(tempfile.gettempdir()).glob(f"{prefix}*"):
        try:
            pid = int(path.name[len(prefix):].split("-", 1)[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
        except (ValueError, PermissionError):
            continue


def train_task(command: list[str], log: str) -> int:
    """A Ray task: ``launch.py train ...`` (``command`` without the interpreter and script),
    its output into ``log``; returns its exit code."""
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as out:
        return _wait(launch_child(command, stdout=out, stderr=subprocess.STDOUT))


def game_task(config_json: str, endpoint: str, index: int, secret: str, learner_public: str,
              record_every: int) -> dict:
    """A Ray task: game ``index`` of a run, connecting to ``endpoint`` with CURVE. Returns its
    exit code, its output, and (game 0) its recordings' bytes."""
    _clear_stale(GAME_DIR_PREFIX)
    with tempfile.TemporaryDirectory(prefix=f"{GAME_DIR_PREFIX}{os.getpid()}-") as tmp:  # 0700
        work = Path(tmp)
        (work / "config.json").write_text(config_json)
        name = f"game-{index}"
        fd = os.open(work / f"{name}.key_secret", os.O_WRONLY | os.O_CREAT, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secret)
        (work / "learner.key").write_text(learner_public)
        args = ["game", "--config", str(work / "config.json"), "--connect", endpoint,
                "--index", str(index), "--no-progress", "--keys",
                str(work / f"{name}.key_secret"), "--server-key", str(work / "learner.key")]
        if index == 0:
            args += ["--record-dir", str(work), "--record-every", str(record_every)]
        with (work / "game.log").open("w") as log:
            code = _wait(launch_child(args, stdout=log, stderr=subprocess.STDOUT))
        output = (work / "game.log").read_text(errors="replace")
        recordings = {p.name: p.read_bytes() for p in (work / "recordings").glob("*.jsonl")}
        return {"code": code, "output": output, "recordings": recordings}


class RayProcess:
    """A Ray task that looks like a ``subprocess.Popen`` to ``train`` and ``execute``: poll,
    send_signal (cancels: the task stops its child as SIGTERM would), wait, kill."""

    def __init__(self, ray: Any, ref: Any, what: str) -> None:
        self.ray, self.ref, self.what = ray, ref, what
        self.returncode: int | None = None
        self.result: Any = None
        self.error = ""

    def poll(self) -> int | None:
        if self.returncode is None:
            ready, _ = self.ray.wait([self.ref], timeout=0)
            if ready:
                self._collect()
        return self.returncode

    def _collect(self) -> None:
        try:
            self.result = self.ray.get(self.ref)
            code = self.result["code"] if isinstance(self.result, dict) else self.result
            self.returncode = int(code)
        except Exception as exc:  # the task died, its node was lost, or it was cancelled
            self.error = f"{self.what}: Ray task failed: {type(exc).__name__}: {exc}"[:2000]
            self.returncode = -1

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            self.ray.cancel(self.ref, force=False)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        if self.returncode is None:
            self.ray.cancel(self.ref, force=True)

    def wait(self, timeout: float | None = None) -> int:
        # A cancelled task gives its child STOP_GRACE_S: never kill it sooner than that.
        timeout = None if timeout is None else max(timeout, STOP_GRACE_S + 5.0)
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.what, timeout or 0)
            time.sleep(0.1)
        assert self.returncode is not None
        return self.returncode


def start_train(ray: Any, command: list[str], log: Path, cpus: float, gpus: float) -> RayProcess:
    """One run as a Ray task with its resources."""
    task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=0)(train_task)
    return RayProcess(ray, task.remote(command, str(log)), f"run {log.parent}")


def start_game(ray: Any, config_json: str, endpoint: str, index: int, secret: str,
               learner_public: str, record_every: int) -> RayProcess:
    """Game ``index`` as a Ray task (one CPU)."""
    task = ray.remote(num_cpus=1, max_retries=0)(game_task)
    return RayProcess(ray, task.remote(config_json, endpoint, index, secret, learner_public,
                                       record_every), f"game {index}")


def check_resources(cpus: float, gpus: float) -> None:
    """ValueError unless Ray can reserve that much for one task (a fraction below 1, or a whole
    number)."""
    for name, value in (("CPUs", cpus), ("GPUs", gpus)):
        if value < 0 or (value > 1 and value != int(value)):
            raise ValueError(f"{value:g} {name} per task: Ray reserves a fraction below 1 or a "
                             "whole number")


def check_fits(ray: Any, cpus: float, gpus: float, tasks: int = 1, what: str = "run") -> None:
    """ClusterError unless some live node can hold one task of ``cpus`` CPUs and ``gpus`` GPUs,
    and the cluster ``tasks`` of them at once: Ray would otherwise keep a task pending forever,
    and a run would wait for it in silence."""
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    have = ", ".join(f"{r.get('CPU', 0):g} CPU {r.get('GPU', 0):g} GPU" for r in nodes) or "none"
    if not any(r.get("CPU", 0) >= cpus and r.get("GPU", 0) >= gpus for r in nodes):
        raise ClusterError(f"no node of the Ray cluster can hold a {what} of {cpus:g} CPU(s) and "
                           f"{gpus:g} GPU(s) (its nodes: {have}); use fewer (--cpus-per-run, "
                           "--gpus-per-run) or a bigger cluster")
    total = ray.cluster_resources()
    if tasks * cpus > total.get("CPU", 0) or tasks * gpus > total.get("GPU", 0) + 1e-9:
        raise ClusterError(f"the Ray cluster cannot hold {tasks} {what}s of {cpus:g} CPU(s) at "
                           f"once (it has {total.get('CPU', 0):g} CPUs, "
                           f"{total.get('GPU', 0):g} GPUs), and they must all run together")


def cluster_slots(ray: Any, cpus: float, gpus: float) -> int:
    """How many runs of that size the cluster holds at once (at least 1)."""
    total = ray.cluster_resources()
    slots = int(total.get("CPU", 1) // cpus) if cpus else 1
    if gpus:
        slots = min(slots, int(total.get("GPU", 0) // gpus))
    return max(slots, 1)
