"""The Gymnasium environment: registration, check_env, determinism, pictures, rays, bad input."""

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import game
from game.env import CollisionAvoidanceEnv, observation_shape
from game.render import AGENT, BACKGROUND, GOAL, HEADING, OBSTACLE, Renderer, luma
from game.world import TASKS, Layout

MODES = [("source", "pixels"), ("source", "rays"), ("target", "pixels"), ("target", "rays")]


@pytest.mark.parametrize("task,obs", MODES)
def test_check_env_passes(task, obs):
    env = gym.make(game.ENV_ID, task=task, obs=obs, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)


@pytest.mark.parametrize("task,obs", MODES)
def test_spaces_and_shapes(task, obs):
    env = gym.make(game.ENV_ID, task=task, obs=obs)
    observation, info = env.reset(seed=0)
    assert observation.shape == observation_shape(obs) == env.observation_space.shape
    assert observation.dtype == (np.uint8 if obs == "pixels" else np.float32)
    assert env.observation_space.contains(observation)
    assert env.action_space.n == 7
    assert info["outcome"] is None


def _rollout(env, seed, steps=150):
    rng = np.random.default_rng(seed)
    observations, infos = [], []
    observation, _ = env.reset(seed=seed)
    observations.append(observation)
    for _ in range(steps):
        observation, reward, terminated, truncated, info = env.step(int(rng.integers(7)))
        observations.append(observation)
        infos.append((reward, terminated, truncated, info["outcome"]))
        if terminated or truncated:
            observation, _ = env.reset()
            observations.append(observation)
    return np.stack(observations), infos


@pytest.mark.parametrize("task,obs", MODES)
def test_same_seed_same_episodes_different_seed_differs(task, obs):
    a, ia = _rollout(CollisionAvoidanceEnv(task, obs), seed=5)
    b, ib = _rollout(CollisionAvoidanceEnv(task, obs), seed=5)
    c, _ = _rollout(CollisionAvoidanceEnv(task, obs), seed=6)
    assert np.array_equal(a, b) and ia == ib
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_reset_seed_fixes_the_layout():
    env = CollisionAvoidanceEnv("target", "rays")
    env.reset(seed=11)
    first = env.layout
    env.reset(seed=12)
    env.reset(seed=11)
    assert env.layout == first


def test_info_reports_the_outcome():
    env = CollisionAvoidanceEnv("source", "rays")
    env.reset(seed=0)
    outcomes = set()
    for episode in range(40):
        done = False
        while not done:
            _, reward, terminated, truncated, info = env.step(episode % 7)
            done = terminated or truncated
        outcomes.add(info["outcome"])
        assert (reward == -900) == (info["outcome"] == "collision")
        env.reset()
    assert outcomes <= {"goal", "collision", "timeout"} and "collision" in outcomes


def test_pixel_frame_stack_shifts_and_starts_repeated():
    env = CollisionAvoidanceEnv("source", "pixels")
    first, _ = env.reset(seed=0)
    assert all(np.array_equal(first[0], first[i]) for i in range(4))
    second, *_ = env.step(3)
    assert np.array_equal(second[:3], first[1:]) and not np.array_equal(second[3], first[3])
    assert np.array_equal(env.last_frame, second[3])


# ------------------------------------------------------------------------------- pictures
LAYOUT = Layout(np.array([[100.0, 200.0, 30.0]]))
POSE = np.array([300.0, 100.0, 0.0])  # heading +x (to the right on screen)


def _to_rows(x, y, size, world=400.0):
    """World (x, y up) to (row, column) of an image of ``size`` pixels."""
    s = size / world
    return int((world - y) * s), int(x * s)


@pytest.mark.parametrize("scale", [1.0, 1.5])
def test_rgb_frame_colours_at_known_points(scale):
    renderer = Renderer(TASKS["source"], scale)
    frame = renderer.rgb_frame(POSE, LAYOUT)
    size = round(400 * scale)
    assert frame.shape == (size, size, 3) and frame.dtype == np.uint8
    at = lambda x, y: tuple(frame[_to_rows(x, y, size)])  # noqa: E731
    assert at(100, 200) == OBSTACLE
    assert at(200, 362) == GOAL
    assert at(300, 95) == AGENT  # just below the centre: clear of the heading mark
    assert at(300 + 12, 100) == HEADING  # the mark reaches past the rim (radius 10) ahead
    assert at(300 - 12, 100) == BACKGROUND  # and nothing sticks out behind
    assert at(20, 20) == BACKGROUND


