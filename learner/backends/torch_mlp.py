"""torch-dqn's update for the rays network (`dueling_mlp`) without autograd: the products of
`numpy_dqn`'s hand-written backward, in torch, on flat parameter storage.

Autograd, `nn.Linear` modules, a per-tensor gradient norm and an optimiser that walks a list of
tensors cost more than the arithmetic for a net this small: the autograd update ran at 12% of
the rate of its own matrix products on one CPU thread (``launch.py bench learner``). This path
does the same operations in the same order as the autograd one, so it gives the same float32
results bit for bit (tested against it):

* forward: ``addmm(b, x, W^T)`` then ReLU per layer (what ``nn.Linear`` + ``F.relu`` run), the
  dueling combination V + Adv - mean(Adv); each net on s and on s' apart, as the autograd path
  runs them (one product over both would be fewer calls, but the BLAS may round a row of a
  taller product otherwise, and the two paths would part);
* backward (`numpy_dqn`'s docstring has the algebra): dW = upstream^T x, db = sum over the
  batch, dx = upstream W through ReLU's backward, from dloss/dQ(s, a) = clamp(Q - y, -δ, δ)
  times 1 / B, the product the loss's backward kernel takes;
* the gradient norm as `clip_grad_norm_(foreach=True)` takes it (the norm of the per-tensor
  norms), the clip coefficient clamped to 1 and always applied, as torch does;
* Adam: torch's fused kernel, once, over the one flat vector (elementwise, so the same numbers
  as over each tensor); Polyak averaging over the flat vectors.

The online and target `nn.Module`s stay (export, q_values, state_dict read them): their
parameters are views into the flat vectors this class updates.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from learner.backends import check_finite
from learner.config import DQNConfig
from learner.replay import Batch

_BETA1, _BETA2 = 0.9, 0.999  # torch's Adam defaults


def flatten_into(net: nn.Module, device: torch.device) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Move ``net``'s parameters into one flat float32 vector; each parameter becomes a view of
    it (in registration order). Returns the vector and the views."""
    params = list(net.parameters())
    flat = torch.empty(sum(p.numel() for p in params), dtype=torch.float32, device=device)
    views, start = [], 0
    for p in params:
        view = flat[start:start + p.numel()].view_as(p)
        view.copy_(p.detach())
        p.data = view
        views.append(view)
        start += p.numel()
    return flat, views


