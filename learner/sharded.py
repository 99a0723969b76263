"""One replay for several games: a `learner.replay.FrameReplay` shard per game, sampled as one."""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from learner.replay import Batch, FrameReplay


class ShardedReplay:
    """One replay for several games: a FrameReplay shard per game, sampled as one.

    Each game's stream goes to its own shard, so stacks never mix games or episodes however the
    games' messages interleave. A mini-batch is uniform over all stored transitions: the number
    drawn from each shard is multinomial in the shards' sizes, with shards taken in sorted game-id
    order, so sampling is deterministic for a given rng state and insertion history. With one
    shard it is exactly that shard's sampling.
    """

    def __init__(self, capacity: int, shards: int, frame_shape: tuple[int, ...],
                 frame_dtype: np.dtype | type, stack: int, priority_alpha: float = 0.0) -> None:
        if shards < 1 or capacity // shards < 2:
            raise ValueError(f"ShardedReplay: capacity {capacity} cannot be split {shards} ways")
        if priority_alpha and shards > 1:
            raise ValueError("ShardedReplay: prioritised replay serves one game only")
        self.shard_capacity = capacity // shards
        self.max_shards = shards
        self._args = (frame_shape, frame_dtype, stack, priority_alpha)
        self.shards: dict[str, FrameReplay] = {}

    def shard(self, game: str) -> FrameReplay:
        """The shard of ``game``, created at its first use."""
        if game not in self.shards:
            if len(self.shards) == self.max_shards:
                raise ValueError(f"ShardedReplay: already {self.max_shards} games")
            self.shards[game] = FrameReplay(self.shard_capacity, *self._args)
        return self.shards[game]

    def __len__(self) -> int:
        return sum(len(shard) for shard in self.shards.values())

    @property
    def nbytes(self) -> int:
        return sum(shard.nbytes for shard in self.shards.values())

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """Prioritised replay's new priorities (its one shard: see __init__)."""
        (shard,) = self.shards.values()
        shard.update_priorities(indices, td_errors)

    def sample(self, batch_size: int, rng: np.random.Generator, n_step: int = 1,
               gamma: float = 1.0) -> Batch:
        shards = [self.shards[game] for game in sorted(self.shards) if len(self.shards[game])]
        if len(shards) == 1:
            return shards[0].sample(batch_size, rng, n_step, gamma)
        if not shards:
            raise ValueError("cannot sample from a replay with no valid transitions")
        sizes = np.array([len(shard) for shard in shards], dtype=np.float64)
        counts = rng.multinomial(batch_size, sizes / sizes.sum())
        parts = [shard.sample(int(c), rng, n_step, gamma) for shard, c in zip(shards, counts)
                 if c]
        # Every column of Batch, end to end; one the shards leave out (None: discount for one
        # step, the prioritised weights and indices) stays out.
        return Batch(**{f.name: None if getattr(parts[0], f.name) is None
                        else np.concatenate([getattr(p, f.name) for p in parts])
                        for f in fields(Batch)})
