"""The learner proper: transitions into the replay, updates at the config's fixed ratio, weights
to disk. It knows nothing of games' connections; the server hands it checked transitions in
the order the run fixes.

Per transition (``ingest``), in this order, which a resumed or repeated run repeats bit for bit:

1. at an episode start: the reset frame into the game's replay shard, a new episode in the log;
2. the step into the shard; ``frames`` + 1; the episode log counts it (and an episode's end);
3. once ``learning_starts`` frames are stored, every ``train_period`` frames (all games
   together): ``updates_per_train`` updates, each on a batch sampled from the whole replay with
   the run's sampling generator;
4. every ``checkpoint_period`` frames a checkpoint (``checkpoints/frames_F.safetensors``), and
   every evaluation period the weights for the evaluator (``protocol/checkpoint.py``'s
   snapshots).

So the number of updates per frame is fixed by the config, whatever the speed of the games. An
update whose numbers are not finite stops the run (``LearnerStopped``) with the last good
weights, which are never published or saved.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from learner.backends import Backend, NonFiniteUpdate
from learner.config import LearnerConfig
from learner.metrics import EpisodeLog
from learner.replay import FrameReplay
from learner.sharded import ShardedReplay
from learner.state import list_states
from protocol.checkpoint import EVAL_DIR, EVAL_END, save_weights, snapshot_path
from protocol.messages import EnvSpec, Transitions
from protocol.models import ArchSpec


class LearnerStopped(RuntimeError):
    """The learner could not finish the run (a dead or incompatible game)."""


class Trainer:
    """Replay, updates and the weights written to disk; see the module docstring."""

    def __init__(self, config: LearnerConfig, spec: EnvSpec, arch: ArchSpec, backend: Backend,
                 episodes: EpisodeLog, *, seed: int, run_dir: Path, config_hash: str,
                 run_id: str, eval_period: int) -> None:
        self.config, self.spec, self.arch, self.backend = config, spec, arch, backend
        self.episodes, self.run_dir, self.config_hash = episodes, run_dir, config_hash
        self.run_id = run_id  # named in every checkpoint
        self.eval_period = eval_period  # [frames] an evaluation snapshot every this many
        self.replay = ShardedReplay(config.replay_capacity, config.games, spec.frame_shape,
                                    np.dtype(spec.obs_dtype), spec.stack,
                                    config.dqn.priority_alpha)
        # Sampling randomness is separate from the network's initialisation stream.
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        self.frames = 0  # transitions processed, all games together
        self.last_update: dict[str, float] = {}  # the last update's loss and Q-values

    def ingest(self, shard: FrameReplay, game: str, batch: Transitions,
               each: Callable[[], object]) -> None:
        """``batch``, checked, from ``game`` into its ``shard``: steps 1 to 4 per transition,
        with ``each`` called between the updates and the files (the server counts the frame in
        its game's stream and takes a weight snapshot when one is due)."""
        cfg = self.config
        first = iter(batch.first_frames)
        for i in range(len(batch.actions)):
            if batch.episode_start[i]:
                shard.add_first(next(first))
                self.episodes.start(game)
            shard.add_step(int(batch.actions[i]), float(batch.rewards[i]),
                           bool(batch.terminated[i]), bool(batch.truncated[i]), batch.frames[i])
            self.frames += 1
            self.episodes.step(float(batch.rewards[i]), int(batch.branch[i]),
                               float(batch.epsilon[i]), int(batch.outcome[i]), self.frames, game)
            if self.frames >= cfg.learning_starts and self.frames % cfg.train_period == 0:
                for _ in range(cfg.updates_per_train):
                    self.update()
            each()
            if cfg.checkpoint_period and self.frames % cfg.checkpoint_period == 0:
                self.save(f"frames_{self.frames:09d}")
            if self.eval_period and self.frames % self.eval_period == 0:
                # The weights after exactly this many frames' updates, for the evaluator
                # (experiment/runs/evaluator.py); nothing of the run reads them back.
                self.save_to(snapshot_path(self.run_dir, self.frames))

    def update(self) -> None:
        try:
            dqn = self.config.dqn
            batch = self.replay.sample(self.backend.batch_size, self.rng, dqn.n_step, dqn.gamma)
            self.last_update = self.backend.update(batch)
            if batch.indices is not None:  # prioritised replay: the new |TD errors|
                self.replay.update_priorities(batch.indices, self.backend.td_errors)
        except NonFiniteUpdate as exc:
            # Our own numbers, not the peer's: the run stops with the last good weights, which
            # are never published or saved as final; the states on disk are untouched.
            states = list_states(self.run_dir)
            kept = f"its newest state, {states[-1]}, is intact" if states else "it has no state"
            raise LearnerStopped(f"at frame {self.frames:,}, {exc}. The run stops: no weights "
                                 f"were published or saved from it, and {kept}. Typical causes: "
                                 f"a learning rate too large for the rewards' scale, or absurd "
                                 f"values from a game") from None

    def finish(self) -> Path:
        """The run's end: the final checkpoint (its path); with evaluation the end is a point
        too, and then the evaluator is told it may finish."""
        path = self.save("final")
        if self.eval_period:
            if self.frames % self.eval_period:
                self.save_to(snapshot_path(self.run_dir, self.frames))
            # After the last snapshot: the evaluator may finish.
            end = self.run_dir / EVAL_DIR / EVAL_END
            end.parent.mkdir(exist_ok=True)
            end.write_text(json.dumps({"frames": self.frames}) + "\n")
        return path

    def save(self, name: str) -> Path:
        """A checkpoint ``checkpoints/NAME.safetensors`` of the weights now."""
        return self.save_to(self.run_dir / "checkpoints" / f"{name}.safetensors")

    def save_to(self, path: Path) -> Path:
        return save_weights(path, self.arch, self.backend.params(),
                            {"version": self.frames, "updates": self.backend.n_updates,
                             "config_hash": self.config_hash,
                             "task": self.spec.task, "obs_mode": self.spec.obs_mode,
                             "run_id": self.run_id})
