"""The world: kinematics per action, episode ends, tasks and layouts (no pygame needed)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from game.world import (
    ACTIONS, COLLISION_REWARD, GOAL_REWARD, STEP_REWARD, TASKS, Layout, Task, World, check_action,
    collision, get_task, judge, sample_layout, step_pose, wrap_angle,
)

# (action, v, ω) from Table 1 of the paper.
TABLE_1 = [(0, 5, 0.35), (1, 5, 0.2), (2, 5, 0.1), (3, 10, 0.0), (4, 5, -0.1), (5, 5, -0.2),
           (6, 5, -0.35)]


@pytest.mark.parametrize("action,v,omega", TABLE_1)
def test_actions_are_table_1(action, v, omega):
    assert ACTIONS[action] == (v, omega)


@pytest.mark.parametrize("action,v,omega", TABLE_1)
def test_one_frame_moves_along_current_heading_then_turns(action, v, omega):
    # Hand-computed: from (100, 50) heading 30 degrees.
    theta = math.pi / 6
    x, y, th = step_pose(np.array([100.0, 50.0, theta]), action)
    assert x == pytest.approx(100 + v * math.sqrt(3) / 2, abs=1e-12)
    assert y == pytest.approx(50 + v * 0.5, abs=1e-12)
    assert th == pytest.approx(theta + omega, abs=1e-12)


def test_two_frames_turn_shows_in_second_move():
    pose = step_pose(np.array([0.0, 0.0, 0.0]), 0)  # move 5 along +x, then turn to 0.35
    pose = step_pose(pose, 3)  # move 10 along 0.35
    assert pose[0] == pytest.approx(5 + 10 * math.cos(0.35))
    assert pose[1] == pytest.approx(10 * math.sin(0.35))
    assert pose[2] == pytest.approx(0.35)


@pytest.mark.parametrize("theta,expected", [(0.0, 0.0), (math.pi, math.pi), (-math.pi, math.pi),
                                            (3 * math.pi / 2, -math.pi / 2), (7.0, 7.0 - 2 * math.pi)])
def test_wrap_angle(theta, expected):
    assert wrap_angle(theta) == pytest.approx(expected)


@pytest.mark.parametrize("bad", [-1, 7, 2.5, "3", None])
def test_bad_action_is_a_value_error_naming_it(bad):
    with pytest.raises(ValueError, match=repr(bad).replace("(", r"\(").replace(".", r"\.")):
        check_action(bad)


def test_numpy_integer_action_is_accepted():
    assert check_action(np.int64(6)) == 6


def _world_at(task, layout, pose):
    world = World(task)
    world.reset(np.random.default_rng(0), layout)
    world.pose = np.array(pose, dtype=np.float64)
    return world


def test_goal_reached():
    task = TASKS["source"]
    world = _world_at(task, Layout(np.array([[200.0, 200.0, 30.0]])), (200.0, 335.0, math.pi / 2))
    result = world.step(3)  # 10 px up: centre at y = 345, inside the goal (y from 340)
    assert (result.reward, result.terminated, result.truncated, result.outcome) == (
        GOAL_REWARD, True, False, "goal")


def test_obstacle_collision():
    task = TASKS["source"]
    # Obstacle at (200, 200) r 30, agent r 10: touching below y = 160; we move from 152 to 162.
    world = _world_at(task, Layout(np.array([[200.0, 200.0, 30.0]])), (200.0, 152.0, math.pi / 2))
    result = world.step(3)
    assert (result.reward, result.terminated, result.outcome, result.collided_with) == (
        COLLISION_REWARD, True, "collision", "obstacle")


def test_just_missing_an_obstacle_is_no_collision():
    task = TASKS["source"]
    world = _world_at(task, Layout(np.array([[200.0, 200.0, 30.0]])), (200.0, 145.0, math.pi / 2))
    result = world.step(3)  # centre at 155: 45 from the obstacle centre > 40
    assert result.outcome is None and result.reward == STEP_REWARD


@pytest.mark.parametrize("pose", [(12.0, 200.0, math.pi), (388.0, 200.0, 0.0),
                                  (200.0, 12.0, -math.pi / 2), (50.0, 388.0, math.pi / 2)])
def test_wall_hit_is_a_collision(pose):
    world = _world_at(TASKS["source"], Layout(), pose)
    result = world.step(3)
    assert (result.reward, result.terminated, result.outcome, result.collided_with) == (
        COLLISION_REWARD, True, "collision", "wall")


def test_collision_takes_precedence_over_goal():
    task = replace(TASKS["source"], goal_area=(0.0, 340.0, 400.0, 400.0))
    world = _world_at(task, Layout(), (200.0, 385.0, math.pi / 2))
    assert world.step(3).outcome == "collision"


def test_truncation_at_step_limit():
    task = replace(TASKS["source"], step_limit=5)
    world = _world_at(task, Layout(), (100.0, 100.0, 0.0))
    results = [world.step(a) for a in (0, 6, 0, 6, 0)]  # wiggles in place, hits nothing
    assert [r.truncated for r in results] == [False] * 4 + [True]
    assert results[-1].outcome == "timeout" and not results[-1].terminated
    assert all(r.reward == STEP_REWARD for r in results)
    with pytest.raises(RuntimeError):
        world.step(0)


def test_judge_is_pure():
    task = TASKS["source"]
    layout = Layout(np.array([[200.0, 200.0, 30.0]]))
    assert judge(task, layout, np.array([200.0, 170.0, 0.0]), 1).collided_with == "obstacle"
    assert collision(task, layout, 200.0, 100.0) is None


@pytest.mark.parametrize("name", sorted(TASKS))  # every shipped task, clutter too
def test_layouts_never_overlap_start_goal_or_each_other(name):
    task = TASKS[name]
    rng = np.random.default_rng(123)
    sx, sy, _ = task.start
    gx0, gy0, gx1, gy1 = task.goal_area
    for _ in range(500):
        obs = sample_layout(task, rng).obstacles
        assert obs.shape == (task.n_obstacles, 3)
        x0, y0, x1, y1 = task.obstacle_area
        assert np.all((obs[:, 0] >= x0) & (obs[:, 0] <= x1) & (obs[:, 1] >= y0) & (obs[:, 1] <= y1))
        for i, (cx, cy, r) in enumerate(obs):
            assert math.hypot(cx - sx, cy - sy) >= r + task.agent_radius + task.start_clearance
            nearest = (min(max(cx, gx0), gx1), min(max(cy, gy0), gy1))
            assert math.hypot(cx - nearest[0], cy - nearest[1]) >= r
            for cx2, cy2, r2 in obs[i + 1:]:
                assert math.hypot(cx - cx2, cy - cy2) >= r + r2


def test_source_area_is_small_and_target_area_wide():
    def area(t):
        x0, y0, x1, y1 = t.obstacle_area
        return (x1 - x0) * (y1 - y0)

    assert TASKS["source"].n_obstacles == 1 and TASKS["target"].n_obstacles == 2
    assert area(TASKS["target"]) > 10 * area(TASKS["source"])


def test_a_third_task_is_data_only():
    three = Task("three", n_obstacles=3, obstacle_area=(60.0, 110.0, 340.0, 290.0))
    world = World(three)
    world.reset(np.random.default_rng(0))
    assert world.layout.obstacles.shape == (3, 3)


def test_impossible_task_is_a_value_error():
    with pytest.raises(ValueError, match="cannot fit"):
        Task("crowded", n_obstacles=5, obstacle_area=(180.0, 180.0, 220.0, 220.0))
    with pytest.raises(ValueError, match="obstacle_area"):
        Task("outside", n_obstacles=1, obstacle_area=(300.0, 300.0, 500.0, 350.0))
    with pytest.raises(ValueError, match="n_obstacles"):
        Task("negative", n_obstacles=-1, obstacle_area=(100.0, 100.0, 200.0, 200.0))


def test_unknown_task_name():
    with pytest.raises(ValueError, match="'middle'"):
        get_task("middle")


def test_same_seed_same_layout_different_seeds_differ():
    task = TASKS["target"]
    a = sample_layout(task, np.random.default_rng(7))
    b = sample_layout(task, np.random.default_rng(7))
    c = sample_layout(task, np.random.default_rng(8))
    assert a == b and a != c


def _plan(world: World, horizon: int = 12) -> int:
    """A scripted look-ahead driver: the action whose short rollout ends nearest the goal safely."""
    from game.world import in_goal

    task = world.task
    gx, gy = (task.goal_area[0] + task.goal_area[2]) / 2, (task.goal_area[1] + task.goal_area[3]) / 2
    best, best_action = math.inf, 3
    for action in range(7):
        pose, safe, reached = world.pose, True, False
        for k in range(horizon):
            pose = step_pose(pose, action if k < 3 else 3)
            if collision(task, world.layout, pose[0], pose[1]):
                safe = False
                break
            if in_goal(task, pose[0], pose[1]):
                reached = True
                break
        score = math.hypot(pose[0] - gx, pose[1] - gy) - (1000 if reached else 0)
        if safe and score < best:
            best, best_action = score, action
    return best_action


@pytest.mark.parametrize("name", sorted(TASKS))  # every shipped task, clutter too
def test_every_layout_is_solvable_well_within_the_step_limit(name):
    """The step limit (300) leaves room: a scripted driver reaches the goal around the obstacles,
    looking 12 steps ahead or, where that drives it into a pocket (3 of 200 clutter layouts),
    6 (then 24, 3 and 18: crowd's fourteen obstacles). Every shipped task is checked, so a new
    one is too."""
    task = TASKS[name]
    rng = np.random.default_rng(0)
    lengths = []
    for _ in range(60):
        layout = sample_layout(task, rng)
        shortest = None
        for horizon in (12, 6, 24, 3, 18):  # the later ones only where the earlier fail
            if shortest is not None:
                break
            world = World(task)
            world.reset(rng, layout)
            while not world.done:
                result = world.step(_plan(world, horizon))
            if result.outcome == "goal":
                shortest = world.steps if shortest is None else min(shortest, world.steps)
        assert shortest is not None, f"{name}: no driver reached the goal on {layout}"
        lengths.append(shortest)
    assert max(lengths) * 3 <= task.step_limit


def test_a_layout_with_no_room_left_is_drawn_again_and_others_are_as_before(monkeypatch):
    """Placed one by one, a dense task's obstacles can leave no room for the rest (crowd: a
    training run met it about once in 12,000 resets): the layout is drawn again from the same
    stream. A first attempt that succeeds is the layout the stream always gave."""
    import game.world as world

    task = TASKS["crowd"]
    first = world._try_layout(task, np.random.default_rng(5), world._MAX_LAYOUT_TRIES)
    assert sample_layout(task, np.random.default_rng(5)) == first
    calls = []
    real = world._try_layout

    def stuck_once(task, rng, tries):  # type: ignore[no-untyped-def]
        calls.append(tries)
        if len(calls) == 1:
            rng.random(7)  # a stuck attempt consumes draws and gives nothing
            return None
        return real(task, rng, tries)

    monkeypatch.setattr(world, "_try_layout", stuck_once)
    rng = np.random.default_rng(5)
    again = sample_layout(task, rng)
    assert len(calls) == 2 and again is not None and len(again.obstacles) == task.n_obstacles
