"""Greedy evaluation in batches gives exactly the episodes of the one-at-a-time reference.

The parts (layouts, heading wrap, collisions, ray casting, forward) are each held to the scalar
code bit for bit; then whole evaluations are compared on several weight sets and every task, and
the evaluator's eval.jsonl is compared byte for byte.
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest

import experiment.runs.evaluate as evaluate_module
from benchmarks.steering_net import ARCH, steering_params
from experiment.design.config import EvalConfig
from experiment.runs.evaluate import evaluate, greedy_many, layouts_of, play, play_greedy
from experiment.runs.evaluator import EVAL_LOG, Evaluator, snapshot_path
from game.batch import EpisodeBatch, wrap_angles
from game.env import CollisionAvoidanceEnv
from game.rays import RayCaster
from game.recording import EpisodeRecorder, load_recordings, resimulate
from game.world import TASKS, Layout, collision, wrap_angle
from protocol.checkpoint import save_weights
from protocol.models import ArchSpec, forward, forward_rows, init_params

SEED = EvalConfig().layout_seed
EPISODES = EvalConfig().episodes


@pytest.fixture(scope="module")
def weight_sets() -> dict[str, dict[str, np.ndarray]]:
    """Random inits (they circle and time out or hit walls) and a partly-trained-like network."""
    return {"random0": init_params(ARCH, np.random.default_rng(0)),
            "random1": init_params(ARCH, np.random.default_rng(1)),
            "steering": steering_params(0)}


# ------------------------------------------------------------------------------- the parts
@pytest.mark.parametrize("task", sorted(TASKS))
def test_layouts_are_those_the_env_resets_draw(task):
    env = CollisionAvoidanceEnv(task, "rays")
    drawn = []
    for index in range(20):
        env.reset(seed=SEED) if index == 0 else env.reset()
        drawn.append(env.layout)
    assert layouts_of(task, 20, SEED) == drawn


def test_wrap_angles_has_the_bits_of_wrap_angle():
    pi = math.pi
    edges = [pi, -pi, np.nextafter(pi, 4), np.nextafter(-pi, -4), np.nextafter(pi, 0),
             np.nextafter(-pi, 0), pi + 0.35, -pi - 0.35, 0.0, -0.0, 1e-300, 3.0, -3.0]
    rng = np.random.default_rng(0)
    theta = np.concatenate([edges, rng.uniform(-pi - 0.35, pi + 0.35, 20_000),
                            rng.choice([-pi, pi], 2_000) + rng.uniform(-1e-12, 1e-12, 2_000)])
    got = wrap_angles(theta)
    want = np.array([wrap_angle(float(t)) for t in theta])
    assert got.tobytes() == want.tobytes()


def test_collisions_next_to_contact_are_those_of_the_scalar_test():
    task = TASKS["source"]
    layout = Layout(np.array([[200.0, 200.0, 30.0]]))
    contact = 30.0 + task.agent_radius
    angles = np.linspace(0, 2 * math.pi, 400, endpoint=False)
    offsets = [-1e-9, -1e-12, -1e-15, 0.0, 1e-15, 1e-12, 1e-9, 1e-6]  # relative
    radius = np.concatenate([np.full(len(angles), contact * (1 + o)) for o in offsets])
    phi = np.tile(angles, len(offsets))
    x, y = 200.0 + radius * np.cos(phi), 200.0 + radius * np.sin(phi)
    batch = EpisodeBatch(task, [layout] * len(x))
    got = batch.collisions(x, y).tolist()
    want = [collision(task, layout, float(a), float(b)) for a, b in zip(x, y)]
    assert [(None, "wall", "obstacle")[g] for g in got] == want
    assert "obstacle" in want and None in want  # both sides of contact were tried


@pytest.mark.parametrize("task, n_rays", [(task, 24) for task in sorted(TASKS)]
                         + [("clutter", 4), ("target", 9), ("clutter", 64)])
def test_a_batch_plays_the_envs_game_bit_for_bit(task, n_rays):
    """Random actions (so that walls, obstacles, goals and turns all come up), one plan per
    episode: the same observations, rewards, outcomes, lengths and last poses as the env."""
    layouts = layouts_of(task, 60, 7)
    plans = np.random.default_rng(3).integers(7, size=(60, TASKS[task].step_limit))
    env = CollisionAvoidanceEnv(task, "rays", n_rays=n_rays)
    want = []
    for layout, plan in zip(layouts, plans):
        observation, _ = env.reset(options={"layout": layout})
        seen, rewards, done, info = [observation], [], False, {}
        while not done:
            observation, reward, terminated, truncated, info = env.step(int(plan[len(rewards)]))
            rewards.append(reward)
            done = terminated or truncated
            seen.append(observation)
        want.append((np.array(seen[:-1]).tobytes(), rewards, info["outcome"],
                     info["collided_with"], info["steps"], info["pose"].tobytes()))
    batch = EpisodeBatch(task, layouts, n_rays)
    seen_b = {i: [] for i in range(60)}
    rewards_b = {i: [] for i in range(60)}
    got = {}
    while len(batch.live):
        for i, row in zip(batch.live.tolist(), batch.observe()):
            seen_b[i].append(row)
        step = batch.step(plans[batch.live, batch.steps])
        for j, i in enumerate(step.episodes.tolist()):
            rewards_b[i].append(float(step.rewards[j]))
            if step.outcomes[j] is not None:
                got[i] = (np.array(seen_b[i]).tobytes(), rewards_b[i], step.outcomes[j],
                          step.collided_with[j], batch.steps, batch.poses[i].tobytes())
    assert [got[i] for i in range(60)] == want
    # Random plans reach the goal on every task of up to 8 obstacles; crowd's 14 let none
    # through (its goal test is the same code, met on the others).
    ends = {"collision", "goal"} if TASKS[task].n_obstacles <= 8 else {"collision"}
    assert {w[2] for w in want} >= ends


@pytest.mark.parametrize("task, n_rays", [("source", 24), ("clutter", 24), ("target", 256),
                                          ("clutter", 5)])
def test_ray_casts_of_many_poses_have_the_bits_of_observe(task, n_rays):
    """Poses anywhere clear of contact, and poses just clear of an obstacle (grazing rays, the
    case where casting every ray instead of observe's window could matter), any heading."""
    spec = TASKS[task]
    rng = np.random.default_rng(n_rays)
    layouts = layouts_of(task, 40, 11)
    caster = RayCaster(spec, n_rays)
    poses, which = [], []
    for k, layout in enumerate(layouts):
        cx, cy, r = layout.obstacles[0]
        for _ in range(60):
            gap = spec.agent_radius * (1 + rng.choice([1e-12, 1e-6, 0.01, 0.5, 3.0]))
            phi = rng.uniform(0, 2 * math.pi)
            pose = (cx + (r + gap) * math.cos(phi), cy + (r + gap) * math.sin(phi))
            if rng.random() < 0.5:
                pose = tuple(rng.uniform(spec.agent_radius, 400 - spec.agent_radius, 2))
            if collision(spec, layout, *pose) is None:
                poses.append((*pose, float(rng.uniform(-math.pi, math.pi))))
                which.append(k)
    poses_a = np.array(poses)
    theta = poses_a[:, 2]
    got = caster.observe_many(poses_a[:, 0], poses_a[:, 1], theta,
                              np.array([math.cos(t) for t in theta]),
                              np.array([math.sin(t) for t in theta]),
                              np.stack([layouts[k].obstacles for k in which]))
    want = np.array([caster.observe(np.array(p), layouts[k]) for p, k in zip(poses, which)])
    assert len(poses) > 1000 and got.tobytes() == want.tobytes()


@pytest.mark.parametrize("hidden", [(256, 256), (32, 32), (64,)])
def test_forward_rows_has_the_bits_of_a_batch_of_one(hidden):
    arch = ArchSpec("dueling_mlp", (27,), 7, hidden)
    rng = np.random.default_rng(len(hidden))
    params = init_params(arch, rng)
    obs = rng.uniform(-1, 1, (300, 27)).astype(np.float32)
    rows = forward_rows(arch, params, obs)
    one = np.concatenate([forward(arch, params, row[None]) for row in obs])
    assert rows.dtype == np.float32 and rows.tobytes() == one.tobytes()
    actions, values = greedy_many(arch, params, obs)
    assert actions.tolist() == one.argmax(axis=1).tolist()
    assert values.tolist() == one[np.arange(300), actions].tolist()


def test_pixels_networks_are_not_played_in_batches():
    arch = ArchSpec("mnih2013_dueling_cnn", (4, 84, 84), 7)
    params = init_params(arch, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rays networks only"):
        play_greedy(arch, params, "source", 2, SEED)
    with pytest.raises(ValueError, match="MLPs only"):
        forward_rows(arch, params, np.zeros((1, 4, 84, 84), np.uint8))


# ------------------------------------------------------------------------------- whole points
@pytest.mark.parametrize("task", ["source", "target", "clutter"])
@pytest.mark.parametrize("weights", ["random0", "random1", "steering"])
def test_batched_greedy_play_gives_the_reference_episodes(weight_sets, weights, task):
    params = weight_sets[weights]
    env = CollisionAvoidanceEnv(task, "rays")
    want = list(evaluate_module.play_episodes(env, evaluate_module.greedy_policy(ARCH, params),
                                              EPISODES, SEED))
    got = play_greedy(ARCH, params, task, EPISODES, SEED)

    def fields(e):  # noqa: ANN001, ANN202
        return (e.index, e.layout, e.actions, e.rewards, e.values, e.episode_return,
                e.info["outcome"], e.info["collided_with"], e.info["steps"],
                e.info["pose"].tobytes())

    assert [fields(e) for e in got] == [fields(e) for e in want]
    batched = play(ARCH, params, task, EPISODES, SEED)
    reference = play(ARCH, params, task, EPISODES, SEED, batched=False)
    assert json.dumps(batched) == json.dumps(reference)


def test_the_evaluator_writes_the_same_eval_jsonl_either_way(weight_sets, tmp_path, monkeypatch):
    for name, run in (("batched", tmp_path / "a"), ("reference", tmp_path / "b")):
        for frame, params in zip((2_500, 5_000, 7_500), weight_sets.values()):
            save_weights(snapshot_path(run, frame), ARCH, params, {"version": frame,
                                                                   "updates": frame // 2})
        if name == "reference":
            monkeypatch.setattr(evaluate_module, "play",
                                functools.partial(evaluate_module.play, batched=False))
        Evaluator(run, "target", 24, EPISODES, SEED).run(follow=False)
    lines = (tmp_path / "a" / EVAL_LOG).read_bytes()
    assert lines.count(b"\n") == 3 and lines == (tmp_path / "b" / EVAL_LOG).read_bytes()


def test_recorded_evaluation_episodes_are_the_reference_ones_and_replay(weight_sets, tmp_path):
    path = tmp_path / "steering.safetensors"
    save_weights(path, ARCH, weight_sets["steering"], {"version": 0})
    evaluate(path, "source", 12, SEED, record_dir=tmp_path / "a")
    with EpisodeRecorder(tmp_path / "b", 1, task="source", obs="rays") as recorder:
        play(ARCH, weight_sets["steering"], "source", 12, SEED, recorder=recorder, batched=False)
    batched, reference = (load_recordings(tmp_path / d, "eval") for d in ("a", "b"))
    assert len(batched) == 12 and batched == reference
    for recording in batched:
        assert resimulate(recording).returns[-1] == recording.episode_return


def test_bench_eval_point_prints_the_cpu_the_ratio_and_that_the_results_agree(tmp_path):
    from click.testing import CliRunner

    from benchmarks.cli import bench

    result = CliRunner().invoke(bench, ["eval", "--point", "--repeats", "1"])
    assert result.exit_code == 0, result.output
    assert "CPU: " in result.output and "steering_net.py" in result.output
    for task in ("source", "target"):
        line = next(line for line in result.output.splitlines() if line.strip().startswith(task))
        assert "results identical: True" in line and "ratio " in line
    assert result.output.count("forward_rows: 0 rows differ") == 2
    (tmp_path / "x.safetensors").write_bytes(b"")
    wrong = CliRunner().invoke(bench, ["eval", "--checkpoint", str(tmp_path / "x.safetensors")])
    assert wrong.exit_code != 0 and "--checkpoint goes with --point" in wrong.output