class FlatMLPUpdate:
    """The no-autograd update of a `DuelingMLP` pair; owns the flat vectors and Adam's moments.

    ``_on``, ``_tg``, ``_gr`` (and Adam's ``_m``, ``_v``) are the per-parameter views, in
    registration order: fc1..fcL's (weight, bias), then value's and advantage's (kept apart:
    they are separate parameters, and stacking them would be a copy).
    """

    def __init__(self, online: nn.Module, target: nn.Module, config: DQNConfig,
                 device: torch.device) -> None:
        self.config = config
        self.device = device
        self.online, self._on = flatten_into(online, device)
        self.target, self._tg = flatten_into(target, device)
        self.grad = torch.zeros_like(self.online)
        self._gr = _views_like(self.grad, self._on)
        self.exp_avg = torch.zeros_like(self.online)
        self.exp_avg_sq = torch.zeros_like(self.online)
        self._m, self._v = _views_like(self.exp_avg, self._on), _views_like(self.exp_avg_sq, self._on)
        # Adam's step count, one tensor per parameter as torch.optim.Adam keeps them: its fused
        # kernel takes a short tensor's tail another way than the middle of a long one, so the
        # call is the optimiser's own, tensor by tensor, to give its numbers bit for bit.
        self.steps = [torch.zeros((), dtype=torch.float32, device=device) for _ in self._on]
        self._tmp = torch.empty_like(self.online)
        self.n_hidden = len(self._on) // 2 - 2
        self.n_actions = self._on[-2].shape[0]

    # ----------------------------------------------------------------------------- forward
    def _trunk(self, views: list[torch.Tensor], x: torch.Tensor) -> list[torch.Tensor]:
        acts = []
        for i in range(self.n_hidden):
            x = torch.addmm(views[2 * i + 1], x, views[2 * i].t()).relu_()
            acts.append(x)
        return acts

    def _q(self, views: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        value = torch.addmm(views[-3], x, views[-4].t())
        advantage = torch.addmm(views[-1], x, views[-2].t())
        return value + advantage - advantage.mean(dim=1, keepdim=True)

    # ----------------------------------------------------------------------------- the update
    def update(self, batch: Batch, obs: torch.Tensor, next_obs: torch.Tensor,
               actions: torch.Tensor, targets, n_updates: int  # type: ignore[no-untyped-def]
               ) -> tuple[float, float, float, torch.Tensor]:
        """One Adam step; ``targets(q_online_next, q_target_s, q_target_next)`` returns y (B,).
        Returns loss, grad_norm, q_mean (scaled units) and |y - Q(s, a)|."""
        cfg = self.config
        # s and s' apart, as the autograd path runs them: a product's rows can round otherwise
        # when the batch has twice the rows (another kernel of the BLAS).
        acts = self._trunk(self._on, obs)
        q_s = self._q(self._on, acts[-1])
        q_next = self._q(self._on, self._trunk(self._on, next_obs)[-1])
        next_q_target = self._q(self._tg, self._trunk(self._tg, next_obs)[-1])
        q_target_s = self._q(self._tg, self._trunk(self._tg, obs)[-1]) \
            if cfg.al_alpha or cfg.munchausen_tau else None
        y = targets(q_next, q_target_s, next_q_target)
        q_sa = q_s.gather(1, actions[:, None]).squeeze(1)
        diff = q_sa - y
        weights = None if batch.weights is None else torch.from_numpy(batch.weights).to(self.device)
        loss, dq = _loss_and_grad(diff, cfg, weights)
        self._backward(obs, acts, dq, actions)
        norm = self._clip()
        loss_value, norm_value = loss.item(), norm.item()
        if not (math.isfinite(loss_value) and math.isfinite(norm_value)):
            check_finite(n_updates, loss_value, norm_value)  # raises: nothing was changed
        self._adam()
        return loss_value, norm_value, q_sa.mean().item(), diff.abs()

    def _backward(self, x: torch.Tensor, acts: list[torch.Tensor], dq_sa: torch.Tensor,
                  actions: torch.Tensor) -> None:
        n = len(dq_sa)
        d_adv = (-dq_sa / self.n_actions)[:, None].expand(n, self.n_actions).clone()
        d_adv.scatter_add_(1, actions[:, None], dq_sa[:, None])
        d_value = dq_sa[:, None]
        gr, on = self._gr, self._on
        top = acts[-1]
        torch.mm(d_value.t(), top, out=gr[-4])
        torch.sum(d_value, 0, out=gr[-3])
        torch.mm(d_adv.t(), top, out=gr[-2])
        torch.sum(d_adv, 0, out=gr[-1])
        upstream = torch.mm(d_value, on[-4]).add_(torch.mm(d_adv, on[-2]))
        for i in range(self.n_hidden - 1, -1, -1):
            # ReLU's backward as autograd runs it (a product with the mask would give -0.0s)
            upstream = torch.ops.aten.threshold_backward(upstream, acts[i], 0)
            inputs = acts[i - 1] if i else x
            torch.mm(upstream.t(), inputs, out=gr[2 * i])
            torch.sum(upstream, 0, out=gr[2 * i + 1])
            if i:
                upstream = torch.mm(upstream, on[2 * i])

    def _clip(self) -> torch.Tensor:
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(self._gr)))
        coef = torch.clamp(self.config.grad_clip_norm / (norm + 1e-6), max=1.0)
        self.grad.mul_(coef)
        return norm

    def _adam(self) -> None:
        torch._foreach_add_(self.steps, 1)
        torch._fused_adam_(self._on, self._gr, self._m, self._v, [], self.steps, amsgrad=False, lr=self.config.lr, beta1=_BETA1,
                           beta2=_BETA2, weight_decay=0.0, eps=self.config.adam_eps,
                           maximize=False, grad_scale=None, found_inf=None)

    def adam_state(self, names: list[str]) -> dict[str, np.ndarray]:
        """Adam's moments and step per parameter, in TorchDQN's state layout."""
        state = {}
        for name, m, v, step in zip(names, self._m, self._v, self.steps):
            state[f"adam.{name}.exp_avg"] = m.detach().cpu().numpy().copy()
            state[f"adam.{name}.exp_avg_sq"] = v.detach().cpu().numpy().copy()
            state[f"adam.{name}.step"] = np.array(float(step), dtype=np.float32)
        return state

    def load_adam_state(self, names: list[str], state) -> None:  # type: ignore[no-untyped-def]
        """The inverse of `adam_state` (keys checked by the caller)."""
        for name, m, v, step in zip(names, self._m, self._v, self.steps):
            for slot, view in (("exp_avg", m), ("exp_avg_sq", v)):
                value = np.asarray(state[f"adam.{name}.{slot}"], np.float32)
                if value.shape != tuple(view.shape):
                    raise ValueError(f"TorchDQN state: adam.{name}.{slot} has shape "
                                     f"{value.shape}, expected {tuple(view.shape)}")
                view.copy_(torch.from_numpy(np.ascontiguousarray(value)))
            step.fill_(float(np.asarray(state[f"adam.{name}.step"])))

    def sync_target(self, tau: float) -> None:
        if tau == 1.0:
            self.target.copy_(self.online)
        else:
            torch.sub(self.online, self.target, out=self._tmp)
            self.target.add_(self._tmp.mul_(tau))


def _views_like(flat: torch.Tensor, like: list[torch.Tensor]) -> list[torch.Tensor]:
    views, start = [], 0
    for t in like:
        views.append(flat[start:start + t.numel()].view_as(t))
        start += t.numel()
    return views


def _loss_and_grad(diff: torch.Tensor, cfg: DQNConfig, weights: torch.Tensor | None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch loss and dloss/dQ(s, a), with the products of F.huber_loss / F.mse_loss's
    backward kernels in their order: norm * x for the Huber loss (norm = 1 / B, or the
    weight's share w / B), x * 2 / B for the squared one."""
    n = diff.numel()
    share = None if weights is None else weights * (1.0 / n)  # MeanBackward, then MulBackward
    if cfg.loss == "squared":
        losses = diff * diff
        grad = diff * (2.0 / n) if share is None else (diff * 2.0).mul_(share)
    else:
        size = diff.abs()
        delta = cfg.huber_delta
        losses = torch.where(size < delta, 0.5 * diff * diff, delta * (size - 0.5 * delta))
        clamped = diff.clamp(-delta, delta)
        grad = clamped * (1.0 / n) if share is None else clamped.mul_(share)
    if weights is not None:
        return (weights * losses).mean(), grad
    return losses.mean(), grad
