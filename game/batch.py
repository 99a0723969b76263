"""Many episodes of one task stepped together, rays only: greedy evaluation in batches.

:class:`EpisodeBatch` holds M episodes that start together on given layouts and steps the live
ones with one action each, vectorised over the episodes. It is bit for bit the game of
:class:`game.env.CollisionAvoidanceEnv` with ``obs="rays"`` (``World.step``, ``judge`` and
``RayCaster.observe``): the same poses, outcomes, rewards and observation vectors, so a greedy
policy takes the same actions (tested against the env). How each part stays identical:

* Motion and the wall, obstacle and goal tests are float64 additions, multiplications,
  divisions, square roots and comparisons, done in the same order as the scalar code; these are
  correctly rounded IEEE operations, the same in numpy as in Python floats.
* Transcendental functions (cos, sin, atan2, hypot, remainder) are not: numpy's SIMD versions may
  differ from the C library's in the last bit. They are called per episode through ``math``,
  as the scalar code calls them (a few per episode and step).
* The obstacle test compares numpy's ``dx * dx`` against the scalar code's ``dx ** 2`` (the C
  library's ``pow``, within an ulp of it): a distance within 1e-9 of the contact distance is
  decided by the scalar ``collision`` itself.
* The ray cast is ``RayCaster.observe_many`` (its docstring says why it equals ``observe``).

Only the observations the policy acts on are made: a finished episode's last observation is not
(``play_episodes`` drops it too). The step count is shared: every episode started at step 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from game.rays import DEFAULT_N_RAYS, RayCaster
from game.world import (
    ACTIONS, COLLISION_REWARD, GOAL_REWARD, STEP_REWARD, Layout, Task, collision, get_task,
    wrap_angle,
)

# Relative distance to the contact distance within which the scalar test decides (see above).
_NEAR_CONTACT = 1e-9
_ACTION_TABLE = np.array(ACTIONS, dtype=np.float64)  # (v, ω) of each action, as step_pose has it


@dataclass(frozen=True)
class BatchStep:
    """What one step of the live episodes produced, one entry per episode that was live."""

    episodes: np.ndarray  # (L,) int: which episodes (indices into the batch's layouts)
    rewards: np.ndarray  # (L,) float64
    outcomes: list[str | None]  # "goal", "collision", "timeout" or None (still running)
    collided_with: list[str | None]  # "wall" or "obstacle" on a collision, else None


class EpisodeBatch:
    """M episodes of ``task`` on ``layouts`` (one each), stepped together; module docstring."""

    def __init__(self, task: str | Task, layouts: Sequence[Layout],
                 n_rays: int = DEFAULT_N_RAYS) -> None:
        self.task = get_task(task)
        self.layouts = list(layouts)
        counts = {len(layout.obstacles) for layout in self.layouts}
        if len(counts) > 1:
            raise ValueError(f"EpisodeBatch: layouts must have equal obstacle counts, got {counts}")
        self.rays = RayCaster(self.task, n_rays)
        m = len(self.layouts)
        self._obstacles = (np.stack([layout.obstacles for layout in self.layouts]) if m
                           else np.zeros((0, 0, 3)))  # (M, K, 3)
        x, y, theta = self.task.start
        self.live = np.arange(m)  # the episodes still running, in index order
        self.x = np.full(m, float(x))
        self.y = np.full(m, float(y))
        self.theta = [float(theta)] * m  # Python floats: the math functions take them one by one
        self._cos = [math.cos(float(theta))] * m
        self._sin = [math.sin(float(theta))] * m
        self.steps = 0

    def pose(self, episode: int) -> np.ndarray:
        """Episode ``episode``'s (x, y, θ) now, as ``World.pose`` holds it."""
        return np.array([self.x[episode], self.y[episode], self.theta[episode]], dtype=np.float64)

    def observe(self) -> np.ndarray:
        """The ray observations of the live episodes, (L, n_rays + 3) float32, live order."""
        live = self.live
        return self.rays.observe_many(self.x[live], self.y[live],
                                      [self.theta[i] for i in live],
                                      [self._cos[i] for i in live], [self._sin[i] for i in live],
                                      self._obstacles[live])

    def step(self, actions: np.ndarray) -> BatchStep:
        """Step each live episode with its action (live order); the ended ones leave ``live``."""
        live = self.live
        actions = np.asarray(actions)
        if actions.shape != live.shape:
            raise ValueError(f"EpisodeBatch.step: {len(live)} live episodes, got actions of "
                             f"shape {actions.shape}")
        v, omega = _ACTION_TABLE[actions, 0], _ACTION_TABLE[actions, 1]
        # World.step: move along the current heading, then turn (step_pose, same operations).
        x = self.x[live] + v * np.array([self._cos[i] for i in live])
        y = self.y[live] + v * np.array([self._sin[i] for i in live])
        thetas = (np.array([self.theta[i] for i in live]) + omega).tolist()
        for i, t in zip(live.tolist(), thetas):
            t = wrap_angle(t)
            self.theta[i], self._cos[i], self._sin[i] = t, math.cos(t), math.sin(t)
        self.x[live], self.y[live] = x, y
        self.steps += 1
        hit = self._collisions(live, x, y)
        goal_x0, goal_y0, goal_x1, goal_y1 = self.task.goal_area
        goal = (goal_x0 <= x) & (x <= goal_x1) & (goal_y0 <= y) & (y <= goal_y1)
        outcomes: list[str | None] = []
        collided: list[str | None] = []
        rewards = np.full(len(live), STEP_REWARD)
        timeout = self.steps >= self.task.step_limit
        for j, (what, in_goal) in enumerate(zip(hit, goal.tolist())):
            if what is not None:  # judge's order: collision, then goal, then timeout
                outcomes.append("collision")
                rewards[j] = COLLISION_REWARD
            elif in_goal:
                outcomes.append("goal")
                rewards[j] = GOAL_REWARD
            else:
                outcomes.append("timeout" if timeout else None)
            collided.append(what)
        self.live = live[np.array([o is None for o in outcomes], dtype=bool)]
        return BatchStep(live, rewards, outcomes, collided)

    def _collisions(self, live: np.ndarray, x: np.ndarray, y: np.ndarray) -> list[str | None]:
        """``world.collision`` of each live episode: "wall", "obstacle" or None."""
        r = self.task.agent_radius
        width, height = self.task.world_size
        wall = (x - r < 0) | (y - r < 0) | (x + r > width) | (y + r > height)
        obstacles = self._obstacles[live]  # (L, K, 3)
        dx = obstacles[:, :, 0] - x[:, None]
        dy = obstacles[:, :, 1] - y[:, None]
        d2 = dx * dx + dy * dy
        contact = obstacles[:, :, 2] + r
        c2 = contact * contact
        hit = (d2 < c2).any(axis=1)
        near = (np.abs(d2 - c2) <= _NEAR_CONTACT * c2).any(axis=1) & ~wall
        out: list[str | None] = ["wall" if w else "obstacle" if h else None
                                 for w, h in zip(wall.tolist(), hit.tolist())]
        for j in np.flatnonzero(near).tolist():  # next to contact: the scalar test decides
            out[j] = collision(self.task, self.layouts[int(live[j])], float(x[j]), float(y[j]))
        return out
