"""The TD targets in torch: twins of `learner.targets` (numpy, the reference), held to it by
tests/test_targets.py. Both torch-dqn paths (autograd and `torch_mlp`'s) compute y with these."""

from __future__ import annotations

import torch


def td_target(rewards: torch.Tensor, next_q_online: torch.Tensor, next_q_target: torch.Tensor,
              terminated: torch.Tensor, gamma: float | torch.Tensor) -> torch.Tensor:
    """Double-DQN target (torch twin of `learner.targets.td_target`): rewards (B,), next_q_* (B, A)."""
    best = next_q_online.argmax(dim=1, keepdim=True)  # online selects, target evaluates
    next_value = next_q_target.gather(1, best).squeeze(1)
    # Easy to miss: only a true terminal stops bootstrapping; a truncated step still bootstraps.
    return rewards + gamma * (1.0 - terminated) * next_value


def munchausen_target(rewards: torch.Tensor, q_target_s: torch.Tensor,
                      next_q_target: torch.Tensor, actions: torch.Tensor,
                      terminated: torch.Tensor, gamma: float | torch.Tensor, tau: float,
                      alpha: float, clip: float) -> torch.Tensor:
    """Munchausen-DQN target (torch twin of `learner.targets.munchausen_target`)."""
    log_pi_s = torch.log_softmax(q_target_s / tau, dim=1)
    bonus = alpha * (tau * log_pi_s.gather(1, actions[:, None])[:, 0]).clamp(clip, 0.0)
    log_pi_next = torch.log_softmax(next_q_target / tau, dim=1)
    soft_value = (log_pi_next.exp() * (next_q_target - tau * log_pi_next)).sum(dim=1)
    return rewards + bonus + gamma * (1.0 - terminated) * soft_value
