"""Watching an episode: a re-simulated recording drawn frame by frame and written as MP4 or GIF.

Frames (:func:`render_frames`)
    One frame per step t = 0 .. N-1 showing the state in which action t was chosen, then the
    final state held for ``hold_seconds`` with the outcome written large on a dark band (moved
    off the agent): ``N + round(hold_seconds * fps)`` frames in all. The scene is
    :class:`game.render.Renderer`'s full-size colour picture (window size × ``scale``, ``scale``
    >= 1 so it is at least 400 × 400): black background, red obstacles, orange goal, green agent
    with a white heading mark. Behind the agent its path so far is drawn, each move in the colour
    of the branch that chose it. Below the scene a panel of ``PANEL_HEIGHT`` × ``scale`` pixels
    reads: kind and episode, step and frame in the run; the action with its (v, ω); the return so
    far; ε; the largest Q-value when recorded; the task; and the branch that chose the action, as
    a coloured tag. Frames are (H, W, 3) uint8 with H and W even (what H.264 in yuv420p needs);
    the scene fills their top left: world (x, y) is pixel (column, row) = (x, height - y) × scale.

Colours of the branches (tag and path)

    ======== ================ ===================================================
    branch   RGB              meaning
    ======== ================ ===================================================
    exploit  (80, 190, 255)   sky blue: argmax of the student's own Q-values
    explore  (255, 225, 50)   yellow: a uniformly random action (probability ε)
    transfer (235, 95, 235)   magenta: one of the expert's top-k actions
    ======== ================ ===================================================

Outcomes are written in orange (goal), light red (collision, with "wall" or "obstacle") and light
gray (timeout).

Files (:func:`write_video`)
    ``.mp4``: H.264 in yuv420p (plays everywhere), CRF 18 with x264's ``veryfast`` preset and
    ``animation`` tuning, through imageio's ffmpeg plugin (the binary ships with imageio-ffmpeg),
    ffmpeg logging only errors. ``.gif``: every second frame at half the rate, a run of identical frames (the held
    last one) as one frame of their summed delay, looping, for slides (delays kept on the exact
    clock in the GIF's centiseconds).

This and :mod:`game.render` are the only modules that use pygame; only its font module is
initialised here (``pygame.font.init()``), and ``game.render`` hides pygame's import banner.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Iterator
from pathlib import Path

import imageio.v2 as imageio
import imageio.v3 as iio
import numpy as np

from game.policy import BRANCH_NAMES, EXPLOIT, EXPLORE, TRANSFER
from game.recording import Recording, Resimulation
from game.render import AGENT, BACKGROUND, GOAL, HEADING, OBSTACLE, Renderer, pygame
from game.world import ACTIONS

PANEL_HEIGHT = 64  # [px at scale 1] below the scene; 400 + 64 = 464 = 29 macro blocks of 16
BRANCH_COLOURS = {EXPLOIT: (80, 190, 255), EXPLORE: (255, 225, 50), TRANSFER: (235, 95, 235)}
PATH_SHADE = 0.85  # the path is drawn in the branch colours, a little darker than the tags
OUTCOME_COLOURS = {"goal": GOAL, "collision": (255, 95, 95), "timeout": (210, 210, 210)}
_SCENE_COLOURS = {"bg": BACKGROUND, "obstacle": OBSTACLE, "agent": AGENT, "goal": GOAL,
                  "heading": HEADING}
_PANEL_BG = (28, 28, 34)
_TEXT = (235, 235, 235)
_DIM = (150, 150, 160)


@functools.lru_cache(maxsize=None)
def _font(size: int) -> pygame.font.Font:
    pygame.font.init()  # the font module only: no display, no audio
    return pygame.font.Font(None, size)  # pygame's bundled default font: no download


class _Text:
    """Rendered text surfaces, memoised: most strings (labels, actions, ε) repeat across frames."""

    def __init__(self) -> None:
        self._cache: dict[tuple[str, int, tuple[int, int, int]], pygame.Surface] = {}

    def __call__(self, text: str, size: int, colour: tuple[int, int, int]) -> pygame.Surface:
        key = (text, size, colour)
        surface = self._cache.get(key)
        if surface is None:
            surface = self._cache[key] = _font(size).render(text, True, colour)
        return surface


def _even(n: int) -> int:
    return n + n % 2


def render_frames(episode: Resimulation, scale: float = 1.0, hold_seconds: float = 1.0,
                  fps: float = 30, title: str | None = None,
                  source: str | None = None) -> Iterator[np.ndarray]:
    """The episode's frames, (H, W, 3) uint8 each (module docstring). ``title`` replaces
    "KIND episode N" and ``source`` the run's frame count beside the step (a fresh episode:
    its seed, and the checkpoint it played)."""
    if scale < 1.0:
        raise ValueError(f"scale must be >= 1 (frames at least the window's size), got {scale}")
    if hold_seconds < 0 or fps <= 0:
        raise ValueError(f"hold_seconds must be >= 0 and fps > 0, got {hold_seconds} and {fps}")
    rec = episode.recording
    renderer = Renderer(episode.task, scale)
    w, h = renderer.rgb_size
    panel = round(PANEL_HEIGHT * scale)
    width, height = _even(w), _even(h + panel)
    canvas = pygame.Surface((width, height), depth=24)
    # The static scene is drawn once; the path is then added to it move by move. The Renderer's
    # own drawing steps are reused (not rgb_frame) so that the agent is drawn over the path and
    # no frame is converted to an array and back.
    scene = pygame.Surface((w, h), depth=24)
    renderer._draw_static(scene, (w, h), episode.layout, _SCENE_COLOURS)
    text = _Text()
    small, large = round(19 * scale), round(72 * scale)
    pad, row = round(8 * scale), round(19 * scale)
    rows = [h + round(6 * scale) + i * row for i in range(3)]
    title = title or f"{rec.kind} episode {rec.episode:,}"
    task_name = f"{rec.task.name} task"
    sx, sy = w / episode.task.world_size[0], h / episode.task.world_size[1]
    trail = max(1, round(2 * scale))

    def to_screen(pose: np.ndarray) -> tuple[float, float]:
        return float(pose[0]) * sx, h - float(pose[1]) * sy

    def draw(t: int) -> None:
        """The scene at pose t and the panel; t == steps is the final state."""
        canvas.blit(scene, (0, 0))
        renderer._draw_agent(canvas, (w, h), episode.poses[t], _SCENE_COLOURS)
        canvas.fill(_PANEL_BG, pygame.Rect(0, h, width, height - h))
        final = t == rec.steps
        ret = episode.returns[t - 1] if t else 0.0
        canvas.blit(text(title, small, _TEXT), (pad, rows[0]))
        where = source if source is not None else f"frame {rec.frames + t:,}"
        right = (f"end after {rec.steps} steps" if final else
                 f"step {t + 1}/{rec.steps}  ·  {where}")
        _blit_right(canvas, text(right, small, _DIM), width - pad, rows[0])
        canvas.blit(text(f"return {ret:+.0f}", small, _TEXT), (pad, rows[2]))
        _blit_centre(canvas, text(task_name, small, _DIM), width // 2, rows[2])
        if final:
            end = rec.outcome + (f" ({rec.collided_with})" if rec.collided_with else "")
            canvas.blit(text(f"outcome: {end}", small, _TEXT), (pad, rows[1]))
            return
        a = rec.actions[t]
        v, omega = ACTIONS[a]
        action = f"action {a} (a{a + 1}):  v {v:g}  ω {omega:+.2f}"  # Table 1's name in brackets
        canvas.blit(text(action, small, _TEXT), (pad, rows[1]))
        detail = f"ε {rec.epsilon[t]:.3f}"
        if rec.q_max[t] is not None:
            detail += f"   max Q {rec.q_max[t]:.2f}"
        _blit_right(canvas, text(detail, small, _TEXT), width - pad, rows[1])
        branch = rec.branch[t]
        label = text(BRANCH_NAMES[branch].upper(), small, (0, 0, 0))
        tag = label.get_rect(topright=(width - pad, rows[2])).inflate(round(10 * scale), 2)
        pygame.draw.rect(canvas, BRANCH_COLOURS[branch], tag, border_radius=round(3 * scale))
        canvas.blit(label, label.get_rect(center=tag.center))

    for t in range(rec.steps):
        draw(t)
        yield _pixels(canvas, width, height)
        colour = tuple(int(PATH_SHADE * c) for c in BRANCH_COLOURS[rec.branch[t]])
        pygame.draw.line(scene, colour, to_screen(episode.poses[t]),
                         to_screen(episode.poses[t + 1]), trail)
    draw(rec.steps)
    _draw_outcome(canvas, text, rec, episode.poses[-1], w, h, large, small)
    last = _pixels(canvas, width, height)
    for _ in range(round(hold_seconds * fps)):
        yield last  # read-only, so handing out the same array is safe


def _blit_centre(canvas: pygame.Surface, surface: pygame.Surface, centre: int, top: int) -> None:
    canvas.blit(surface, surface.get_rect(midtop=(centre, top)))


def _blit_right(canvas: pygame.Surface, surface: pygame.Surface, right: int, top: int) -> None:
    canvas.blit(surface, surface.get_rect(topright=(right, top)))


def _draw_outcome(canvas: pygame.Surface, text: _Text, rec: Recording, pose: np.ndarray, w: int,
                  h: int, large: int, small: int) -> None:
    """The outcome, large, on a dark band across the scene."""
    colour = OUTCOME_COLOURS[rec.outcome]
    word = text(rec.outcome.upper(), large, colour)
    sub = (f"hit {'the wall' if rec.collided_with == 'wall' else 'an obstacle'}"
           if rec.outcome == "collision" else "reached the goal" if rec.outcome == "goal"
           else "step limit reached")
    note = text(f"{sub}  ·  return {rec.episode_return:+.0f}", small * 5 // 4, colour)
    band_h = word.get_height() + note.get_height() + small
    band = pygame.Surface((w, band_h), pygame.SRCALPHA)
    band.fill((0, 0, 0, 170))
    # In the middle, unless that would hide the agent's last position: then below or above it.
    agent_y, reach = h - float(pose[1]) * h / rec.task.world_size[1], 2 * rec.task.agent_radius
    for centre in (h // 2, h * 3 // 4, h // 4):
        top = centre - band_h // 2
        if not top - reach <= agent_y <= top + band_h + reach:
            break
    canvas.blit(band, (0, top))
    canvas.blit(word, word.get_rect(midtop=(w // 2, top + small // 3)))
    canvas.blit(note, note.get_rect(midbottom=(w // 2, top + band_h - small // 3)))


def _pixels(canvas: pygame.Surface, width: int, height: int) -> np.ndarray:
    # tobytes gives rows top to bottom directly: no (x, y) transpose and copy as with surfarray.
    return np.frombuffer(pygame.image.tobytes(canvas, "RGB"), np.uint8).reshape(height, width, 3)


# ------------------------------------------------------------------------------- files
VIDEO_SUFFIXES = (".mp4", ".webm", ".gif")


def write_video(frames: Iterable[np.ndarray], path: Path, fps: float = 30) -> int:
    """Write ``frames`` to ``path`` (``.mp4``, ``.webm`` or ``.gif``); returns the frames
    written."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"cannot write a video to {path}: unknown extension {path.suffix!r}; "
                         "use .mp4, .webm or .gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    # The file opened here first: a writer that fails to open it later raises once more from
    # its finaliser, a second traceback after the one-line error (a read-only file system).
    with path.open("wb"):
        pass
    written = 0
    if suffix in (".mp4", ".webm"):
        # .mp4: H.264, what every browser and player takes; .webm: VP9 (the bundled ffmpeg has
        # libvpx-vp9), royalty-free, for pages that want it. Both yuv420p at constant quality.
        codec, params = (("libx264", ["-crf", "18", "-preset", "veryfast", "-tune", "animation",
                                      "-movflags", "+faststart"]) if suffix == ".mp4" else
                         ("libvpx-vp9", ["-crf", "30", "-b:v", "0", "-deadline", "realtime",
                                         "-cpu-used", "8", "-row-mt", "1"]))
        writer = imageio.get_writer(
            str(path), format="FFMPEG", mode="I", fps=fps, codec=codec,
            pixelformat="yuv420p", quality=None, macro_block_size=1, ffmpeg_log_level="error",
            output_params=params)
        with writer:
            for frame in frames:
                writer.append_data(_even_sized(frame))
                written += 1
        return written
    # Half the frames at half the rate: a smaller file, the same timing. Written in one call,
    # since the writer keeps the first call's options (one duration for every frame).
    kept = [frame for i, frame in enumerate(frames) if i % 2 == 0]
    # Pillow merges a run of identical frames (the held last one) into one frame of their summed
    # delay; merged here first, so that the count returned is the count in the file.
    merged: list[np.ndarray] = []
    durations: list[int] = []
    for i, frame in enumerate(kept):
        if merged and np.array_equal(frame, merged[-1]):
            durations[-1] += gif_duration(i, fps)
        else:
            merged.append(frame)
            durations.append(gif_duration(i, fps))
    if merged:
        iio.imwrite(path, np.stack(merged), plugin="pillow", is_batch=True, loop=0,
                    duration=durations)
    return len(merged)


def gif_duration(index: int, fps: float) -> int:
    """The display time [ms] of GIF frame ``index`` (every second video frame, so 2 / fps s
    each). A GIF stores delays in centiseconds, so a constant 66.7 ms (30 fps) would be stored
    as 60 ms and play 11% fast; instead each frame gets the centiseconds that keep the running
    total on the exact clock (30 fps: 70, 60, 70, 70, 60, ... ms)."""
    def centiseconds(frame: int) -> int:
        return round(frame * 200 / fps)

    return 10 * (centiseconds(index + 1) - centiseconds(index))


def _even_sized(frame: np.ndarray) -> np.ndarray:
    """``frame`` padded with black to even height and width (yuv420p halves both for colour)."""
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)))
