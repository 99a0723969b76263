"""The pictures: the only module of the project that imports pygame.

One scene, two outputs:

* :meth:`Renderer.observation_frame` draws the scene straight onto an 84×84 8-bit surface whose
  palette is the identity gray ramp, so the pixel values *are* the gray levels and no colour
  conversion or downscaling runs on the hot path (drawing at 400×400 and downscaling is ~10× slower).
* :meth:`Renderer.rgb_frame` draws the same scene in colour at full size (the window's size times
  ``scale``) for videos and ``render_mode="rgb_array"``.

Colours (RGB; the observation uses each colour's ITU-R BT.601 luma)

    ========== =============== =====
    thing      RGB             gray
    ========== =============== =====
    background (0, 0, 0)         0
    obstacle   (220, 30, 30)    87
    agent      (40, 220, 40)   146
    goal       (255, 165, 0)   173
    heading    (255, 255, 255) 255
    ========== =============== =====

The agent is a green disk with a white heading mark: a line from its centre to just past its rim,
so a single frame shows where it points. pygame runs headless (SDL's dummy video driver), with no
display, audio or font module initialised, and without its import banner.
"""

from __future__ import annotations

import math
import os

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402  (the environment above must be set first)

from game.world import Layout, Task  # noqa: E402

OBS_SIZE = 84

BACKGROUND = (0, 0, 0)
OBSTACLE = (220, 30, 30)
AGENT = (40, 220, 40)
GOAL = (255, 165, 0)
HEADING = (255, 255, 255)


def luma(rgb: tuple[int, int, int]) -> int:
    """The gray level of ``rgb`` (ITU-R BT.601)."""
    r, g, b = rgb
    return int(round(0.299 * r + 0.587 * g + 0.114 * b))


class Renderer:
    """Draws one task's scenes; keeps its surfaces between frames."""

    def __init__(self, task: Task, scale: float = 1.0) -> None:
        if scale <= 0:
            raise ValueError(f"render scale must be > 0, got {scale}")
        self.task = task
        width, height = task.world_size
        self.rgb_size = (max(1, round(width * scale)), max(1, round(height * scale)))
        self._obs = pygame.Surface((OBS_SIZE, OBS_SIZE), depth=8)
        self._obs.set_palette([(i, i, i) for i in range(256)])
        # The static part of the observation (goal, obstacles) is drawn once per layout and blitted.
        self._obs_background = self._obs.copy()
        self._obs_layout: Layout | None = None
        self._rgb = pygame.Surface(self.rgb_size, depth=24)
        self._gray = {name: luma(rgb) for name, rgb in
                      (("bg", BACKGROUND), ("obstacle", OBSTACLE), ("agent", AGENT),
                       ("goal", GOAL), ("heading", HEADING))}

    # ---------------------------------------------------------------- drawing, shared by both
    def _draw_static(self, surface: pygame.Surface, size: tuple[int, int], layout: Layout,
                     colours: dict[str, object]) -> None:
        sx, sy = size[0] / self.task.world_size[0], size[1] / self.task.world_size[1]
        surface.fill(colours["bg"])
        gx0, gy0, gx1, gy1 = self.task.goal_area
        top = size[1] - gy1 * sy  # y points up in the world, down on the surface
        pygame.draw.rect(surface, colours["goal"],
                         pygame.Rect(round(gx0 * sx), round(top),
                                     max(1, round((gx1 - gx0) * sx)), max(1, round((gy1 - gy0) * sy))))
        for cx, cy, r in layout.obstacles:
            pygame.draw.circle(surface, colours["obstacle"],
                               (cx * sx, size[1] - cy * sy), max(1.0, r * min(sx, sy)))

    def _draw_agent(self, surface: pygame.Surface, size: tuple[int, int], pose: np.ndarray,
                    colours: dict[str, object]) -> None:
        sx, sy = size[0] / self.task.world_size[0], size[1] / self.task.world_size[1]
        s = min(sx, sy)
        x, y, theta = float(pose[0]), float(pose[1]), float(pose[2])
        centre = (x * sx, size[1] - y * sy)
        radius = max(1.5, self.task.agent_radius * s)
        pygame.draw.circle(surface, colours["agent"], centre, radius)
        # The heading mark reaches past the rim so it shows even at 84 px (agent radius ~2 px).
        reach = radius + max(2.0, 0.6 * radius)
        tip = (centre[0] + reach * math.cos(theta), centre[1] - reach * math.sin(theta))
        pygame.draw.line(surface, colours["heading"], centre, tip, max(1, round(0.25 * radius)))

    # ---------------------------------------------------------------- the two outputs
    def observation_frame(self, pose: np.ndarray, layout: Layout) -> np.ndarray:
        """The 84×84 grayscale uint8 frame, rows top to bottom."""
        if layout is not self._obs_layout:
            self._draw_static(self._obs_background, (OBS_SIZE, OBS_SIZE), layout, self._gray)
            self._obs_layout = layout
        self._obs.blit(self._obs_background, (0, 0))
        self._draw_agent(self._obs, (OBS_SIZE, OBS_SIZE), pose, self._gray)
        # surfarray is indexed (x, y); the observation is (row, column).
        return pygame.surfarray.array2d(self._obs).T.astype(np.uint8, order="C")

    def rgb_frame(self, pose: np.ndarray, layout: Layout) -> np.ndarray:
        """The full-size colour frame, (height, width, 3) uint8."""
        colours = {"bg": BACKGROUND, "obstacle": OBSTACLE, "agent": AGENT, "goal": GOAL,
                   "heading": HEADING}
        self._draw_static(self._rgb, self.rgb_size, layout, colours)
        self._draw_agent(self._rgb, self.rgb_size, pose, colours)
        return np.ascontiguousarray(pygame.surfarray.array3d(self._rgb).transpose(1, 0, 2))
