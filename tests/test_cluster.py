"""Ray as the cluster engine (experiment/runs/cluster.py), on a local Ray instance started inside a
network namespace that has only loopback: every socket, Ray's and ours, is on 127.0.0.1 (Ray
ignores a loopback node address and probes for an outside one; here there is none). Each Ray
run is checked against the same run without Ray: identical in deterministic mode."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from experiment.design.config import save_config
from protocol.checkpoint import load_weights
from tests.test_split_training import ROOT, short_config

def _namespace_works() -> str:
    """'' if this process may make a loopback-only network namespace, else why not."""
    if importlib.util.find_spec("ray") is None:  # not imported here: only the runs use it
        return "Ray is not installed (requirements.txt has it)"
    if not shutil.which("unshare") or not shutil.which("ip"):
        return "unshare or ip is missing"
    probe = subprocess.run(["unshare", "-n", "--", "sh", "-c", "ip link set lo up"],
                           capture_output=True, text=True)
    return "" if probe.returncode == 0 else (
        f"cannot make a network namespace here (unshare -n: {probe.stderr.strip()[:200]}); "
        "the Ray tests need one so that Ray binds loopback alone")


WHY_NOT = _namespace_works()
pytestmark = pytest.mark.skipif(bool(WHY_NOT), reason=WHY_NOT)


# [s] Each Ray test's budget. A quiet 2-core machine needs about a minute; the tiny experiment
# timed out at 420 s with the cores shared by a dozen other runs, so the budget is for that.
RAY_BUDGET = 1_200


def in_namespace(*command: str, timeout: float = RAY_BUDGET) -> subprocess.CompletedProcess:
    """``command`` in a new network namespace with only loopback up, Ray's usage stats off."""
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", PYTHONPATH=str(ROOT))
    script = "ip link set lo up && exec " + " ".join(f"'{c}'" for c in command)
    return subprocess.run(["unshare", "-n", "--", "sh", "-c", script], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def params_bytes(path: Path) -> bytes:
    _, params, _ = load_weights(path)
    return b"".join(a.tobytes() for a in params.values())


TINY = """
import functools
import experiment.experiment as E
from experiment.design.config import quick_profile, with_overrides
from experiment.design.plan import ExperimentProfile, TargetTask
# The expert's and the tasks' reference levels from 10 episodes, not 300: the runs are the test.
E.expert_summary = functools.partial(E.expert_summary, episodes=10)
E.task_levels = functools.partial(E.task_levels, episodes=10)
# One expert of 400 frames, then the six configurations with one seed each: frame scale 0.0002,
# so 860 frames a target run (learning from frame 200, every T_tran of 30 .. 200 frames inside
# it), with 5 evaluation points.
TINY = ExperimentProfile("tiny", 0.0002, 1, with_overrides(quick_profile(), **{
    "total_frames": 400, "learner.learning_starts": 200, "eval.period": 400,
    "eval.episodes": 2, "acting.weight_period": 100,
    "acting.weight_lag": 100, "acting.send_batch": 50, "eval.final_episodes": 3}),
    "numpy-dqn", experts=1, eval_points=5)
"""


def test_a_tiny_experiment_on_ray_is_the_same_as_without(tmp_path: Path) -> None:
    script = textwrap.dedent(TINY) + textwrap.dedent("""
        import sys
        from pathlib import Path
        from experiment.runs.cluster import cluster_slots, connect
        from experiment.runs.execute import OnRay
        from experiment.experiment import run_experiment
        on_ray = None
        if sys.argv[2] == "ray":
            ray = connect(None)
            on_ray = OnRay(ray, 1.0, 0.0)
            print("node", ray.nodes()[0]["NodeManagerAddress"], "slots",
                  cluster_slots(ray, 1.0, 0.0), "cpus", int(ray.cluster_resources()["CPU"]),
                  flush=True)
        failed = run_experiment(Path(sys.argv[1]), TINY, parallel=2, progress=False,
                                on_ray=on_ray)
        print("failed", failed)
        sys.exit(1 if failed else 0)
    """)
    (tmp_path / "tiny.py").write_text(script)
    on_ray = in_namespace(sys.executable, str(tmp_path / "tiny.py"), str(tmp_path / "ray"), "ray")
    assert on_ray.returncode == 0, on_ray.stdout[-3000:] + on_ray.stderr[-3000:]
    found = re.search(r"node (\S+) slots (\d+) cpus (\d+)", on_ray.stdout)
    assert found and found[1] == "127.0.0.1", on_ray.stdout  # loopback alone
    assert found[2] == found[3]  # one run per CPU
    local = subprocess.run([sys.executable, str(tmp_path / "tiny.py"), str(tmp_path / "local"),
                            "local"], cwd=ROOT, capture_output=True, text=True, timeout=RAY_BUDGET,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert local.returncode == 0, local.stdout[-3000:] + local.stderr[-3000:]
    runs = sorted(p.parent.relative_to(tmp_path / "ray") for p in (tmp_path / "ray").rglob("DONE"))
    assert len(runs) == 1 + 6  # the expert, then six configurations x one seed
    for run in runs:
        ours, theirs = tmp_path / "ray" / run, tmp_path / "local" / run
        assert (theirs / "DONE").is_file()
        assert (ours / "episodes.jsonl").read_text() == (theirs / "episodes.jsonl").read_text(), run
        # and the same evaluation points (no timings in them: byte-identical for the same run)
        assert (ours / "eval.jsonl").read_text() == (theirs / "eval.jsonl").read_text(), run
        assert params_bytes(ours / "checkpoints" / "final.safetensors") == \
            params_bytes(theirs / "checkpoints" / "final.safetensors"), run
        # The target runs name their expert by path: the same file under each directory.
        config = json.loads((ours / "config.json").read_text())["config"]
        if config["learner"]["init_from"]:
            assert config["learner"]["init_from"].startswith(str(tmp_path / "ray"))


def test_a_failed_run_on_ray_is_reported_and_the_others_go_on(tmp_path: Path) -> None:
    script = textwrap.dedent("""
        import sys
        from pathlib import Path
        from experiment.runs.cluster import connect
        from experiment.design.config import with_overrides
        from experiment.design.plan import Run
        from experiment.runs.execute import OnRay, execute
        from protocol.progress import ProgressLine
        from tests.test_split_training import short_config
        out = Path(sys.argv[1])
        good = short_config(total_frames=300, **{"learner.learning_starts": 100,
                                                 "eval.final_episodes": 1})
        # The bad run's train refuses its backend and exits 2 on its node.
        runs = [Run("good", good, out / "good", "numpy-dqn"),
                Run("bad", good, out / "bad", "no-such-backend")]
        ray = connect(None)
        failed = execute(runs, 2, ProgressLine(False), OnRay(ray, 1.0, 0.0))
        print("failed", failed)
        from experiment.runs.cluster import ClusterError, check_fits
        for cpus, gpus, tasks in ((64.0, 0.0, 1), (1.0, 1.0, 1), (1.0, 0.0, 64)):
            try:  # never submitted: Ray would keep it pending for ever
                check_fits(ray, cpus, gpus, tasks)
            except ClusterError as exc:
                print("refused:", str(exc)[:60])
    """)
    (tmp_path / "fail.py").write_text(script)
    done = in_namespace(sys.executable, str(tmp_path / "fail.py"), str(tmp_path / "x"))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "failed ['bad']" in done.stdout
    assert "experiment: run bad failed (exit 2); see" in done.stdout
    assert "unknown backend" in (tmp_path / "x" / "bad" / "train.log").read_text()
    assert (tmp_path / "x" / "good" / "DONE").is_file()
    assert done.stdout.count("refused: ") == 3  # too many CPUs, a GPU, too many at once


def test_train_with_two_games_on_ray_is_the_same_as_without(tmp_path: Path) -> None:
    config = short_config(total_frames=1_000, **{"learner.games": 2,
                                                 "learner.learning_starts": 200,
                                                 "eval.final_episodes": 2})
    save_config(config, tmp_path / "c.json")
    launch = [sys.executable, str(ROOT / "launch.py"), "train", "--config",
              str(tmp_path / "c.json"), "--device", "cpu", "--backend", "numpy-dqn",
              "--no-progress"]
    on_ray = in_namespace(*launch, "--run-dir", str(tmp_path / "ray"), "--ray")
    assert on_ray.returncode == 0, on_ray.stdout[-3000:] + on_ray.stderr[-3000:]
    local = subprocess.run([*launch, "--run-dir", str(tmp_path / "local")], cwd=ROOT,
                           capture_output=True, text=True, timeout=300)
    assert local.returncode == 0, local.stdout[-3000:] + local.stderr[-3000:]
    ours, theirs = tmp_path / "ray", tmp_path / "local"
    assert (ours / "episodes.jsonl").read_text() == (theirs / "episodes.jsonl").read_text()
    assert params_bytes(ours / "checkpoints" / "final.safetensors") == \
        params_bytes(theirs / "checkpoints" / "final.safetensors")
    # Game 0's replays came back from its Ray task: the same episodes, recorded the same way.
    assert (ours / "recordings" / "train.jsonl").read_bytes() == \
        (theirs / "recordings" / "train.jsonl").read_bytes()
    summary = json.loads((ours / "learner_summary.json").read_text())
    assert summary["frames"] == 2 * 1_000
    # Each game had only its own secret: the keys travelled as task arguments, not files.
    assert "(CURVE)" in on_ray.stderr + on_ray.stdout
