"""The collision-avoidance world: tasks, layouts, unicycle kinematics, reward. numpy only.

This is the game of Liu and Jin, section 3.3 and Figs. 2 and 5, as plain data and pure functions
so that physics can be tested without a display (pictures live in ``game/render.py``).

Coordinates
    World units are pixels of the full-size window (default 400 × 400). x points right, y points
    **up** (the renderer flips it), the heading θ is measured counter-clockwise from +x, so a
    positive turn rate ω turns the agent left.

Actions (Table 1 of the paper; pixels and radians per frame)

    ====== ===== =======
    action   v      ω
    ====== ===== =======
    0 (a1)   5    +0.35
    1 (a2)   5    +0.20
    2 (a3)   5    +0.10
    3 (a4)  10     0.00
    4 (a5)   5    -0.10
    5 (a6)   5    -0.20
    6 (a7)   5    -0.35
    ====== ===== =======

Update order (one frame)
    1. move v along the *current* heading:  x += v cos θ,  y += v sin θ;
    2. then turn:  θ = wrap(θ + ω)  into (-π, π].
    So the turn chosen at frame t first shows in the motion of frame t + 1 (explicit Euler).

Episode end, checked after the move, in this order
    1. collision (terminated, reward -900): the agent's disk overlaps an obstacle's disk, or any
       part of it leaves the window. A wall hit is a collision like an obstacle hit (the outcome is
       ``"collision"``; ``collided_with`` says ``"wall"`` or ``"obstacle"``).
    2. goal (terminated, reward +200): the agent's centre is inside the goal rectangle.
    3. timeout (truncated, reward -1): the step count reached the task's ``step_limit``.
    Otherwise the reward is -1.

Tasks
    A :class:`Task` is data: a user can define a third task (three obstacles, a wider area) with no
    code change. ``TASKS["source"]`` is the paper's one-obstacle task with a small obstacle area;
    ``TASKS["target"]`` always has two obstacles anywhere in a much wider area; ``TASKS["clutter"]``
    has eight small ones over the whole field between start and goal, ``TASKS["crowd"]``
    fourteen, any two far enough apart for the agent to pass between them. Obstacle centres are
    drawn uniformly in ``obstacle_area`` by rejection sampling so that obstacles never overlap each
    other, the agent's start (with ``start_clearance``) or the goal rectangle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

GOAL_REWARD = 200.0
COLLISION_REWARD = -900.0
STEP_REWARD = -1.0

#: Table 1: (v [px/frame], ω [rad/frame]) for actions 0..6.
ACTIONS: tuple[tuple[float, float], ...] = (
    (5.0, 0.35),
    (5.0, 0.2),
    (5.0, 0.1),
    (10.0, 0.0),
    (5.0, -0.1),
    (5.0, -0.2),
    (5.0, -0.35),
)
N_ACTIONS = len(ACTIONS)
_ACTION_TABLE = np.array(ACTIONS, dtype=np.float64)

OUTCOMES = ("goal", "collision", "timeout")

# Attempts per layout before sampling gives up; a feasible task needs a handful at most.
_MAX_LAYOUT_TRIES = 10_000
# Whole layouts drawn again when the obstacles placed leave no room for the rest (crowd: about 1
# in 10,000 first attempts; game.world.sample_layout).
_LAYOUT_RESTARTS = 100
# Layouts tried when a task is validated: all must succeed for the task to be accepted.
_FEASIBILITY_PROBES = 64


@dataclass(frozen=True)
class Task:
    """One task situation (Fig. 5). All lengths are in pixels of the full-size window."""

    name: str
    n_obstacles: int  # obstacles in every episode
    obstacle_area: tuple[float, float, float, float]  # (x_min, y_min, x_max, y_max) of centres [px]
    obstacle_radius: float = 30.0  # [px]
    step_limit: int = 300  # frames before truncation; ~3x the longest detour around two obstacles
    world_size: tuple[float, float] = (400.0, 400.0)  # (width, height) [px]
    agent_radius: float = 10.0  # [px]
    start: tuple[float, float, float] = (200.0, 40.0, math.pi / 2)  # (x [px], y [px], θ [rad])
    goal_area: tuple[float, float, float, float] = (140.0, 340.0, 260.0, 385.0)  # rectangle [px]
    start_clearance: float = 20.0  # free gap between an obstacle and the agent's start disk [px]
    obstacle_gap: float = 0.0  # least free gap between two obstacles [px] (> 2 agent radii: passable)

    def __post_init__(self) -> None:
        width, height = self.world_size
        if not self.name:
            raise ValueError("Task.name must not be empty")
        if self.n_obstacles < 0:
            raise ValueError(f"Task.n_obstacles must be >= 0, got {self.n_obstacles}")
        if width <= 0 or height <= 0:
            raise ValueError(f"Task.world_size must be positive, got {self.world_size}")
        for name in ("obstacle_radius", "agent_radius"):
            if getattr(self, name) <= 0:
                raise ValueError(f"Task.{name} must be > 0, got {getattr(self, name)}")
        if self.step_limit < 1:
            raise ValueError(f"Task.step_limit must be >= 1, got {self.step_limit}")
        if self.obstacle_gap < 0:
            raise ValueError(f"Task.obstacle_gap must be >= 0, got {self.obstacle_gap}")
        if self.start_clearance < 0:
            raise ValueError(f"Task.start_clearance must be >= 0, got {self.start_clearance}")
        for name in ("obstacle_area", "goal_area"):
            x0, y0, x1, y1 = getattr(self, name)
            if not (0 <= x0 <= x1 <= width and 0 <= y0 <= y1 <= height):
                raise ValueError(
                    f"Task.{name} {getattr(self, name)} must be an (x_min, y_min, x_max, y_max) "
                    f"rectangle inside the {width:g} x {height:g} window"
                )
        x, y, _ = self.start
        r = self.agent_radius
        if not (r <= x <= width - r and r <= y <= height - r):
            raise ValueError(f"Task.start {self.start} puts the agent outside the window")
        if self.n_obstacles:
            # Empirical feasibility: a task whose layouts cannot be drawn is refused here, with the
            # fields to change, rather than hanging at the first reset.
            rng = np.random.default_rng(0)
            for _ in range(_FEASIBILITY_PROBES):
                if _try_layout(self, rng, _MAX_LAYOUT_TRIES // 10) is None:
                    raise ValueError(
                        f"Task {self.name!r}: {self.n_obstacles} obstacles of radius "
                        f"{self.obstacle_radius:g} cannot fit in obstacle_area {self.obstacle_area} "
                        "without overlapping each other, the start or the goal"
                    )


@dataclass(frozen=True)
class Layout:
    """The obstacles of one episode: an (M, 3) float64 array of (x, y, radius) [px]."""

    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Layout) and np.array_equal(self.obstacles, other.obstacles)

    def __hash__(self) -> int:
        return hash(self.obstacles.tobytes())


def _rect_circle_distance(rect: tuple[float, float, float, float], cx: float, cy: float) -> float:
    x0, y0, x1, y1 = rect
    dx = max(x0 - cx, 0.0, cx - x1)
    dy = max(y0 - cy, 0.0, cy - y1)
    return math.hypot(dx, dy)


def _try_layout(task: Task, rng: np.random.Generator, tries: int) -> Layout | None:
    x0, y0, x1, y1 = task.obstacle_area
    r = task.obstacle_radius
    sx, sy, _ = task.start
    start_gap = task.agent_radius + r + task.start_clearance
    placed: list[tuple[float, float]] = []
    for _ in range(tries):
        if len(placed) == task.n_obstacles:
            break
        cx, cy = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
        if math.hypot(cx - sx, cy - sy) < start_gap:
            continue
        if _rect_circle_distance(task.goal_area, cx, cy) < r:
            continue
        if any(math.hypot(cx - px, cy - py) < 2 * r + task.obstacle_gap for px, py in placed):
            continue
        placed.append((cx, cy))
    if len(placed) < task.n_obstacles:
        return None
    obstacles = np.array([(cx, cy, r) for cx, cy in placed], dtype=np.float64).reshape(-1, 3)
    return Layout(obstacles)


def sample_layout(task: Task, rng: np.random.Generator) -> Layout:
    """Draw one episode's obstacles for ``task`` from ``rng`` (deterministic for its state).

    Obstacles are placed one by one; a dense task (crowd) can place some so that no room is left
    for the rest, and then the layout is drawn again from the start, from the same stream. A
    layout whose first attempt succeeds (every layout of the sparser tasks) is drawn exactly
    as before restarts existed."""
    for _ in range(_LAYOUT_RESTARTS):
        layout = _try_layout(task, rng, _MAX_LAYOUT_TRIES)
        if layout is not None:
            return layout
    raise RuntimeError(f"could not place the obstacles of task {task.name!r} in "  # pragma: no cover
                       f"{_LAYOUT_RESTARTS} attempts")


TASKS: dict[str, Task] = {
    "source": Task("source", n_obstacles=1, obstacle_area=(170.0, 170.0, 230.0, 230.0)),
    "target": Task("target", n_obstacles=2, obstacle_area=(60.0, 110.0, 340.0, 290.0)),
    # A low-similarity target (the experiment's sensitivity task): eight small obstacles over the
    # field between start and goal. A source expert solves about a third of its layouts (the
    # target task: 65-97%), driving straight about a sixth (target: about half).
    "clutter": Task("clutter", n_obstacles=8, obstacle_area=(30.0, 100.0, 370.0, 310.0),
                    obstacle_radius=20.0),
    # The task that needs transfer (the study's main task since issue 26): fourteen of clutter's
    # small obstacles over the whole field, any two 24 px apart (the agent's disk, 20 px wide,
    # passes between them), so that driving straight solves about 3% of layouts (clutter: 16%,
    # target: 53%) and a source expert about two thirds (README "The third edition").
    "crowd": Task("crowd", n_obstacles=14, obstacle_area=(20.0, 90.0, 380.0, 320.0),
                  obstacle_radius=20.0, obstacle_gap=24.0),
}


def get_task(task: str | Task) -> Task:
    """The task named ``task`` (``"source"``/``"target"``), or ``task`` itself if already a Task."""
    if isinstance(task, Task):
        return task
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(sorted(TASKS))}")
    return TASKS[task]


def step_pose(pose: np.ndarray, action: int) -> np.ndarray:
    """The unicycle update of one frame: move along the current heading, then turn."""
    v, omega = _ACTION_TABLE[action]
    x, y, theta = pose
    x = x + v * math.cos(theta)
    y = y + v * math.sin(theta)
    theta = wrap_angle(theta + omega)
    return np.array([x, y, theta], dtype=np.float64)


def wrap_angle(theta: float) -> float:
    """``theta`` wrapped into (-π, π]."""
    wrapped = math.remainder(theta, 2 * math.pi)  # in [-π, π]
    return math.pi if wrapped == -math.pi else wrapped


def check_action(action: object) -> int:
    """``action`` as an int in 0..6, or a ValueError naming the value."""
    try:
        index = int(action)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        raise ValueError(f"action must be an integer in 0..{N_ACTIONS - 1}, got {action!r}") from None
    if index != action or not 0 <= index < N_ACTIONS:
        raise ValueError(f"action must be an integer in 0..{N_ACTIONS - 1}, got {action!r}")
    return index


@dataclass(frozen=True)
class StepResult:
    """What one frame of the world produced."""

    reward: float
    terminated: bool
    truncated: bool
    outcome: str | None  # "goal", "collision", "timeout" or None while the episode runs
    collided_with: str | None  # "wall" or "obstacle" for a collision, else None


def collision(task: Task, layout: Layout, x: float, y: float) -> str | None:
    """``"wall"``, ``"obstacle"`` or None for the agent's disk centred at (x, y)."""
    r = task.agent_radius
    width, height = task.world_size
    if x - r < 0 or y - r < 0 or x + r > width or y + r > height:
        return "wall"
    for cx, cy, radius in layout.obstacles.tolist():  # a few obstacles: plain floats are fastest
        if (cx - x) ** 2 + (cy - y) ** 2 < (radius + r) ** 2:
            return "obstacle"
    return None


