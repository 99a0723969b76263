"""Dueling double DQN in plain numpy, with its backward pass written out by hand (no torch).

The same update as `learner.backends.torch_dqn` (whose docstring is the spec), for the rays
network `dueling_mlp` only; pixels need a convolution's backward, so `nature_dueling_cnn` is
refused (use torch-dqn). One `NumpyDQN.update(batch)` is one Adam step:

    y    = reward_scale * r + gamma * (1 - terminated) * Q_target(s', argmax_a Q_online(s', a))
           - al_alpha * (max_b Q_target(s, b) - Q_target(s, a))      (advantage learning; 0: off)
    (k-step returns: r is the batch's discounted k-step sum and gamma its gamma^k, Batch.discount;
    Munchausen, munchausen_tau > 0: `learner.targets.munchausen_target` instead of the max term)
    loss = mean_B Huber_delta(Q_online(s, a) - y)
    clip the global gradient L2 norm to grad_clip_norm; Adam step (torch's, bias-corrected);
    every target_update_period updates: target <- target + tau (online - target)
        (tau = target_tau; 1 is a hard copy).

Network (widths d, h1..hL, A; x_0 = obs, z_l = x_{l-1} W_l^T + b_l, x_l = relu(z_l))::

    head = x_L H^T + c      H = [value.weight; advantage.weight] (1+A, hL), c likewise
    Q    = head[:, :1] + head[:, 1:] - mean_a head[:, 1:]        (dueling: V + Adv - mean Adv)

Backward, for g = dloss/dQ(s, a) (B,), i.e. clip(Q(s, a) - y, -delta, delta) / B::

    dV = g;  dAdv = g * (onehot(a) - 1/A);  dhead = [dV, dAdv]
    dH = dhead^T x_L;  dc = sum_B dhead;  dx_L = dhead H
    dz_l = dx_l * (x_l > 0);  dW_l = dz_l^T x_{l-1};  db_l = sum_B dz_l;  dx_{l-1} = dz_l W_l

The target is a constant (semi-gradient): no gradient flows through y.

Storage: all parameters of a network live in one flat float32 vector (value and advantage stacked
into one head matrix), so the gradient norm is one dot product and Adam is a few whole-vector
operations instead of a loop over tensors; `params()` cuts it back into the protocol's layout.
The online net runs once over cat(obs, next_obs), whose rows [B:] give the argmax for the
double-DQN target. Activations live in buffers preallocated per batch size.

Float32 throughout; the Adam arithmetic follows torch's fused CPU kernel operation for operation.
`state_dict()` uses TorchDQN's keys and layout, so either backend can resume the other's state.
Determinism: the same seed and the same batches give bit-identical parameters (for a fixed
BLAS thread count; thread count is the caller's business).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from learner.backends import check_finite
from learner.backends.flush import flush_denormals
from learner.config import DQNConfig
from learner.replay import Batch
from learner.targets import munchausen_target, td_target
from protocol.models import ArchSpec, init_params, param_shapes


Layer = tuple[np.ndarray, np.ndarray]
Layers = Sequence[Layer]
"""[(W_1, b_1), ..., (W_L, b_L), (H, c)]: the trunk, then the stacked value/advantage head."""

_BETA1, _BETA2 = 0.9, 0.999  # torch's Adam defaults, as TorchDQN uses them (eps: DQNConfig)
_CLIP_EPS = 1e-6  # torch.nn.utils.clip_grad_norm_ divides by (norm + 1e-6)
_ADAM_SLOTS = ("exp_avg", "exp_avg_sq", "step")
_DEVICES = ("cpu", "auto")


# --------------------------------------------------------------------------- the math
def forward(layers: Layers, x: np.ndarray, acts: Sequence[np.ndarray]) -> np.ndarray:
    """Fill `acts` with the activations x_1..x_L and the head (len(x), 1+A); return the head.

    `acts` are preallocated (rows, width) buffers of x's dtype, one per layer including the head.
    """
    h = x
    for (w, b), out in zip(layers[:-1], acts[:-1]):
        np.matmul(h, w.T, out=out)
        out += b
        np.maximum(out, 0, out=out)
        h = out
    head_w, head_b = layers[-1]
    np.matmul(h, head_w.T, out=acts[-1])
    acts[-1] += head_b
    return acts[-1]


def dueling(head: np.ndarray) -> np.ndarray:
    """Q = V + Adv - mean_a Adv, from head = [V, Adv] (N, 1+A) -> (N, A)."""
    advantage = head[:, 1:]
    # ndarray.mean's own arithmetic (a sum, then a division by the count) without its Python
    # wrapper, which cost more than the sum for these few rows
    mean = np.add.reduce(advantage, axis=1, keepdims=True)
    mean /= head.dtype.type(advantage.shape[1])
    return head[:, :1] + advantage - mean


def huber(diff: np.ndarray, delta: float, weights: np.ndarray | None = None
          ) -> tuple[float, np.ndarray]:
    """Mean Huber loss of `diff` (B,) and its gradient with respect to diff (B,); with
    ``weights`` (B,), the mean of the weighted losses."""
    delta_ = diff.dtype.type(delta)
    size = np.abs(diff)
    losses = np.where(size < delta_, 0.5 * size * size, delta_ * (size - 0.5 * delta_))
    grad = np.minimum(np.maximum(diff, -delta_), delta_)  # np.clip's values, without its wrapper
    grad *= diff.dtype.type(1.0 / diff.size)
    if weights is None:
        return _mean(losses), grad
    return _mean(weights * losses), weights * grad


def squared(diff: np.ndarray, weights: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """Mean squared error of `diff` (B,) (the paper's loss) and its gradient 2 diff / B; with
    ``weights``, of the weighted errors."""
    if weights is None:
        return _mean(diff * diff), diff * diff.dtype.type(2.0 / diff.size)
    return _mean(weights * diff * diff), weights * diff * diff.dtype.type(2.0 / diff.size)


def _mean(values: np.ndarray) -> float:
    """float(values.mean()) of a 1-D float32 array, bit for bit, at a fraction of the cost."""
    return float(np.add.reduce(values) / values.dtype.type(values.size))


def backward(layers: Layers, grads: Layers, x: np.ndarray, acts: Sequence[np.ndarray],
             dq_sa: np.ndarray, actions: np.ndarray) -> None:
    """Write dloss/dparams into `grads` (shaped as `layers`), given dloss/dQ(s, a) = dq_sa (B,).

    x and acts are what `forward` saw and filled; only their first B rows are used, so a forward
    over cat(obs, next_obs) serves. Overwrites the activation buffers' first B rows.
    """
    n = dq_sa.shape[0]
    n_actions = layers[-1][0].shape[0] - 1
    # Q depends on head as V + Adv - mean(Adv): dV = g, dAdv_j = g * ([j == a] - 1/A).
    dhead = np.empty((n, n_actions + 1), dq_sa.dtype)
    dhead[:, 0] = dq_sa
    dhead[:, 1:] = (-dq_sa / dq_sa.dtype.type(n_actions))[:, None]
    dhead[np.arange(n), 1 + actions] += dq_sa
    upstream = dhead
    for i in range(len(layers) - 1, -1, -1):
        w = layers[i][0]
        gw, gb = grads[i]
        inputs = acts[i - 1][:n] if i else x[:n]
        np.matmul(upstream.T, inputs, out=gw)
        np.sum(upstream, axis=0, out=gb)
        if i:
            d_out = acts[i - 1][:n]  # x_{l} is no longer needed once its mask is taken
            mask = d_out > 0
            np.matmul(upstream, w, out=d_out)
            d_out *= mask  # relu: no gradient where the unit was off
            upstream = d_out


def flat_layout(arch: ArchSpec) -> list[tuple[int, ...]]:
    """Shapes of [W_1, b_1, ..., W_L, b_L, H, c] in the flat vector."""
    sizes = (arch.in_shape[0], *arch.hidden)
    shapes: list[tuple[int, ...]] = []
    for i in range(1, len(sizes)):
        shapes += [(sizes[i], sizes[i - 1]), (sizes[i],)]
    return shapes + [(1 + arch.n_actions, sizes[-1]), (1 + arch.n_actions,)]


def layer_views(flat: np.ndarray, shapes: Sequence[tuple[int, ...]]) -> list[Layer]:
    """(weight, bias) views into `flat` for the shapes of `flat_layout`."""
    views, start = [], 0
    for shape in shapes:
        size = int(np.prod(shape))
        views.append(flat[start:start + size].reshape(shape))
        start += size
    return list(zip(views[::2], views[1::2]))


def protocol_views(layers: Layers) -> dict[str, np.ndarray]:
    """The protocol's parameter names as views into `layers`, in wire order for dueling_mlp."""
    named = {}
    for i, (w, b) in enumerate(layers[:-1], start=1):
        named[f"fc{i}.weight"], named[f"fc{i}.bias"] = w, b
    head_w, head_b = layers[-1]
    named.update({"value.weight": head_w[:1], "value.bias": head_b[:1],
                  "advantage.weight": head_w[1:], "advantage.bias": head_b[1:]})
    return named


# --------------------------------------------------------------------------- the backend
class NumpyDQN:
    """Online and target dueling MLPs with Adam; see the module docstring for the update.

    Args:
        arch: a `dueling_mlp` (`protocol.models.ArchSpec` or anything with its four fields).
        config: hyper-parameters.
        seed: seeds the initial weights (a local numpy Generator); same seed, same weights as
            TorchDQN.
        device: "cpu" or "auto" (which is cpu here).
    """

    def __init__(self, arch: ArchSpec, config: DQNConfig, seed: int, device: str = "cpu") -> None:
        if device not in _DEVICES:
            raise ValueError(f"device: the numpy backend runs on the CPU only; use 'cpu' or 'auto' "
                             f"(or torch-dqn for {device!r}), got {device!r}")
        if arch.name != "dueling_mlp":
            raise ValueError(f"arch.name: the numpy backend implements dueling_mlp only; use "
                             f"torch-dqn for pixels (got {arch.name!r})")
        self.arch = arch
        self.config = config
        self.device = "cpu"
        self.batch_size = config.batch_size
        self._shapes = flat_layout(arch)
        size = sum(int(np.prod(s)) for s in self._shapes)
        self._online, self._target, self._grad, self._exp_avg, self._exp_avg_sq, self._tmp, \
            self._tmp2 = np.zeros((7, size), np.float32)
        self._layers = layer_views(self._online, self._shapes)
        self._target_layers = layer_views(self._target, self._shapes)
        self._grad_layers = layer_views(self._grad, self._shapes)
        self._names = [name for name, _ in param_shapes(arch)]
        self._adam_step = 0  # [steps] Adam's bias-correction count
        self._scratch: dict[int, tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]] = {}
        self.load_params(init_params(arch, np.random.default_rng(seed)))
        self.n_updates = 0  # [updates] Adam steps taken
        self.td_errors = np.zeros(0, np.float32)  # [scaled] |y - Q(s, a)| of the last update

    def update(self, batch: Batch) -> dict[str, float]:
        """One Adam step on the batch; returns loss [scaled], q_mean [reward units], grad_norm.
        Runs with subnormals flushed to zero (`learner.backends.flush`: Adam's decayed moments
        cost 4x the step otherwise)."""
        with flush_denormals():
            return self._update(batch)

    def _update(self, batch: Batch) -> dict[str, float]:
        batch.check_fits(tuple(self.arch.in_shape), self.arch.n_actions, np.float32)
        cfg = self.config
        n = batch.batch_size
        both, acts, target_acts = self._buffers(n)
        both[:n], both[n:] = batch.obs, batch.next_obs
        q = dueling(forward(self._layers, both, acts))  # rows [:n] Q(s, .), rows [n:] Q(s', .)
        rows = np.arange(n)
        if cfg.al_alpha or cfg.munchausen_tau:  # the target net on s too
            q_target = dueling(forward(self._target_layers, both, self._al_buffers(n)))
            next_q_target = q_target[n:]
        else:
            next_q_target = dueling(forward(self._target_layers, batch.next_obs, target_acts))
        rewards = batch.rewards * np.float32(cfg.reward_scale)
        gamma = cfg.gamma if batch.discount is None else batch.discount  # gamma^k, k-step
        if cfg.munchausen_tau:
            target = munchausen_target(rewards, q_target[:n], next_q_target, batch.actions,
                                       batch.terminated, gamma, cfg.munchausen_tau,
                                       cfg.munchausen_alpha, cfg.munchausen_clip)
        else:
            target = td_target(rewards, q[n:], next_q_target, batch.terminated, gamma)
        if cfg.al_alpha:
            gap = q_target[:n].max(axis=1) - q_target[rows, batch.actions]
            target -= np.float32(cfg.al_alpha) * gap
        q_sa = q[rows, batch.actions]
        diff = q_sa - target
        if cfg.loss == "squared":
            loss, dq_sa = squared(diff, batch.weights)
        else:
            loss, dq_sa = huber(diff, cfg.huber_delta, batch.weights)
        self.td_errors = np.abs(diff)
        backward(self._layers, self._grad_layers, both, acts, dq_sa, batch.actions)
        grad_norm = self._clip_grad_norm()
        check_finite(self.n_updates, loss, grad_norm)  # raises before anything is changed
        self._adam()
        self.n_updates += 1
        if self.n_updates % cfg.target_update_period == 0:
            if cfg.target_tau == 1.0:
                np.copyto(self._target, self._online)
            else:  # Polyak: target += tau (online - target), as torch_dqn does it
                np.subtract(self._online, self._target, out=self._tmp)
                self._tmp *= np.float32(cfg.target_tau)
                self._target += self._tmp
        return {"loss": loss, "q_mean": _mean(q_sa) / cfg.reward_scale,
                "grad_norm": grad_norm}

    def _clip_grad_norm(self) -> float:
        """Scale the gradient to L2 norm <= grad_clip_norm as torch's clip_grad_norm_ does;
        returns the norm before clipping."""
        norm = np.sqrt(np.dot(self._grad, self._grad))
        coef = np.float32(self.config.grad_clip_norm) / (norm + np.float32(_CLIP_EPS))
        if coef < 1:
            self._grad *= coef
        return float(norm)

    def _adam(self) -> None:
        """torch.optim.Adam(fused=True) on CPU, step for step: float32 vectors, double scalars."""
        self._adam_step += 1
        step_size = self.config.lr / (1 - _BETA1 ** self._adam_step)
        bias_correction2_sqrt = np.sqrt(1 - _BETA2 ** self._adam_step)
        f32 = np.float32
        g, m, v, tmp, tmp2 = self._grad, self._exp_avg, self._exp_avg_sq, self._tmp, self._tmp2
        m *= f32(_BETA1)
        np.multiply(g, f32(1 - _BETA1), out=tmp)
        m += tmp
        v *= f32(_BETA2)
        np.multiply(g, g, out=tmp)
        tmp *= f32(1 - _BETA2)
        v += tmp
        np.sqrt(v, out=tmp)
        tmp /= f32(bias_correction2_sqrt)
        tmp += f32(self.config.adam_eps)  # denominator
        np.multiply(m, f32(step_size), out=tmp2)
        tmp2 /= tmp
        self._online -= tmp2

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Online Q(s, .) for a numpy batch (B, *in_shape) float32 -> (B, A) float32."""
        obs = np.asarray(obs)
        if obs.ndim != 2 or obs.shape[1:] != tuple(self.arch.in_shape) or obs.dtype != np.float32:
            raise ValueError(f"obs: expected (B, *{tuple(self.arch.in_shape)}) float32, "
                             f"got {obs.shape} {obs.dtype}")
        acts = [np.empty((len(obs), w.shape[0]), np.float32) for w, _ in self._layers]
        return dueling(forward(self._layers, obs, acts))

    def params(self) -> dict[str, np.ndarray]:
        """The policy's weights (online, or target if ``config.policy_net`` says so), float32
        C-contiguous copies in protocol order (the game acts with them)."""
        layers = self._target_layers if self.config.policy_net == "target" else self._layers
        return {k: v.copy() for k, v in protocol_views(layers).items()}

    def load_params(self, params: Mapping[str, np.ndarray]) -> None:
        """Set online AND target weights (e.g. a student starting from an expert).

        Optimiser moments and n_updates are left as they are, as in TorchDQN.
        """
        self._write(self._layers, params, "params")
        np.copyto(self._target, self._online)

    def state_dict(self) -> dict[str, np.ndarray | int]:
        """Everything to resume training, in TorchDQN's keys and layout (arrays, int n_updates)."""
        state: dict[str, np.ndarray | int] = {}
        for prefix, flat in (("online", self._online), ("target", self._target)):
            views = protocol_views(layer_views(flat, self._shapes))
            state.update({f"{prefix}.{k}": v.copy() for k, v in views.items()})
        moments = [protocol_views(layer_views(flat, self._shapes))
                   for flat in (self._exp_avg, self._exp_avg_sq)]
        for name in self._names:
            state[f"adam.{name}.exp_avg"] = moments[0][name].copy()
            state[f"adam.{name}.exp_avg_sq"] = moments[1][name].copy()
            state[f"adam.{name}.step"] = np.array(float(self._adam_step), dtype=np.float32)
        state["n_updates"] = self.n_updates
        return state

    def load_state_dict(self, state: Mapping[str, np.ndarray | int]) -> None:
        """Restore from `state_dict()` output (this one's or TorchDQN's, same arch)."""
        expected = {f"{prefix}.{n}" for prefix in ("online", "target") for n in self._names}
        expected |= {f"adam.{n}.{slot}" for n in self._names for slot in _ADAM_SLOTS} | {"n_updates"}
        if set(state) != expected:
            raise ValueError(f"NumpyDQN state: missing {sorted(expected - set(state))}, "
                             f"unexpected {sorted(set(state) - expected)}")
        n_updates = int(state["n_updates"])
        if n_updates < 0:
            raise ValueError(f"NumpyDQN state: n_updates must be >= 0, got {n_updates}")
        steps = {float(np.asarray(state[f"adam.{n}.step"])) for n in self._names}
        step = steps.pop()
        if steps or step < 0 or step != int(step):
            raise ValueError("NumpyDQN state: Adam steps must be one int >= 0 shared by all "
                             "parameters (this backend steps them together)")
        for prefix, flat in (("online", self._online), ("target", self._target)):
            self._write(layer_views(flat, self._shapes),
                        {n: state[f"{prefix}.{n}"] for n in self._names}, f"state {prefix}")
        for slot, flat in (("exp_avg", self._exp_avg), ("exp_avg_sq", self._exp_avg_sq)):
            self._write(layer_views(flat, self._shapes),
                        {n: state[f"adam.{n}.{slot}"] for n in self._names}, f"state adam {slot}")
        self._adam_step = int(step)
        self.n_updates = n_updates

    def _write(self, layers: Layers, params: Mapping[str, np.ndarray], what: str) -> None:
        """Copy protocol-named arrays into `layers`, checking names, shapes, float32, finiteness."""
        own = protocol_views(layers)
        if set(params) != set(own):
            raise ValueError(f"{what}: names {sorted(params)} do not match the network's "
                             f"{sorted(own)}")
        for name, view in own.items():
            value = np.asarray(params[name])
            if value.shape != view.shape or value.dtype != np.float32:
                raise ValueError(f"{what}[{name!r}]: expected {view.shape} float32, "
                                 f"got {value.shape} {value.dtype}")
            if not np.isfinite(value).all():
                raise ValueError(f"{what}[{name!r}]: contains non-finite values")
        for name, view in own.items():
            view[...] = params[name]

    def _al_buffers(self, n: int) -> list[np.ndarray]:
        """Target activations for cat(obs, next_obs) (2n rows), for advantage learning."""
        key = -n
        if key not in self._scratch:
            widths = [w.shape[0] for w, _ in self._layers]
            self._scratch[key] = (np.empty(0, np.float32), [],
                                  [np.empty((2 * n, w), np.float32) for w in widths])
        return self._scratch[key][2]

    def _buffers(self, n: int) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        """cat(obs, next_obs), online activations (2n rows) and target activations (n rows)."""
        if n not in self._scratch:
            widths = [w.shape[0] for w, _ in self._layers]
            self._scratch[n] = (np.empty((2 * n, self.arch.in_shape[0]), np.float32),
                                [np.empty((2 * n, w), np.float32) for w in widths],
                                [np.empty((n, w), np.float32) for w in widths])
        return self._scratch[n]
