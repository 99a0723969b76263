"""The networks a game acts with: checked once, when they arrive, then evaluated unchecked.

``Network``
    The student's weights, from a Welcome or a WeightsMsg. ``Network.arrived`` checks them against
    the run's ArchSpec (``protocol.messages.check_weights``: names and shapes in wire order, a
    ``ProtocolError("mismatch")`` otherwise; ``protocol.models.check_params``: float32) when the
    uplink hands them over; every forward pass after that runs ``protocol.models.forward``
    without checks.
``Expert``
    The network followed on the transfer branch of ε_T-greedy (``game/policy.py`` picks one of its
    ``top_k`` best actions). ``Expert.load`` reads its checkpoint (``protocol.checkpoint``
    checks its layout and finiteness) and refuses, with a ``CheckpointError``, one that does not
    take this game's observations or has another number of actions.

An observation needs no check per step either: the network's ``in_shape`` and ``n_actions`` are
the game's EnvSpec's (the uplink refuses a Welcome whose network does not fit, ``Expert.load``
an expert), so its dtype follows too (a CNN takes the pixels' uint8, an MLP the rays' float32),
and the env gives exactly those observations.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.checkpoint import CheckpointError, load_weights
from protocol.messages import EnvSpec, Weights, check_weights
from protocol.models import ArchSpec, check_params, forward


@dataclass(frozen=True)
class Network:
    """A network whose parameters fit its ``arch`` (checked once, by whoever built it)."""

    arch: ArchSpec
    params: Mapping[str, np.ndarray]
    version: int = 0  # [frames] the Weights.version it came as (0: the initial weights)

    @classmethod
    def arrived(cls, weights: Weights, arch: ArchSpec) -> Network:
        """The network of ``weights``, checked against ``arch``: the one check they get."""
        check_weights(weights, arch)
        check_params(arch, weights.params)
        return cls(arch, dict(weights.params), weights.version)

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q(obs, .) of one observation (no batch axis) -> (A,) float32."""
        return forward(self.arch, self.params, obs[None])[0]


@dataclass(frozen=True)
class Expert(Network):
    """The expert network of the transfer branch, as loaded from ``path``."""

    path: str = ""  # the checkpoint, as the config names it

    @classmethod
    def load(cls, path: str, spec: EnvSpec) -> Expert:
        """The expert in checkpoint ``path``; CheckpointError unless it fits ``spec``."""
        arch, params, _ = load_weights(Path(path))
        if tuple(arch.in_shape) != spec.obs_shape or arch.n_actions != spec.n_actions:
            raise CheckpointError(f"expert {path} takes {arch.in_shape} -> "
                                  f"{arch.n_actions} actions, but this game gives "
                                  f"{spec.obs_shape} and has {spec.n_actions} actions")
        return cls(arch, params, 0, path)
