"""``CollisionAvoidance-v0``: the paper's game as a Gymnasium environment.

Actions
    ``Discrete(7)``: the seven (v, ω) pairs of Table 1 (see :mod:`game.world`).

Observation (``obs``)
    * ``"pixels"`` (default, paper-faithful): ``Box(0, 255, (4, 84, 84), uint8)``, the last four
      84×84 grayscale frames, oldest first (channels first, as a DQN convolution takes them). On
      reset the first frame is repeated four times.
    * ``"rays"``: ``Box(-1, 1, (n_rays + 3,), float32)``, range readings and the goal's bearing
      and distance (see :mod:`game.rays`); the shape is the same for every task.

Reward
    +200 on reaching the goal, -900 on hitting an obstacle or a wall, -1 otherwise.

Episode end
    Terminated on goal or collision; truncated at the task's ``step_limit`` (default 300 frames).
    ``info["outcome"]`` is ``"goal"``, ``"collision"`` or ``"timeout"`` on the last step and None
    before; ``info["collided_with"]`` is ``"wall"`` or ``"obstacle"`` on a collision.

Arguments
    ``task``: ``"source"`` (one obstacle, small area), ``"target"`` (two obstacles, wide area) or a
    :class:`game.world.Task`. ``obs``: ``"pixels"`` or ``"rays"``. ``render_mode``: None or
    ``"rgb_array"`` (full-size colour frames, ``render_scale`` × the 400×400 window).
    ``n_rays``: rays for ``obs="rays"`` (default 24).

``reset(seed=s)`` re-seeds the layout generator, so the same seed gives the same layout;
``reset(options={"layout": Layout})`` plays a given layout again (used to re-simulate recordings).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from game.rays import DEFAULT_N_RAYS, RayCaster, ray_dim
from game.world import N_ACTIONS, Layout, Task, World, check_action, get_task
from protocol.messages import OBS_MODES

FRAME_STACK = 4


def observation_shape(obs: str, n_rays: int = DEFAULT_N_RAYS) -> tuple[int, ...]:
    """The observation's shape for an observation mode (what the network takes)."""
    check_obs_mode(obs)
    return (FRAME_STACK, 84, 84) if obs == "pixels" else (ray_dim(n_rays),)


def check_obs_mode(obs: str) -> str:
    if obs not in OBS_MODES:
        raise ValueError(f"unknown observation mode {obs!r}; known modes: {', '.join(OBS_MODES)}")
    return obs


class CollisionAvoidanceEnv(gym.Env[np.ndarray, np.int64]):
    """The collision-avoidance game (module docstring is the spec)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: str | Task = "source", obs: str = "pixels",
                 render_mode: str | None = None, n_rays: int = DEFAULT_N_RAYS,
                 render_scale: float = 1.0) -> None:
        self.task = get_task(task)
        self.obs_mode = check_obs_mode(obs)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r}; use None or 'rgb_array'")
        self.render_mode = render_mode
        self.world = World(self.task)
        self.action_space = spaces.Discrete(N_ACTIONS)
        if self.obs_mode == "pixels":
            self.observation_space = spaces.Box(0, 255, observation_shape("pixels"), np.uint8)
            self._stack = np.zeros(observation_shape("pixels"), dtype=np.uint8)
            self._rays: RayCaster | None = None
        else:
            self._rays = RayCaster(self.task, n_rays)
            self.observation_space = spaces.Box(-1.0, 1.0, (ray_dim(n_rays),), np.float32)
        # pygame is imported only when pictures are needed: a rays-only game never loads it.
        self._renderer = None
        if self.obs_mode == "pixels" or render_mode == "rgb_array":
            from game.render import Renderer

            self._renderer = Renderer(self.task, render_scale)
        self._layout_rng = np.random.default_rng()

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._layout_rng = np.random.default_rng(seed)
        layout = (options or {}).get("layout")
        if layout is not None and not isinstance(layout, Layout):
            raise ValueError(f"options['layout'] must be a game.world.Layout, got {type(layout)}")
        self.world.reset(self._layout_rng, layout)
        if self.obs_mode == "pixels":
            self._stack[:] = self._frame()  # the first frame, repeated FRAME_STACK times
        return self._observation(), self._info(None, None)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        result = self.world.step(check_action(action))
        if self.obs_mode == "pixels":
            self._stack[:-1] = self._stack[1:]
            self._stack[-1] = self._frame()
        info = self._info(result.outcome, result.collided_with)
        return self._observation(), result.reward, result.terminated, result.truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        assert self._renderer is not None
        return self._renderer.rgb_frame(self.world.pose, self.world.layout)

    # ------------------------------------------------------------------ helpers
    @property
    def layout(self) -> Layout:
        """The current episode's obstacles."""
        return self.world.layout

    @property
    def last_frame(self) -> np.ndarray:
        """The newest single frame of the observation (what a transition carries on the wire)."""
        return self._stack[-1] if self.obs_mode == "pixels" else self._observation()

    def _frame(self) -> np.ndarray:
        assert self._renderer is not None
        return self._renderer.observation_frame(self.world.pose, self.world.layout)

    def _observation(self) -> np.ndarray:
        if self.obs_mode == "pixels":
            return self._stack.copy()
        assert self._rays is not None
        return self._rays.observe(self.world.pose, self.world.layout)

    def _info(self, outcome: str | None, collided_with: str | None) -> dict[str, Any]:
        return {"outcome": outcome, "collided_with": collided_with, "steps": self.world.steps,
                "pose": self.world.pose.copy()}
