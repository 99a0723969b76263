"""The ray observation: range readings around the agent plus the goal's bearing and distance.

Layout of the float32 vector (length ``n_rays + 3``)

    ============================ ========================================================
    index                         value
    ============================ ========================================================
    0 .. n_rays-1                 distance from the agent's centre along ray i to the
                                  nearest obstacle surface or wall, divided by
                                  ``max_range`` and clipped to [0, 1] (1 = nothing in range)
    n_rays                        sin of the goal's bearing relative to the heading
    n_rays + 1                    cos of that bearing
    n_rays + 2                    distance from the agent's centre to the goal rectangle's
                                  centre, divided by the window's diagonal, in [0, 1]
    ============================ ========================================================

Ray i points at the heading plus ``2π i / n_rays`` (ray 0 straight ahead, counter-clockwise).
The shape depends only on ``n_rays``, never on the task, so an expert trained on the source task
can act on the target task.
"""

from __future__ import annotations

import math
import operator

import numpy as np

from game.world import Layout, Task

DEFAULT_N_RAYS = 24


def ray_dim(n_rays: int) -> int:
    """Length of the ray observation vector."""
    return n_rays + 3


class RayCaster:
    """Casts ``n_rays`` rays for one task; precomputes what does not change between frames."""

    def __init__(self, task: Task, n_rays: int = DEFAULT_N_RAYS, max_range: float | None = None):
        if not 4 <= n_rays <= 256:
            raise ValueError(f"n_rays must be in 4..256, got {n_rays}")
        self.task = task
        self.n_rays = n_rays
        width, height = task.world_size
        self.diagonal = math.hypot(width, height)
        self.max_range = float(max_range) if max_range is not None else self.diagonal
        if self.max_range <= 0:
            raise ValueError(f"max_range must be > 0, got {max_range}")
        offsets = 2 * np.pi * np.arange(n_rays) / n_rays
        self._base = np.stack([np.cos(offsets), np.sin(offsets)], axis=1)  # (n_rays, 2), θ = 0
        self._base_list = [tuple(map(float, row)) for row in self._base]
        gx0, gy0, gx1, gy1 = task.goal_area
        self._goal = ((gx0 + gx1) / 2, (gy0 + gy1) / 2)
        self._out = np.empty(ray_dim(n_rays), dtype=np.float32)

    def distances(self, pose: np.ndarray, layout: Layout) -> np.ndarray:
        """Raw distances [px] along each ray to the nearest obstacle surface or wall."""
        x, y, theta = float(pose[0]), float(pose[1]), float(pose[2])
        c, s = math.cos(theta), math.sin(theta)
        dirs = self._base @ np.array(((c, s), (-s, c)))  # the base directions rotated by θ
        width, height = self.task.world_size
        # Walls (slab method): the exit distance from the box [0, W] x [0, H]. The agent's centre
        # is inside the window while an episode runs, so the exit distance is >= 0. A direction
        # component of exactly 0 gives ±inf on that axis, which max/min then handle.
        with np.errstate(divide="ignore", invalid="ignore"):
            slabs = np.array(((-x, -y), (width - x, height - y)))[:, None, :] / dirs
        best = slabs.max(axis=0).min(axis=1)
        # Obstacles: only the few rays inside an obstacle's angular extent can hit it, so each
        # obstacle is intersected in plain Python over that window (cheaper than a full matrix).
        n = self.n_rays
        step = 2 * math.pi / n
        for cx, cy, r in layout.obstacles.tolist():
            ox, oy = cx - x, cy - y
            d2 = ox * ox + oy * oy
            r2 = r * r
            if d2 <= r2:  # inside the obstacle: only at a collision; report contact
                best[:] = 0.0
                break
            dist = math.sqrt(d2)
            half = math.asin(r / dist)
            centre = (math.atan2(oy, ox) - theta) / step
            for k in range(math.floor(centre - half / step), math.ceil(centre + half / step) + 1):
                i = k % n
                # Ray p + t u meets the circle at t = b - sqrt(b^2 - (|c - p|^2 - r^2)), b = u·(c - p).
                ux, uy = self._base_list[i]
                ux, uy = ux * c - uy * s, ux * s + uy * c
                b = ux * ox + uy * oy
                disc = b * b - d2 + r2
                if disc >= 0 and b > 0:
                    t = b - math.sqrt(disc)
                    if t < best[i]:
                        best[i] = t
        return best

    def observe(self, pose: np.ndarray, layout: Layout) -> np.ndarray:
        """The normalised float32 observation vector (module docstring)."""
        out = self._out
        n = self.n_rays
        out[:n] = np.minimum(self.distances(pose, layout) / self.max_range, 1.0)
        x, y, theta = float(pose[0]), float(pose[1]), float(pose[2])
        gx, gy = self._goal[0] - x, self._goal[1] - y
        bearing = math.atan2(gy, gx) - theta
        out[n] = math.sin(bearing)
        out[n + 1] = math.cos(bearing)
        out[n + 2] = min(math.hypot(gx, gy) / self.diagonal, 1.0)
        return out.copy()

    def observe_many(self, x: np.ndarray, y: np.ndarray, theta: np.ndarray, cos: np.ndarray,
                     sin: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """``observe`` of L poses at once: x, y, theta (L,) float64, the headings' ``math.cos``
        and ``math.sin`` (L,), obstacles (L, K, 3) -> (L, n_rays + 3) float32.

        Row for row the same bits as ``observe`` wherever the agent's disk is clear of every
        obstacle (every pose an episode acts from; at a contact, the last pose, it may differ).
        The walls take one ``self._base @ rotation`` per pose (a stacked matmul: the same BLAS
        call as ``distances`` makes), then the same divisions. The obstacles are intersected
        with every ray instead of the few in ``distances``' angular window, with its operations
        in its order. A ray outside that window is at least one ray step (2π / n_rays) past the
        tangent, so it cannot hit: its b·b - d² + r² is at most -d² sin²(step) (>= 6e-4 d² for
        n_rays <= 256), or past a right angle its b <= 0 and its d² - r² >= (r + agent radius)²
        - r²; rounding moves these by a few ulps of d² (~1e-16 d²). The trigonometry stays with
        ``math``, as in ``observe``.
        """
        n = self.n_rays
        count = len(x)
        rotation = np.stack((cos, sin, -sin, cos), axis=1).reshape(count, 2, 2)  # C order
        dirs = np.matmul(self._base, rotation)  # (L, n, 2)
        width, height = self.task.world_size
        dx, dy = dirs[:, :, 0], dirs[:, :, 1]
        with np.errstate(divide="ignore", invalid="ignore"):  # the slabs of distances, per axis
            best = np.minimum(np.maximum((-x)[:, None] / dx, (width - x)[:, None] / dx),
                              np.maximum((-y)[:, None] / dy, (height - y)[:, None] / dy))  # (L, n)
        if obstacles.shape[1]:
            ox = obstacles[:, :, 0] - x[:, None]  # (L, K)
            oy = obstacles[:, :, 1] - y[:, None]
            d2 = ox * ox + oy * oy
            r2 = obstacles[:, :, 2] * obstacles[:, :, 2]
            bx, by = self._base[:, 0], self._base[:, 1]
            ux = bx * cos[:, None] - by * sin[:, None]  # (L, n): ux c - uy s, as distances
            uy = bx * sin[:, None] + by * cos[:, None]
            b = ux[:, None, :] * ox[:, :, None] + uy[:, None, :] * oy[:, :, None]  # (L, K, n)
            disc = b * b - d2[:, :, None] + r2[:, :, None]
            hit = (disc >= 0) & (b > 0)
            t = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), np.inf)
            best = np.minimum(best, t.min(axis=1))
            best[(d2 <= r2).any(axis=1)] = 0.0  # inside an obstacle: contact, as distances
        out = np.empty((count, n + 3), dtype=np.float32)
        out[:, :n] = np.minimum(best / self.max_range, 1.0)
        goal_x, goal_y = self._goal
        gx, gy = (goal_x - x).tolist(), (goal_y - y).tolist()
        bearing = list(map(operator.sub, map(math.atan2, gy, gx), theta.tolist()))
        diagonal = self.diagonal
        out[:, n:] = np.array([list(map(math.sin, bearing)), list(map(math.cos, bearing)),
                               [min(h / diagonal, 1.0) for h in map(math.hypot, gx, gy)]]).T
        return out
