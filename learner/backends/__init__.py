"""Training backends: what trains the network, behind one contract.

A backend receives mini-batches (``learner.replay.Batch``) and must produce weights in the
protocol's layout (``protocol.models``), whatever framework it trains with; the server owns the
transport, replay and pacing. Backends are imported lazily by name, so importing this package
does not pull in torch.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Mapping
from typing import Protocol

import numpy as np

from learner.config import DQNConfig
from learner.replay import Batch
from protocol.models import ArchSpec


class NonFiniteUpdate(RuntimeError):
    """An update whose loss or gradient norm is not finite. A backend raises it before it
    changes anything (weights, optimiser, target network, counters), so the weights in force are
    the last good ones; the server then stops the run (never publishing or saving NaN)."""


def check_finite(n_updates: int, loss: float, grad_norm: float) -> None:
    """NonFiniteUpdate unless the update about to be applied has a finite loss and gradient."""
    if not (math.isfinite(loss) and math.isfinite(grad_norm)):
        raise NonFiniteUpdate(f"update {n_updates + 1}: the loss ({loss}) or the gradient norm "
                              f"({grad_norm}) is not finite; it was not applied")


class Backend(Protocol):
    """What the learner server needs from a backend."""

    batch_size: int  # [transitions] per update, which the server samples
    n_updates: int  # updates done so far
    # |y - Q(s, a)| (B,) of the last update's batch [scaled reward units]; prioritised replay
    # reads it, and weighs each sample's loss by Batch.weights when the batch has them.
    td_errors: np.ndarray

    def update(self, batch: Batch) -> dict[str, float]:
        """One step; raises NonFiniteUpdate, having changed nothing, when its loss or gradient
        is not finite."""
        ...

    def params(self) -> dict[str, np.ndarray]:
        """The policy's weights (the online network's, or the target's if
        ``DQNConfig.policy_net`` is "target"), float32, in the protocol's order."""
        ...

    def load_params(self, params: Mapping[str, np.ndarray]) -> None:
        """Set the online and target weights (a student starting from an expert)."""
        ...

    def state_dict(self) -> dict[str, np.ndarray | int]:
        """Everything needed to resume: weights, optimiser state, counters; numpy and ints only,
        so that a checkpoint needs no pickle."""
        ...

    def load_state_dict(self, state: Mapping[str, np.ndarray | int]) -> None: ...


#: name -> "module:class"; the class is called as cls(arch, config, seed=..., device=...).
BACKENDS = {
    "torch-dqn": "learner.backends.torch_dqn:TorchDQN",  # pixels and rays, CPU or GPU
    "numpy-dqn": "learner.backends.numpy_dqn:NumpyDQN",  # rays only, no torch: its own backward pass
}
DEFAULT_BACKEND = "torch-dqn"  # a run's backend unless told (a resumed run: its state's)
#: name -> what it is, in one line (``learner --list-backends``); one for every backend.
DESCRIPTIONS = {
    "torch-dqn": "dueling double DQN in torch: pixels and rays, CPU or GPU",
    "numpy-dqn": "the same update in plain numpy, backward pass by hand: rays only, no torch",
}


def make_backend(name: str, arch: ArchSpec, config: DQNConfig, seed: int, device: str) -> Backend:
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; known backends: {', '.join(sorted(BACKENDS))}")
    module, cls = BACKENDS[name].split(":")
    return getattr(importlib.import_module(module), cls)(arch, config, seed=seed, device=device)
