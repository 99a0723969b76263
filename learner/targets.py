"""The TD targets, in numpy: the reference of both backends (numpy_dqn trains with these; the
torch backend has twins in torch, held to these by tests/test_targets.py).

``td_target`` is double DQN's, with a per-transition ``gamma`` for k-step returns
(``learner.replay.Batch.discount``); ``munchausen_target`` is Munchausen DQN's
(``DQNConfig.munchausen_tau``). Advantage learning's term is the backend's, on top of either.
"""

from __future__ import annotations

import numpy as np


def td_target(rewards: np.ndarray, next_q_online: np.ndarray, next_q_target: np.ndarray,
              terminated: np.ndarray, gamma: float | np.ndarray) -> np.ndarray:
    """Double-DQN target y = r + gamma * (1 - terminated) * Q_target(s', argmax_a Q_online(s', a)).

    Numpy reference (the torch backend has its own for training). Shapes: rewards and terminated
    (B,), next_q_* (B, A); ``gamma`` a number, or (B,) gamma^k for k-step returns
    (``Batch.discount``).
    """
    best = np.argmax(next_q_online, axis=1)  # the online net selects, the target net evaluates
    next_value = next_q_target[np.arange(len(best)), best]
    # Easy to miss: only a true terminal stops bootstrapping. A truncated (time-limit) step is
    # not an end of the MDP, so it still bootstraps; that is why `truncated` is not an argument.
    return rewards + gamma * (1.0 - terminated) * next_value


def munchausen_target(rewards: np.ndarray, q_target_s: np.ndarray, next_q_target: np.ndarray,
                      actions: np.ndarray, terminated: np.ndarray, gamma: float | np.ndarray,
                      tau: float, alpha: float, clip: float) -> np.ndarray:
    """Munchausen-DQN target (Vieillard et al. 2020), numpy reference; float32 throughout:

        y = r + alpha clip(tau log pi(a|s), clip, 0)
              + gamma (1 - terminated) sum_a' pi(a'|s') (Q(s', a') - tau log pi(a'|s'))

    with pi = softmax(Q_target / tau) on s and s'. Shapes as `td_target`; actions (B,) int.
    """
    f32 = np.float32
    log_pi_s = log_softmax(q_target_s, tau)
    taken = log_pi_s[np.arange(len(actions)), actions]
    bonus = f32(alpha) * np.clip(f32(tau) * taken, f32(clip), f32(0))
    log_pi_next = log_softmax(next_q_target, tau)
    soft_value = (np.exp(log_pi_next) * (next_q_target - f32(tau) * log_pi_next)).sum(axis=1)
    return rewards + bonus + gamma * (1.0 - terminated) * soft_value


def log_softmax(q: np.ndarray, tau: float) -> np.ndarray:
    """log softmax(q / tau) along the actions (B, A), shifted by the row's max for stability."""
    z = q / q.dtype.type(tau)
    z = z - z.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))
