"""Many episodes of one task stepped together, rays only: greedy evaluation in batches.

:class:`EpisodeBatch` holds M episodes that start together on given layouts and steps the live
ones with one action each, vectorised over the episodes. It is bit for bit the game of
:class:`game.env.CollisionAvoidanceEnv` with ``obs="rays"`` (``World.step``, ``judge`` and
``RayCaster.observe``): the same poses, outcomes, rewards and observation vectors, so a greedy
policy takes the same actions (tested against the env). How each part stays identical:

* Motion and the wall, obstacle and goal tests are float64 additions, multiplications,
  divisions, square roots and comparisons, done in the same order as the scalar code; these are
  correctly rounded IEEE operations, the same in numpy as in Python floats.
* Transcendental functions (cos, sin, atan2, hypot) are not: numpy's SIMD versions may differ
  from the C library's in the last bit. They are called per episode through ``math``, as the
  scalar code calls them (a few per episode and step). The heading's wrap (``math.remainder``)
  is exact, and so is :func:`wrap_angles`, its vectorised form.
* The obstacle test compares numpy's ``dx * dx`` against the scalar code's ``dx ** 2`` (the C
  library's ``pow``, within an ulp of it): a squared distance within 1e-9 (relative) of the
  squared contact distance is decided by the scalar ``collision`` itself.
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
)

# Relative distance to the contact distance within which the scalar test decides (see above).
_NEAR_CONTACT = 1e-9
_ACTION_TABLE = np.array(ACTIONS, dtype=np.float64)  # (v, ω) of each action, as step_pose has it
_TAU = 2 * math.pi  # exactly twice the float π
_HITS = (None, "wall", "obstacle")  # what world.collision returns, by code
_CLEAR, _WALL, _OBSTACLE = range(3)


@dataclass(frozen=True)
class BatchStep:
    """What one step of the live episodes produced, one entry per episode that was live."""

    episodes: np.ndarray  # (L,) int: which episodes (indices into the batch's layouts)
    rewards: np.ndarray  # (L,) float64
    outcomes: list[str | None]  # "goal", "collision", "timeout" or None (still running)
    collided_with: list[str | None]  # "wall" or "obstacle" on a collision, else None


class EpisodeBatch:
    """M episodes of ``task`` on ``layouts`` (one each), stepped together; module docstring.

    The state is held for the live episodes only, in ``live`` order (an ended episode's rows are
    dropped at once, so no step indexes past them); ``poses`` keeps each ended one's last pose.
    """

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
                           else np.zeros((0, 0, 3)))  # (L, K, 3)
        x, y, theta = self.task.start
        self.live = np.arange(m)  # the episodes still running, in index order
        self.x = np.full(m, float(x))
        self.y = np.full(m, float(y))
        self.theta = np.full(m, float(theta))
        self._cos = np.full(m, math.cos(float(theta)))  # math.cos of theta: motion and rays
        self._sin = np.full(m, math.sin(float(theta)))
        self.steps = 0
        self.poses: dict[int, np.ndarray] = {}  # episode -> its last (x, y, θ), once it ended

    def observe(self) -> np.ndarray:
        """The ray observations of the live episodes, (L, n_rays + 3) float32, live order."""
        return self.rays.observe_many(self.x, self.y, self.theta, self._cos, self._sin,
                                      self._obstacles)

    def step(self, actions: np.ndarray) -> BatchStep:
        """Step each live episode with its action (live order); the ended ones leave ``live``."""
        live = self.live
        actions = np.asarray(actions)
        if actions.shape != live.shape:
            raise ValueError(f"EpisodeBatch.step: {len(live)} live episodes, got actions of "
                             f"shape {actions.shape}")
        v, omega = _ACTION_TABLE[actions].T
        # World.step: move along the current heading, then turn (step_pose, same operations).
        x = self.x = self.x + v * self._cos
        y = self.y = self.y + v * self._sin
        self.theta = wrap_angles(self.theta + omega)
        listed = self.theta.tolist()
        self._cos = np.fromiter(map(math.cos, listed), np.float64, len(listed))
        self._sin = np.fromiter(map(math.sin, listed), np.float64, len(listed))
        self.steps += 1
        hit = self.collisions(x, y)
        goal_x0, goal_y0, goal_x1, goal_y1 = self.task.goal_area
        collided = hit != _CLEAR
        # judge's order: collision, then goal, then timeout
        goal = (goal_x0 <= x) & (x <= goal_x1) & (goal_y0 <= y) & (y <= goal_y1) & ~collided
        rewards = np.where(collided, COLLISION_REWARD, np.where(goal, GOAL_REWARD, STEP_REWARD))
        ended = (collided | goal) if self.steps < self.task.step_limit else np.ones_like(goal)
        outcomes: list[str | None] = [None] * len(live)
        collided_with: list[str | None] = [None] * len(live)
        if ended.any():
            for j in np.flatnonzero(ended).tolist():
                outcomes[j] = "collision" if collided[j] else "goal" if goal[j] else "timeout"
                collided_with[j] = _HITS[hit[j]]
                self.poses[int(live[j])] = np.array([x[j], y[j], self.theta[j]])
            going = ~ended
            self.live = live[going]
            self.x, self.y, self.theta = x[going], y[going], self.theta[going]
            self._cos, self._sin = self._cos[going], self._sin[going]
            self._obstacles = self._obstacles[going]
        return BatchStep(live, rewards, outcomes, collided_with)

    def collisions(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``world.collision`` of each live episode as its index in ``_HITS``, (L,) int."""
        r = self.task.agent_radius
        width, height = self.task.world_size
        wall = (x - r < 0) | (y - r < 0) | (x + r > width) | (y + r > height)
        obstacles = self._obstacles  # (L, K, 3)
        dx = obstacles[:, :, 0] - x[:, None]
        dy = obstacles[:, :, 1] - y[:, None]
        d2 = dx * dx + dy * dy
        contact = obstacles[:, :, 2] + r
        c2 = contact * contact
        out = np.where(wall, _WALL, np.where((d2 < c2).any(axis=1), _OBSTACLE, _CLEAR))
        near = (np.abs(d2 - c2) <= _NEAR_CONTACT * c2).any(axis=1) & ~wall
        for j in np.flatnonzero(near).tolist():  # next to contact: the scalar test decides
            what = collision(self.task, self.layouts[int(self.live[j])], float(x[j]),
                             float(y[j]))
            out[j] = _HITS.index(what)
        return out


def wrap_angles(theta: np.ndarray) -> np.ndarray:
    """``world.wrap_angle`` of each entry of ``theta`` (|theta| < 3π), the same bits.

    ``math.remainder(t, 2π)`` is t - 2π n with n the integer nearest t / 2π (ties to even),
    computed exactly. For |t| < 3π, n is 1 exactly when t > π (t = π is the tie, n = 0), -1 when
    t < -π; and then t ∓ 2π is exact (Sterbenz: t and 2π are within a factor 2). Then -π maps to π.
    """
    wrapped = np.where(theta > math.pi, theta - _TAU, np.where(theta < -math.pi, theta + _TAU,
                                                                theta))
    wrapped[wrapped == -math.pi] = math.pi
    return wrapped
