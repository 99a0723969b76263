"""A rays network made in seconds, for benchmarks and tests that want trained-like greedy play.

A random-init network acts nothing like a trained one (it circles until the timeout or drives
into a wall), and a real training run takes minutes. This one is a quick-profile dueling MLP
(27 -> 256 -> 256, 7 actions) whose hidden layers keep their random init and whose advantage
head is fitted by ridge regression to a steering heuristic's action scores, on observations of
the heuristic's own noisy driving on the source and target tasks. Its greedy play reaches the
goal on most layouts in a few dozen steps and hits obstacles on some, as a partly trained run
does. Deterministic for its seed; about a second on one core.

The heuristic's score of an action (v, ω): ``cos(bearing - 3ω)`` (turn towards the goal over
three frames), minus a penalty when the five rays around heading + 3ω read less than 0.15 of the
diagonal (an obstacle or wall close ahead), plus a little for speed.
"""

from __future__ import annotations

import math

import numpy as np

from game.env import CollisionAvoidanceEnv
from game.rays import DEFAULT_N_RAYS, ray_dim
from game.world import ACTIONS, N_ACTIONS
from protocol.models import ArchSpec, forward, init_params

ARCH = ArchSpec("dueling_mlp", (ray_dim(DEFAULT_N_RAYS),), N_ACTIONS, (256, 256))
_CLOSE = 0.15  # [diagonals] a ray reading under this is an obstacle close ahead


def heuristic_scores(obs: np.ndarray, n_rays: int = DEFAULT_N_RAYS) -> np.ndarray:
    """The heuristic's score of each action for a batch of ray observations: (B, d) -> (B, A)."""
    bearing = np.arctan2(obs[:, n_rays], obs[:, n_rays + 1])
    scores = np.empty((len(obs), N_ACTIONS))
    for a, (v, omega) in enumerate(ACTIONS):
        turn = 3 * omega
        ray = int(round(turn / (2 * math.pi / n_rays))) % n_rays
        around = [(ray + k) % n_rays for k in range(-2, 3)]
        clearance = obs[:, around].min(axis=1)
        scores[:, a] = (np.cos(bearing - turn) - 2 * np.maximum(0.0, _CLOSE - clearance) / _CLOSE
                        + 0.05 * (v > 5))
    return scores


def _observations(rng: np.random.Generator, episodes: int) -> np.ndarray:
    """Observations of the heuristic's ε-greedy (ε 0.2) driving, half source, half target."""
    seen = []
    for task in ("source", "target"):
        env = CollisionAvoidanceEnv(task, "rays")
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        for _ in range(episodes // 2):
            done = False
            while not done:
                seen.append(obs)
                action = (int(rng.integers(N_ACTIONS)) if rng.random() < 0.2
                          else int(np.argmax(heuristic_scores(obs[None])[0])))
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
            obs, _ = env.reset()
    return np.array(seen, dtype=np.float32)


def steering_params(seed: int = 0, episodes: int = 120) -> dict[str, np.ndarray]:
    """The network's parameters (``ARCH``; module docstring), fitted on ``episodes`` episodes."""
    rng = np.random.default_rng(seed)
    params = init_params(ARCH, rng)
    obs = _observations(rng, episodes)
    features = obs
    for i in (1, 2):
        features = np.maximum(features @ params[f"fc{i}.weight"].T + params[f"fc{i}.bias"], 0.0)
    target = heuristic_scores(obs)
    target -= target.mean(axis=1, keepdims=True)  # the dueling head's advantage has mean 0
    design = np.hstack([features, np.ones((len(obs), 1), dtype=np.float32)]).astype(np.float64)
    ridge = 1e-3 * len(obs) * np.eye(design.shape[1])
    solution = np.linalg.solve(design.T @ design + ridge, design.T @ target)  # (257, A)
    params["advantage.weight"] = solution[:-1].T.astype(np.float32).copy()
    params["advantage.bias"] = solution[-1].astype(np.float32).copy()
    params["value.weight"] = np.zeros_like(params["value.weight"])
    params["value.bias"] = np.zeros_like(params["value.bias"])
    return params


def greedy_fit(params: dict[str, np.ndarray], obs: np.ndarray) -> float:
    """Share of ``obs`` on which the network's greedy action is the heuristic's (a sanity figure)."""
    return float(np.mean(forward(ARCH, params, obs).argmax(1)
                         == heuristic_scores(obs).argmax(1)))
