"""Dueling double DQN in torch, emitting the parameter layout owned by `protocol.models`.

Networks: `dueling_mlp` (rays), `mnih2013_dueling_cnn` (the paper's) and `nature_dueling_cnn`
(pixels, uint8 in, /255 inside the net), laid out exactly as the `protocol.models` docstring says;
the module attribute names (fc1, ..., value, advantage; conv1, conv2[, conv3], value_fc, value,
advantage_fc, advantage) are the parameter
names, and their registration order is the wire order of `protocol.models.param_shapes`.
Initial weights come from `protocol.models.init_params` with a numpy Generator seeded by
`TorchDQN(seed=...)`, so the global torch RNG is never touched (modules are built on the meta
device and then filled).

One `TorchDQN.update(batch)` is one Adam step:

    y    = reward_scale * r + gamma * (1 - terminated) * Q_target(s', argmax_a Q_online(s', a))
           - al_alpha * (max_b Q_target(s, b) - Q_target(s, a))      (advantage learning; 0: off)
    (k-step returns: r is the batch's discounted k-step sum and gamma its gamma^k, Batch.discount;
    Munchausen, munchausen_tau > 0: `learner.targets.munchausen_target` instead of the max term)
    loss = mean_B Huber_delta(Q_online(s, a) - y)      (config.loss "huber")
         or mean_B (Q_online(s, a) - y)^2             (config.loss "squared", the paper's)
    clip the global gradient L2 norm to grad_clip_norm; Adam step;
    every target_update_period updates: target <- target + tau (online - target)
        (tau = target_tau; 1 is a hard copy).

A truncated (time-limit) step bootstraps like any non-terminal one; only `terminated` stops it.

Choices the paper (Liu & Jin) leaves open, made in `DQNConfig`:
    target_update_period = 1000 updates: hard sync as in Nature DQN, whose 10,000 frames at one
        update per 4 frames is 2,500 updates; 1,000 tracks faster for our shorter runs.
    grad_clip_norm = 10: guards against the occasional huge gradient of a -900 crash early on;
        in practice Huber already bounds per-sample gradients, so it rarely binds.
    reward_scale = 0.01: the game's rewards are +200 (goal), -900 (crash), -1 (step). Scaled to
        +2 / -9 / -0.01, Q stays O(1..10), the Huber loss (delta=1) is quadratic for ordinary
        TD errors instead of being pure L1 on errors of hundreds, and Adam's lr=1e-3 is a
        sensible step for outputs of that size. The greedy policy is unchanged by the scale.
    Adam eps is DQNConfig.adam_eps (torch's default 1e-8 unless set); no weight decay; loss is
        the batch mean.
`update` reports loss in scaled units and q_mean (mean Q(s, a) of the batch) in game reward
units, i.e. divided back by reward_scale. Determinism: on CPU, the same seed and the same
batches give bit-identical parameters. Thread count is the caller's business.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from learner.backends import check_finite
from learner.backends.flush import flush_denormals
from learner.backends.torch_mlp import FlatMLPUpdate
from learner.backends.torch_targets import munchausen_target, td_target  # noqa: F401 (re-exported)
from learner.config import DEVICES, DQNConfig
from learner.replay import Batch
from protocol.models import ArchSpec, CNNS, conv_output_shape, init_params, param_shapes


def _dueling(value: torch.Tensor, advantage: torch.Tensor) -> torch.Tensor:
    return value + advantage - advantage.mean(dim=1, keepdim=True)


class DuelingMLP(nn.Module):
    """`dueling_mlp`: obs (B, d) float32 -> Q (B, A)."""

    def __init__(self, in_features: int, hidden: tuple[int, ...], n_actions: int) -> None:
        super().__init__()
        sizes = (in_features, *hidden)
        for i in range(1, len(sizes)):
            setattr(self, f"fc{i}", nn.Linear(sizes[i - 1], sizes[i]))
        self.value = nn.Linear(sizes[-1], 1)
        self.advantage = nn.Linear(sizes[-1], n_actions)
        # A plain list (not a ModuleList) so the parameter names stay fc1, fc2, ...
        self._trunk = [getattr(self, f"fc{i}") for i in range(1, len(sizes))]

    def prepare(self, obs: torch.Tensor) -> torch.Tensor:
        """The network's input as ``body`` takes it: rays go in as they are."""
        return obs

    def body(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self._trunk:
            x = F.relu(layer(x))
        return _dueling(self.value(x), self.advantage(x))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(self.prepare(obs))


class DuelingCNN(nn.Module):
    """A pixel network of `protocol.models.CNNS` (`mnih2013_dueling_cnn`, `nature_dueling_cnn`):
    obs (B, C, H, W) uint8 -> Q (B, A)."""

    def __init__(self, name: str, in_shape: tuple[int, int, int], n_actions: int) -> None:
        super().__init__()
        convs, width = CNNS[name]
        channels = in_shape[0]
        for layer, out, kernel, stride in convs:
            setattr(self, layer, nn.Conv2d(channels, out, kernel, stride))
            channels = out
        features = math.prod(conv_output_shape(in_shape, name))
        self.value_fc = nn.Linear(features, width)
        self.value = nn.Linear(width, 1)
        self.advantage_fc = nn.Linear(features, width)
        self.advantage = nn.Linear(width, n_actions)
        self._convs = [getattr(self, layer) for layer, *_ in convs]
        self.channels_last = False  # set by build_network with the weights' memory format

    def prepare(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8 pixels -> float32 / 255 (the numpy forward's division), in the weights' memory
        format. ``update`` prepares a batch once for the three networks' passes over it."""
        if self.channels_last:  # convert the uint8 input (a quarter of the float bytes)
            obs = obs.contiguous(memory_format=torch.channels_last)
        return obs.to(torch.float32).div_(255.0)

    def body(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self._convs:
            x = F.relu(conv(x))
        # C order (channels, h, w), as the protocol lays it out (.reshape: a channels-last
        # activation is not contiguous in that order, and flatten's view would fail).
        x = x.reshape(len(x), -1)
        value = self.value(F.relu(self.value_fc(x)))
        return _dueling(value, self.advantage(F.relu(self.advantage_fc(x))))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(self.prepare(obs))


def build_network(arch: ArchSpec, rng: np.random.Generator | None = None,
                  device: torch.device | str = "cpu") -> nn.Module:
    """The torch network for `arch`, with `protocol.models.init_params(arch, rng)` weights.

    rng=None leaves all parameters zero: a placeholder that `import_params` will fill (a target
    net, a net receiving an expert's weights). Never touches the global torch RNG.
    """
    with torch.device("meta"):  # no default init, so no draw from the global torch RNG
        if arch.name == "dueling_mlp":
            net: nn.Module = DuelingMLP(arch.in_shape[0], tuple(arch.hidden), arch.n_actions)
        elif arch.name in CNNS:
            net = DuelingCNN(arch.name, tuple(arch.in_shape), arch.n_actions)
        else:
            raise ValueError(f"arch.name: unknown architecture {arch.name!r}")
    net = net.to_empty(device=device)
    if isinstance(net, DuelingCNN) and torch.device(device).type == "cpu":
        # NHWC convolutions: 1.33x the updates/s of NCHW for the paper's network on one CPU
        # thread (``launch.py bench learner``); the same float32 arithmetic in another order.
        net = net.to(memory_format=torch.channels_last)
        net.channels_last = True
    if rng is None:
        with torch.no_grad():
            for p in net.parameters():
                p.zero_()
    else:
        import_params(net, init_params(arch, rng))
    names = [name for name, _ in net.named_parameters()]
    expected = [name for name, _ in param_shapes(arch)]
    if names != expected:  # a guard on this module's own code, kept out of `assert` so -O keeps it
        raise RuntimeError(f"module layout {names} drifted from protocol {expected}")
    return net


def export_params(net: nn.Module) -> dict[str, np.ndarray]:
    """Parameters as CPU float32 C-contiguous numpy copies, in protocol (registration) order."""
    return {name: _numpy(p) for name, p in net.named_parameters()}


def import_params(net: nn.Module, params: Mapping[str, np.ndarray]) -> None:
    """Copy `params` into `net`; names, shapes and dtype (float32) must match exactly, all finite."""
    own = dict(net.named_parameters())
    if set(params) != set(own):
        raise ValueError(f"params: names {sorted(params)} do not match the network's {sorted(own)}")
    for name, p in own.items():
        value = np.asarray(params[name])
        if value.shape != tuple(p.shape) or value.dtype != np.float32:
            raise ValueError(f"params[{name!r}]: expected {tuple(p.shape)} float32, got {value.shape} {value.dtype}")
        if not np.isfinite(value).all():
            raise ValueError(f"params[{name!r}]: contains non-finite values")
    with torch.no_grad():
        for name, p in own.items():
            p.copy_(torch.from_numpy(np.ascontiguousarray(params[name])))


def torch_device(device: str) -> torch.device:
    """The torch device for "auto" (cuda when available), "cpu" or "cuda"."""
    if device not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {device!r}")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' was asked for but torch sees no CUDA device")
    return torch.device(device)


_ADAM_SLOTS = ("exp_avg", "exp_avg_sq", "step")


class TorchDQN:
    """Online and target dueling networks with Adam; see the module docstring for the update.

    Args:
        arch: the network (`protocol.models.ArchSpec` or anything with its four fields).
        config: hyper-parameters.
        seed: seeds the initial weights (a local numpy Generator); same seed, same weights.
        device: "auto", "cpu" or "cuda".
    """

    def __init__(self, arch: ArchSpec, config: DQNConfig, seed: int, device: str = "cpu",
                 autograd: bool = False) -> None:
        self.arch = arch
        self.config = config
        self.device = torch_device(device)
        self.batch_size = config.batch_size
        self.online = build_network(arch, np.random.default_rng(seed), self.device)
        self.target = build_network(arch, None, self.device)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        # The fused kernel does one pass over all parameters instead of a Python loop over each
        # tensor: about 25% more updates/s for the small rays MLP on one CPU thread.
        self._optim = torch.optim.Adam(self.online.parameters(), lr=config.lr, eps=config.adam_eps,
                                       fused=True)
        # The rays MLP trains without autograd (learner/backends/torch_mlp.py): the same numbers,
        # about 1.6 times the updates/s. ``autograd=True`` keeps the module path (its reference).
        self._flat = FlatMLPUpdate(self.online, self.target, config, self.device) \
            if arch.name == "dueling_mlp" and not autograd else None
        self._obs_dtype = np.uint8 if arch.name in CNNS else np.float32
        self.n_updates = 0  # [updates] Adam steps taken
        self.td_errors = np.zeros(0, np.float32)  # [scaled] |y - Q(s, a)| of the last update

    def update(self, batch: Batch) -> dict[str, float]:
        """One Adam step on the batch; returns loss [scaled], q_mean [reward units], grad_norm.
        On the CPU, with subnormals flushed to zero (`learner.backends.flush`)."""
        with flush_denormals():
            return self._update(batch)

    def _update(self, batch: Batch) -> dict[str, float]:
        batch.check_fits(tuple(self.arch.in_shape), self.arch.n_actions, self._obs_dtype)
        cfg = self.config
        online, target_net = self.online, self.target
        # Each batch is converted once (pixels: to float32 / 255), not once per network pass.
        obs = online.prepare(self._tensor(batch.obs))
        next_obs = online.prepare(self._tensor(batch.next_obs))
        actions = self._tensor(batch.actions)
        if self._flat is not None:
            return self._flat_update(batch, obs, next_obs, actions)
        with torch.no_grad():
            if cfg.al_alpha or cfg.munchausen_tau:  # the target net on s too
                q_target_s, next_q_target = target_net.body(obs), target_net.body(next_obs)
            else:
                next_q_target = target_net.body(next_obs)
            target = self._targets(batch, actions, lambda: online.body(next_obs),
                                   q_target_s if cfg.al_alpha or cfg.munchausen_tau else None,
                                   next_q_target)
        q = online.body(obs).gather(1, actions[:, None]).squeeze(1)
        if batch.weights is not None:  # prioritised replay: each sample's loss weighted
            weights = self._tensor(batch.weights)
            losses = F.mse_loss(q, target, reduction="none") if cfg.loss == "squared" else \
                F.huber_loss(q, target, delta=cfg.huber_delta, reduction="none")
            loss = (weights * losses).mean()
        elif cfg.loss == "squared":
            loss = F.mse_loss(q, target)
        else:
            loss = F.huber_loss(q, target, delta=cfg.huber_delta)
        self.td_errors = (q.detach() - target).abs().cpu().numpy()
        self._optim.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.online.parameters(), cfg.grad_clip_norm,
                                             foreach=True)
        loss_value, norm = loss.item(), float(grad_norm)
        if not (math.isfinite(loss_value) and math.isfinite(norm)):
            self._optim.zero_grad(set_to_none=True)
            check_finite(self.n_updates, loss_value, norm)  # raises: nothing was changed
        self._optim.step()
        self.n_updates += 1
        self._sync_target()
        return {"loss": loss_value, "q_mean": q.detach().mean().item() / cfg.reward_scale,
                "grad_norm": norm}

    def _targets(self, batch: Batch, actions: torch.Tensor, next_q_online, q_target_s,  # type: ignore[no-untyped-def]
                 next_q_target: torch.Tensor) -> torch.Tensor:
        """y (B,) of the module docstring; ``next_q_online`` is called only where needed."""
        cfg = self.config
        rewards = self._tensor(batch.rewards) * cfg.reward_scale
        terminated = self._tensor(batch.terminated)
        gamma = cfg.gamma if batch.discount is None else self._tensor(batch.discount)
        if cfg.munchausen_tau:
            target = munchausen_target(rewards, q_target_s, next_q_target, actions, terminated,
                                       gamma, cfg.munchausen_tau, cfg.munchausen_alpha,
                                       cfg.munchausen_clip)
        else:
            target = td_target(rewards, next_q_online(), next_q_target, terminated, gamma)
        if cfg.al_alpha:
            gap = q_target_s.max(dim=1).values - q_target_s.gather(1, actions[:, None])[:, 0]
            target = target - cfg.al_alpha * gap
        return target

    def _flat_update(self, batch: Batch, obs: torch.Tensor, next_obs: torch.Tensor,
                     actions: torch.Tensor) -> dict[str, float]:
        """The rays update without autograd (`torch_mlp.FlatMLPUpdate`)."""
        assert self._flat is not None
        with torch.no_grad():
            loss, norm, q_mean, td = self._flat.update(
                batch, obs, next_obs, actions,
                lambda q_next, q_ts, q_tn: self._targets(batch, actions, lambda: q_next, q_ts,
                                                         q_tn), self.n_updates)
        self.td_errors = td.cpu().numpy()
        self.n_updates += 1
        self._sync_target()
        return {"loss": loss, "q_mean": q_mean / self.config.reward_scale, "grad_norm": norm}

    def _sync_target(self) -> None:
        cfg = self.config
        if self.n_updates % cfg.target_update_period == 0:
            if self._flat is not None:
                self._flat.sync_target(cfg.target_tau)
            elif cfg.target_tau == 1.0:
                self.target.load_state_dict(self.online.state_dict())
            else:  # Polyak: target += tau (online - target), float32 like numpy_dqn's
                with torch.no_grad():
                    for t, o in zip(self.target.parameters(), self.online.parameters()):
                        t.add_((o - t).mul_(cfg.target_tau))

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Online Q(s, .) for a numpy batch (B, *in_shape) -> (B, A) float32."""
        with torch.no_grad():
            return self.online(self._tensor(np.asarray(obs))).cpu().numpy()

    def params(self) -> dict[str, np.ndarray]:
        """The policy's weights (online, or target if ``config.policy_net`` says so), CPU float32
        copies in protocol order (what the game acts with)."""
        return export_params(self.target if self.config.policy_net == "target" else self.online)

    def load_params(self, params: Mapping[str, np.ndarray]) -> None:
        """Set online AND target weights (e.g. a student starting from an expert).

        Optimiser moments and n_updates are left as they are; start from a fresh TorchDQN when
        a clean optimiser is wanted.
        """
        import_params(self.online, params)
        import_params(self.target, params)

    def state_dict(self) -> dict[str, np.ndarray | int]:
        """Everything to resume training, as numpy arrays plus the int n_updates (no pickle)."""
        state: dict[str, np.ndarray | int] = {}
        for prefix, net in (("online", self.online), ("target", self.target)):
            state.update({f"{prefix}.{k}": v for k, v in export_params(net).items()})
        if self._flat is not None:
            state.update(self._flat.adam_state([n for n, _ in self.online.named_parameters()]))
        for name, p in self.online.named_parameters() if self._flat is None else ():
            slots = self._optim.state.get(p, {})
            # Before the first step Adam has no state; zeros with step 0 behave the same.
            state[f"adam.{name}.exp_avg"] = _numpy(slots.get("exp_avg", torch.zeros_like(p)))
            state[f"adam.{name}.exp_avg_sq"] = _numpy(slots.get("exp_avg_sq", torch.zeros_like(p)))
            state[f"adam.{name}.step"] = np.array(float(slots.get("step", 0.0)), dtype=np.float32)
        state["n_updates"] = self.n_updates
        return state

    def load_state_dict(self, state: Mapping[str, np.ndarray | int]) -> None:
        """Restore from `state_dict()` output (same arch); the config in force stays this one's."""
        names = [name for name, _ in self.online.named_parameters()]
        expected = {f"{prefix}.{n}" for prefix in ("online", "target") for n in names}
        expected |= {f"adam.{n}.{slot}" for n in names for slot in _ADAM_SLOTS} | {"n_updates"}
        if set(state) != expected:
            raise ValueError(f"TorchDQN state: missing {sorted(expected - set(state))}, "
                             f"unexpected {sorted(set(state) - expected)}")
        n_updates = int(state["n_updates"])
        if n_updates < 0:
            raise ValueError(f"TorchDQN state: n_updates must be >= 0, got {n_updates}")
        import_params(self.online, {n: state[f"online.{n}"] for n in names})
        import_params(self.target, {n: state[f"target.{n}"] for n in names})
        if self._flat is not None:
            self._flat.load_adam_state(names, state)
            self.n_updates = n_updates
            return
        optim_state = self._optim.state_dict()
        params = dict(self.online.named_parameters())

        def moment(name: str, slot: str) -> torch.Tensor:
            # In the parameter's own memory format (channels-last conv weights), as Adam keeps it.
            value = torch.from_numpy(np.array(state[f"adam.{name}.{slot}"], np.float32))
            return torch.empty_like(params[name], device="cpu").copy_(value)

        optim_state["state"] = {
            i: {"step": torch.tensor(float(np.asarray(state[f"adam.{n}.step"])), dtype=torch.float32),
                "exp_avg": moment(n, "exp_avg"), "exp_avg_sq": moment(n, "exp_avg_sq")}
            for i, n in enumerate(names)}
        self._optim.load_state_dict(optim_state)  # moves the moments onto the parameters' device
        self.n_updates = n_updates

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array).to(self.device)


def _numpy(tensor: torch.Tensor) -> np.ndarray:
    # A copy, because .numpy() of a CPU tensor shares memory that the next Adam step overwrites.
    return tensor.detach().to("cpu", torch.float32).numpy().copy(order="C")