def in_goal(task: Task, x: float, y: float) -> bool:
    x0, y0, x1, y1 = task.goal_area
    return x0 <= x <= x1 and y0 <= y <= y1


def judge(task: Task, layout: Layout, pose: np.ndarray, steps: int) -> StepResult:
    """Reward and episode end for the agent at ``pose`` after ``steps`` frames (module docstring)."""
    x, y = float(pose[0]), float(pose[1])
    hit = collision(task, layout, x, y)
    if hit is not None:
        return StepResult(COLLISION_REWARD, True, False, "collision", hit)
    if in_goal(task, x, y):
        return StepResult(GOAL_REWARD, True, False, "goal", None)
    if steps >= task.step_limit:
        return StepResult(STEP_REWARD, False, True, "timeout", None)
    return StepResult(STEP_REWARD, False, False, None, None)


class World:
    """One episode at a time of ``task``: the layout, the agent's pose and the frame count."""

    def __init__(self, task: str | Task) -> None:
        self.task = get_task(task)
        self.layout = Layout()
        self.pose = np.array(self.task.start, dtype=np.float64)
        self.steps = 0
        self.done = True

    def reset(self, rng: np.random.Generator, layout: Layout | None = None) -> None:
        """Start an episode on ``layout``, or on one drawn from ``rng``."""
        self.layout = sample_layout(self.task, rng) if layout is None else layout
        self.pose = np.array(self.task.start, dtype=np.float64)
        self.steps = 0
        self.done = False

    def step(self, action: int) -> StepResult:
        if self.done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        self.pose = step_pose(self.pose, check_action(action))
        self.steps += 1
        result = judge(self.task, self.layout, self.pose, self.steps)
        self.done = result.terminated or result.truncated
        return result
