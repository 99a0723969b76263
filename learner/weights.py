"""The learner's weight book: which weights a game is sent, and when (PROTOCOL.md section 6).

The book keeps the snapshots a game may still ask for and the requests it cannot answer yet; it
never sends. Each call returns the sends it makes due, as (routing id, Weights), in order; the
server sends them. The weight period K and the lag come from the run's ``WeightSchedule``
(``protocol/schedule.py``), the same object the game acts by.

The version rule: GetWeights(v) asks for the weights as they were when every game had sent v
frames. The version the run has **reached** is, in lockstep (deterministic mode, several games,
rounds not given up), the least stream position of the active games (after a restart the others
are expected back: with none active, the greatest); otherwise all frames processed.

==========================================  =================================================
GetWeights(-1)                              the current weights at once, as version ``frames``
v not a multiple of K                       refused: ``bad_field``
v past what this game has sent              refused: ``out_of_order`` (it could never be served)
v reached, no snapshot of it, not degraded  refused: ``bad_field`` (too old: pruned)
v has a snapshot                            that snapshot
degraded, v reached, no snapshot            the nearest newer snapshot's weights, or the
                                            current ones, as version v (not reproducible)
otherwise                                   pending until a snapshot of v is taken
the same request again in one session       coalesced: no second reply (v pending or sent,
                                            or -1 at a version this session was sent)
-1 when this session was sent -1 replies    coalesced: no reply (a game asks once per K of its
2 + sent // K times                         transitions; the 2 cover a request before a flush)
a snapshot of v (v > 0, a multiple of K)    taken once, when v is reached; snapshots below
                                            ``schedule.oldest_kept(v)`` are pruned (never 0)
==========================================  =================================================

**Degraded**: the lockstep rounds were given up (a game died or came back as a new process), so
versions the rounds would have made may never be taken; pending requests that the run has
reached are served from what there is.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from learner.sessions import Stream
from protocol.fields import ProtocolError
from protocol.messages import Weights
from protocol.schedule import LATEST, WeightSchedule

Params = Callable[[], dict[str, np.ndarray]]  # the backend's current parameters, on demand
Send = tuple[bytes, Weights]  # a routing id and the weights to send it


def reached(frames: int, streams: Iterable[Stream], lockstep: bool) -> int:
    """The version the run has reached (the module docstring's version rule)."""
    if not lockstep:
        return frames
    streams = list(streams)
    # Not only the connected games: after a restart the others are expected back.
    active = [s.next_seq for s in streams if s.status == "active"]
    return min(active) if active else max((s.next_seq for s in streams), default=0)


@dataclass
class WeightBook:
    """Snapshots, pending requests and the degraded fallback; see the module docstring."""

    schedule: WeightSchedule
    arch_name: str
    snapshots: dict[int, Weights] = field(default_factory=dict)  # version -> weights
    pending: list[tuple[bytes, int]] = field(default_factory=list)  # (routing id, version)
    degraded: bool = False  # lockstep rounds given up: serve reached versions from what there is
    # Per session, the requests answered, (asked, version) with asked -1 or v: a repeated
    # request is coalesced with its answer, so a flood of 36-byte GetWeights cannot queue a
    # reply of the network's size for each (at most one reply per version and session).
    served: dict[bytes, set[tuple[int, int]]] = field(default_factory=dict)

    def weights(self, version: int, params: Params) -> Weights:
        return Weights(version=version, arch_name=self.arch_name, params=params())

    def welcome(self, held: int, frames: int, params: Params) -> Weights:
        """The Welcome's weights: the initial ones for a game starting at 0, else the current."""
        weights = self.snapshots.get(0) if held == 0 else None
        return weights or self.weights(frames, params)

    def request(self, identity: bytes, version: int, sent: int, frames: int, at: int,
                params: Params) -> list[Send]:
        """GetWeights(``version``) from a game that has sent ``sent`` transitions, with
        ``frames`` processed and version ``at`` reached; ProtocolError for a refusal."""
        served = self.served.setdefault(identity, set())
        if version == LATEST:
            if (LATEST, frames) in served:
                return []  # coalesced: the same version was sent to this session already
            if sum(asked == LATEST for asked, _ in served) >= sent // self.schedule.period + 2:
                # A game asks once per K of its transitions: more is a flood, each reply the
                # network's size; coalesced (PROTOCOL.md section 9's bound per connection).
                return []
            served.add((LATEST, frames))
            return [(identity, self.weights(frames, params))]
        if not self.schedule.is_request(version):
            raise ProtocolError("bad_field", f"GetWeights.version: expected a multiple of "
                                f"weight_period {self.schedule.period} or -1, got {version}",
                                "get_weights")
        if version > sent:  # it could never be served: refused, not kept
            raise ProtocolError("out_of_order", f"GetWeights.version {version} is past the "
                                f"{sent} transitions this game has sent", "get_weights")
        if version <= at and version not in self.snapshots and not self.degraded:
            raise ProtocolError("bad_field", f"GetWeights.version {version} is too old; the "
                                f"oldest kept is {min(self.snapshots)}", "get_weights")
        if (identity, version) in self.pending or (version, version) in served:
            return []  # coalesced with the request that is pending or was answered
        self.pending.append((identity, version))
        return self.serve(at, params)

    def snapshot(self, at: int, params: Params) -> list[Send]:
        """Version ``at`` is reached: take its snapshot if it is one and not yet taken, prune
        what can no longer be asked for, and serve what waited for it."""
        if not self.schedule.is_snapshot(at) or at in self.snapshots:
            return []
        self.snapshots[at] = self.weights(at, params)
        oldest = self.schedule.oldest_kept(at)
        for old in [v for v in self.snapshots if 0 < v < oldest]:
            del self.snapshots[old]
        return self.serve(at, params)

    def degrade(self, frames: int, params: Params) -> list[Send]:
        """The lockstep rounds end for good: versions they would have made come from what
        there is; without rounds, the version reached is all ``frames`` processed."""
        self.degraded = True
        return self.serve(frames, params)

    def serve(self, at: int, params: Params) -> list[Send]:
        """The pending requests that can be answered with version ``at`` reached."""
        sends, still = [], []
        for identity, version in self.pending:
            if version in self.snapshots:
                sends.append((identity, self.snapshots[version]))
            elif self.degraded and version <= at:
                # Not reproducible any more: the nearest newer snapshot, or the current weights.
                newer = [v for v in self.snapshots if v >= version]
                weights = self.snapshots[min(newer)] if newer else self.weights(version, params)
                sends.append((identity, Weights(version=version, arch_name=self.arch_name,
                                                params=weights.params)))
            else:
                still.append((identity, version))
        self.pending = still
        for identity, weights in sends:
            self.served.setdefault(identity, set()).add((weights.version, weights.version))
        return sends

    def forget(self, identity: bytes) -> None:
        """A session ended: its requests go (a game that comes back asks again)."""
        self.pending = [(i, v) for i, v in self.pending if i != identity]
        self.served.pop(identity, None)

    def asked(self, identity: bytes) -> bool:
        """``identity`` waits for weights."""
        return any(i == identity for i, _ in self.pending)
