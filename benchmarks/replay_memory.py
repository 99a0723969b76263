"""Bytes per stored pixel transition in the frame-deduplicated replay, at the paper's capacity.

The replay (50,000 frames) is filled past capacity with real pixel frames from random play on the
target task, so that episode boundaries (one extra frame per episode) are what a run sees. Target
(issue 3): at most 1.1 x 7,056 bytes per transition; storing both 4-stacks would take 56,448.
"""

from __future__ import annotations

import numpy as np

from game.env import CollisionAvoidanceEnv
from learner.replay import FrameReplay, bytes_per_transition

FRAME_BYTES = 84 * 84


def main(capacity: int = 50_000, task: str = "target", seed: int = 0) -> dict[str, float]:
    replay = FrameReplay(capacity, (84, 84), np.uint8, 4)
    env = CollisionAvoidanceEnv(task, "pixels")
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    replay.add_first(obs[-1])
    episodes, steps = 0, 0
    while steps < capacity + capacity // 5:
        action = int(rng.integers(7))
        obs, reward, terminated, truncated, _ = env.step(action)
        replay.add_step(action, reward, terminated, truncated, obs[-1])
        steps += 1
        if terminated or truncated:
            episodes += 1
            obs, _ = env.reset()
            replay.add_first(obs[-1])
    per = bytes_per_transition(replay)
    ratio = per / FRAME_BYTES
    print(f"pixel replay of {capacity:,} frames, filled with {steps:,} steps of random play on the "
          f"{task} task (mean episode {steps / max(episodes, 1):.1f} steps)")
    print(f"  {replay.nbytes / 1e6:,.1f} MB for {len(replay):,} sampleable transitions: "
          f"{per:,.0f} bytes each = {ratio:.3f} x 7,056 "
          f"({'meets' if ratio <= 1.1 else 'MISSES'} target 1.1; both 4-stacks: 56,448)")
    return {"bytes_per_transition": per, "ratio": ratio, "nbytes": replay.nbytes,
            "transitions": len(replay)}