def test_observation_frame_gray_levels_at_known_points():
    frame = Renderer(TASKS["source"]).observation_frame(POSE, LAYOUT)
    assert frame.shape == (84, 84) and frame.dtype == np.uint8
    at = lambda x, y: int(frame[_to_rows(x, y, 84)])  # noqa: E731
    assert at(100, 200) == luma(OBSTACLE)
    assert at(200, 362) == luma(GOAL)
    assert at(20, 20) == luma(BACKGROUND)
    agent = frame[_to_rows(300, 100, 84)[0] - 3:_to_rows(300, 100, 84)[0] + 4,
                  _to_rows(300, 100, 84)[1] - 3:_to_rows(300, 100, 84)[1] + 4]
    assert luma(AGENT) in agent and luma(HEADING) in agent
    # The heading mark shows the direction: more mark pixels right of the centre than left.
    row, col = _to_rows(300, 100, 84)
    marks = np.argwhere(frame == luma(HEADING))
    assert (marks[:, 1] > col).sum() > (marks[:, 1] < col).sum()


def test_gray_levels_are_distinct():
    levels = [luma(c) for c in (BACKGROUND, OBSTACLE, AGENT, GOAL, HEADING)]
    assert len(set(levels)) == 5 and min(np.diff(sorted(levels))) >= 20


def test_render_returns_the_current_scene():
    env = CollisionAvoidanceEnv("source", "rays", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 400, 3)
    assert (frame == np.array(OBSTACLE, np.uint8)).all(axis=2).sum() > 2000  # ~ π 30²
    assert CollisionAvoidanceEnv("source", "rays").render() is None


# ------------------------------------------------------------------------------- rays
def test_rays_against_hand_computed_distances():
    env = CollisionAvoidanceEnv("source", "rays", n_rays=4)  # rays ahead, left, behind, right
    env.reset(seed=0, options={"layout": Layout(np.array([[200.0, 200.0, 30.0]]))})
    env.world.pose = np.array([200.0, 100.0, math.pi / 2])  # facing the obstacle (up)
    rays = env._rays
    d = rays.distances(env.world.pose, env.layout)
    # ahead: obstacle surface at y = 170 → 70; left (-x): wall at 200; behind: 100; right: 200.
    np.testing.assert_allclose(d, [70.0, 200.0, 100.0, 200.0], atol=1e-9)
    obs = rays.observe(env.world.pose, env.layout)
    diag = math.hypot(400, 400)
    np.testing.assert_allclose(obs[:4], np.array([70, 200, 100, 200]) / diag, rtol=1e-6)
    # The goal's centre (200, 362.5) is straight ahead: bearing 0.
    np.testing.assert_allclose(obs[4:], [0.0, 1.0, 262.5 / diag], atol=1e-6)


def test_ray_grazing_and_diagonal():
    env = CollisionAvoidanceEnv("source", "rays", n_rays=8)
    layout = Layout(np.array([[300.0, 300.0, 50.0]]))
    env.reset(seed=0, options={"layout": layout})
    d = env._rays.distances(np.array([100.0, 100.0, 0.0]), layout)
    # Ray 1 points at 45°, through the obstacle's centre: 200√2 - 50.
    assert d[1] == pytest.approx(200 * math.sqrt(2) - 50)
    assert d[0] == pytest.approx(300.0)  # +x to the right wall
    assert d[2] == pytest.approx(300.0)  # +y to the top wall
    assert d[5] == pytest.approx(100 * math.sqrt(2))  # 225° into the corner


def test_ray_shape_is_task_independent():
    assert CollisionAvoidanceEnv("source", "rays").observation_space.shape == \
        CollisionAvoidanceEnv("target", "rays").observation_space.shape == (27,)


# ------------------------------------------------------------------------------- bad input
def test_bad_inputs_are_value_errors_naming_the_value():
    with pytest.raises(ValueError, match="'sonar'"):
        CollisionAvoidanceEnv("source", "sonar")
    with pytest.raises(ValueError, match="'middle'"):
        CollisionAvoidanceEnv("middle", "rays")
    env = CollisionAvoidanceEnv("source", "rays")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="7"):
        env.step(7)
    with pytest.raises(ValueError, match="-1"):
        env.step(-1)
    with pytest.raises(ValueError, match="n_rays"):
        CollisionAvoidanceEnv("source", "rays", n_rays=1)


def test_rays_game_does_not_load_pygame_or_torch():
    code = ("import sys, gymnasium as gym, game; e = gym.make('CollisionAvoidance-v0', obs='rays');"
            "e.reset(seed=0); e.step(3); print('pygame' in sys.modules, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=str(__import__('pathlib').Path(__file__).resolve().parents[1]))
    assert out.stdout.split() == ["False", "False"]


def test_pixels_print_no_banner_and_no_audio_noise():
    code = ("import gymnasium as gym, game; e = gym.make('CollisionAvoidance-v0', obs='pixels');"
            "e.reset(seed=0); e.step(3)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=str(__import__('pathlib').Path(__file__).resolve().parents[1]),
                         env={k: v for k, v in __import__('os').environ.items()
                              if k not in ("SDL_VIDEODRIVER", "SDL_AUDIODRIVER",
                                           "PYGAME_HIDE_SUPPORT_PROMPT")})
    assert out.stdout == "" and out.stderr == ""
