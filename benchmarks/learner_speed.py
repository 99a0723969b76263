"""Learner updates/s at batch 32 against a minimal single-process torch loop, in the same run.

"ours" is what the learner process does per update: sample a mini-batch from the frame replay
(rebuilding pixel stacks) and run ``TorchDQN.update``. "minimal" is the loop a user would write
by hand (CleanRL style): the same network, a batch already in tensors, plain Adam, one forward
pass per network call. Runs alternate between the two so that machine noise hits both alike;
the figure is the ratio of the medians (target >= 1.0 for rays, issue 13's >= 0.9 for pixels,
where both sides pay for the same convolutions and the sampling is what ours adds).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch
import torch.nn.functional as F

from game.config import EnvConfig, env_spec
from game.env import CollisionAvoidanceEnv
from learner.backends.torch_dqn import TorchDQN, build_network, torch_device
from learner.config import DQNConfig
from learner.replay import FrameReplay
from protocol.messages import arch_for


def filled_replay(obs: str, frames: int, seed: int = 0) -> FrameReplay:
    """A replay holding ``frames`` transitions of random play."""
    spec = env_spec(EnvConfig(obs=obs))
    replay = FrameReplay(max(frames + 1000, 2000), spec.frame_shape, np.dtype(spec.obs_dtype),
                         spec.stack)
    env = CollisionAvoidanceEnv("source", obs)
    rng = np.random.default_rng(seed)
    observation, _ = env.reset(seed=seed)
    replay.add_first(observation[-1] if obs == "pixels" else observation)
    for _ in range(frames):
        action = int(rng.integers(7))
        observation, reward, terminated, truncated, _ = env.step(action)
        replay.add_step(action, reward, terminated, truncated,
                        observation[-1] if obs == "pixels" else observation)
        if terminated or truncated:
            observation, _ = env.reset()
            replay.add_first(observation[-1] if obs == "pixels" else observation)
    return replay


def minimal_loop(arch, batch, device: torch.device, gamma: float = 0.99):  # type: ignore[no-untyped-def]
    """A hand-written double DQN step on fixed tensors: the reference."""
    online = build_network(arch, np.random.default_rng(0), device)
    target = build_network(arch, np.random.default_rng(0), device)
    optim = torch.optim.Adam(online.parameters(), lr=1e-3)
    obs = torch.as_tensor(batch.obs, device=device)
    next_obs = torch.as_tensor(batch.next_obs, device=device)
    actions = torch.as_tensor(batch.actions, device=device)
    rewards = torch.as_tensor(batch.rewards, device=device) * 0.01
    done = torch.as_tensor(batch.terminated, device=device)

    def step() -> None:
        with torch.no_grad():
            best = online(next_obs).argmax(1, keepdim=True)
            y = rewards + gamma * (1 - done) * target(next_obs).gather(1, best).squeeze(1)
        q = online(obs).gather(1, actions[:, None]).squeeze(1)
        loss = F.huber_loss(q, y)
        optim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(online.parameters(), 10.0)
        optim.step()

    return step


def measure(obs: str, updates: int, repeats: int, device: str = "cpu",
            network: str = "auto") -> dict[str, object]:
    replay = filled_replay(obs, 3000 if obs == "rays" else 1500)
    spec = env_spec(EnvConfig(obs=obs))
    arch = arch_for(spec, DQNConfig().hidden, network)
    dev = torch_device(device)
    ours_backend = TorchDQN(arch, DQNConfig(), seed=0, device=device)
    rng = np.random.default_rng(0)

    def ours() -> None:
        ours_backend.update(replay.sample(32, rng))

    minimal = minimal_loop(arch, replay.sample(32, np.random.default_rng(1)), dev)
    for step in (ours, minimal):  # warm-up
        for _ in range(max(3, updates // 10)):
            step()
    rates: dict[str, list[float]] = {"ours": [], "minimal": []}
    for _ in range(repeats):
        for name, step in (("ours", ours), ("minimal", minimal)):
            if dev.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            for _ in range(updates):
                step()
            if dev.type == "cuda":
                torch.cuda.synchronize()
            rates[name].append(updates / (time.perf_counter() - start))
    ours_median = statistics.median(rates["ours"])
    minimal_median = statistics.median(rates["minimal"])
    return {"obs": obs, "network": arch.name, "ours": ours_median, "minimal": minimal_median,
            "ratio": ours_median / minimal_median, "runs": rates}


def main(repeats: int = 5, device: str = "cpu") -> list[dict[str, object]]:
    torch.set_num_threads(1)
    print(f"learner updates/s at batch 32 on {device} (1 torch thread), median of {repeats} "
          "alternating runs")
    rows = []
    pixel_updates = 30 if device == "cpu" else 300
    for obs, network, updates, target in (
            ("rays", "auto", 300, 1.0),
            ("pixels", "mnih2013_dueling_cnn", pixel_updates, 0.9),  # issue 13's target
            ("pixels", "nature_dueling_cnn", pixel_updates, 0.9)):
        row = measure(obs, updates, repeats, device, network)
        verdict = "meets" if row["ratio"] >= target else "MISSES"
        print(f"  {obs:6s} {str(row['network']):22s} ours {row['ours']:8.1f}/s  minimal loop "
              f"{row['minimal']:8.1f}/s  ratio {row['ratio']:.2f}  {verdict} target {target}")
        rows.append(row)
    return rows
