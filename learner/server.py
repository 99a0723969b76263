"""The learner process's service: handshake, ingest with a fixed update ratio, weights out.

One loop, one thread, in a fixed order, which is what makes a run reproducible:

1. Hello → check the protocol version (the codec), the EnvSpec and the config hash against this
   learner's, then Welcome (run id, architecture, weights version 0, K, lag, credit) or Error.
2. Transitions → check (shape, dtype, actions, seq, episode boundaries across batches), then for
   each transition in order: store it in replay; count the frame; every ``train_period`` frames
   (once ``learning_starts`` frames are stored) do ``updates_per_train`` updates; at every multiple
   of K frames snapshot the weights. Then Ack with the new credit. So the number of updates per
   frame is fixed by the config, whatever the relative speed of the two processes, and the game
   blocks when it is ``credit_window`` frames ahead.
3. GetWeights(v) → the snapshot taken right after frame v, as soon as it exists (deferred until
   then); GetWeights(-1) → the current weights at once (async mode).
4. Bye → Ack; the run is complete: the final checkpoint is written and the loop ends.

A bad message gets an Error reply and is otherwise ignored: the learner keeps running. A game that
says nothing for ``idle_timeout`` seconds is treated as dead and the learner stops with an error.
"""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from learner.backends import Backend
from protocol.checkpoint import save_weights
from learner.config import LearnerConfig
from learner.metrics import EpisodeLog
from learner.replay import FrameReplay
from protocol.messages import (
    Ack, Bye, EnvSpec, Error, GetWeights, Hello, Message, ProtocolError, Transitions, Weights,
    WeightsMsg, Welcome,
)
from protocol.models import ArchSpec
from protocol.progress import ProgressLine, rate
from protocol.transport import LearnerChannel


class LearnerStopped(RuntimeError):
    """The learner could not finish the run (a dead or incompatible game)."""


@dataclass
class _Session:
    identity: bytes
    game_id: str
    next_seq: int = 0
    episode_open: bool = False  # the last transition received did not end its episode


class LearnerServer:
    """Serves one game; see the module docstring."""

    def __init__(self, config: LearnerConfig, spec: EnvSpec, arch: ArchSpec, backend: Backend, *,
                 seed: int, config_hash: str, run_dir: Path, endpoint: str, weight_period: int,
                 weight_lag: int, mode: str = "deterministic", total_frames: int | None = None,
                 progress: bool = True) -> None:
        self.config = config
        self.spec = spec
        self.arch = arch
        self.backend = backend
        self.config_hash = config_hash
        self.run_dir = run_dir
        self.weight_period = weight_period
        self.weight_lag = weight_lag
        self.mode = mode
        self.total_frames = total_frames
        self.run_id = f"{run_dir.name}-{uuid.uuid4().hex[:8]}"
        self.replay = FrameReplay(config.replay_capacity, spec.frame_shape,
                                  np.dtype(spec.obs_dtype), spec.stack)
        # Sampling randomness is separate from the network's initialisation stream.
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        self.channel = LearnerChannel(endpoint, config.max_message_bytes)
        self.endpoint = self.channel.endpoint
        run_dir.mkdir(parents=True, exist_ok=True)
        self.episodes = EpisodeLog(run_dir / "episodes.jsonl")
        self.frames = 0
        self.session: _Session | None = None
        self.snapshots: dict[int, Weights] = {0: self._weights(0)}
        self.pending: list[tuple[bytes, int]] = []
        self.done = False
        self.errors_sent = 0
        self.progress = ProgressLine(progress)
        self._started = time.monotonic()
        # A line of counters about once a second: rates over any window can be read off later.
        self._metrics = (run_dir / "learner_metrics.jsonl").open("a", encoding="utf-8")
        self._metrics_at = 0.0

    # ------------------------------------------------------------------------------- loop
    def serve(self) -> None:
        """Run until the game says Bye; raises LearnerStopped on a dead or incompatible game."""
        last_message = time.monotonic()
        try:
            while not self.done:
                if not self.channel.poll(0.2):
                    silent = time.monotonic() - last_message
                    limit = self.config.idle_timeout if self.session else self.config.join_timeout
                    if silent > limit:
                        who = f"game {self.session.game_id}" if self.session else "any game"
                        raise LearnerStopped(f"no message from {who} for {silent:.0f} s "
                                             f"(limit {limit:g} s) on {self.endpoint}; stopping")
                    self._show_progress()
                    continue
                last_message = time.monotonic()
                identity, msg = self.channel.recv()
                try:
                    if isinstance(msg, ProtocolError):
                        raise msg
                    self._dispatch(identity, msg)
                except ProtocolError as exc:
                    self._reply_error(identity, exc)
                    if isinstance(msg, Hello) and self.session is None:
                        # This learner serves one game: a refused handshake ends the run on both
                        # sides with the same message, rather than a wait for a game that fits.
                        raise LearnerStopped(f"handshake refused: {exc.message}") from None
                self._show_progress()
            self._finish()
        finally:
            self.progress.close()
            self.episodes.close()
            self._metrics.close()
            self.channel.close()

    def _dispatch(self, identity: bytes, msg: Message) -> None:
        if isinstance(msg, Hello):
            self._hello(identity, msg)
            return
        session = self.session
        if session is None or session.identity != identity:
            raise ProtocolError("out_of_order", f"{msg.kind} before a successful hello", msg.kind)
        if isinstance(msg, Transitions):
            self._ingest(session, msg)
            self.channel.send(identity, Ack(next_seq=session.next_seq, credit=self._credit()))
        elif isinstance(msg, GetWeights):
            self._get_weights(identity, msg.version)
        elif isinstance(msg, Bye):
            if msg.frames != session.next_seq:
                raise ProtocolError("mismatch", f"Bye.frames: the learner received "
                                    f"{session.next_seq} transitions, the game says {msg.frames}",
                                    msg.kind)
            self.channel.send(identity, Ack(next_seq=session.next_seq, credit=self._credit()))
            self.done = True
        else:
            raise ProtocolError("unknown_kind", f"a learner does not accept {msg.kind!r}", msg.kind)

    # ------------------------------------------------------------------------------- handshake
    def _hello(self, identity: bytes, hello: Hello) -> None:
        if self.session is not None:
            raise ProtocolError("out_of_order", f"game {self.session.game_id} is already "
                                "connected; this learner serves one game", hello.kind)
        if hello.env != self.spec:
            raise ProtocolError("mismatch", f"environment differs: the game runs {hello.env}, "
                                f"the learner expects {self.spec}", hello.kind)
        if hello.mode != self.mode:
            raise ProtocolError("mismatch", f"mode differs: the game runs {hello.mode}, the learner "
                                f"{self.mode}", hello.kind)
        if hello.config_hash != self.config_hash:
            raise ProtocolError("mismatch", f"config hash differs: game {hello.config_hash}, "
                                f"learner {self.config_hash}; start both from the same config",
                                hello.kind)
        self.session = _Session(identity, hello.game_id)
        self.channel.send(identity, Welcome(
            run_id=self.run_id, arch=self.arch, weights=self.snapshots[0],
            weight_period=self.weight_period, weight_lag=self.weight_lag, credit=self._credit()))

    # ------------------------------------------------------------------------------- ingest
    def _ingest(self, session: _Session, batch: Transitions) -> None:
        batch.check(self.spec, session.next_seq)
        if session.episode_open == bool(batch.episode_start[0]) and batch.seq > 0:
            want = "continue the open episode" if session.episode_open else "start an episode"
            raise ProtocolError("bad_field", f"Transitions.episode_start: transition {batch.seq} "
                                f"must {want}", batch.kind)
        cfg = self.config
        first = iter(batch.first_frames)
        ends = batch.terminated | batch.truncated
        for i in range(len(batch.actions)):
            if batch.episode_start[i]:
                self.replay.add_first(next(first))
                self.episodes.start()
            self.replay.add_step(int(batch.actions[i]), float(batch.rewards[i]),
                                 bool(batch.terminated[i]), bool(batch.truncated[i]), batch.frames[i])
            self.frames += 1
            self.episodes.step(float(batch.rewards[i]), int(batch.branch[i]),
                               float(batch.epsilon[i]), int(batch.outcome[i]), self.frames)
            if self.frames >= cfg.learning_starts and self.frames % cfg.train_period == 0:
                for _ in range(cfg.updates_per_train):
                    self.backend.update(self.replay.sample(self.backend.batch_size, self.rng))
            if self.frames % self.weight_period == 0:
                self._snapshot()
            if cfg.checkpoint_period and self.frames % cfg.checkpoint_period == 0:
                self._save(f"frames_{self.frames:09d}")
        session.next_seq = batch.seq + len(batch.actions)
        session.episode_open = not bool(ends[-1])

    def _snapshot(self) -> None:
        self.snapshots[self.frames] = self._weights(self.frames)
        # Keep what a GetWeights can still ask for: versions >= (newest - lag - K).
        oldest = self.frames - self.weight_lag - self.weight_period
        for version in [v for v in self.snapshots if 0 < v < oldest]:
            del self.snapshots[version]
        self._serve_pending()

    def _weights(self, version: int) -> Weights:
        return Weights(version=version, arch_name=self.arch.name, params=self.backend.params())

    def _credit(self) -> int:
        return self.frames + self.config.credit_window

    # ------------------------------------------------------------------------------- weights
    def _get_weights(self, identity: bytes, version: int) -> None:
        if version == -1:
            self.channel.send(identity, WeightsMsg(weights=self._weights(self.frames)))
            return
        if version % self.weight_period:
            raise ProtocolError("bad_field", f"GetWeights.version: expected a multiple of "
                                f"weight_period {self.weight_period} or -1, got {version}",
                                "get_weights")
        if version <= self.frames and version not in self.snapshots:
            raise ProtocolError("bad_field", f"GetWeights.version {version} is too old; the "
                                f"oldest kept is {min(self.snapshots)}", "get_weights")
        self.pending.append((identity, version))
        self._serve_pending()

    def _serve_pending(self) -> None:
        still = []
        for identity, version in self.pending:
            if version in self.snapshots:
                self.channel.send(identity, WeightsMsg(weights=self.snapshots[version]))
            else:
                still.append((identity, version))
        self.pending = still

    # ------------------------------------------------------------------------------- output
    def _reply_error(self, identity: bytes, exc: ProtocolError) -> None:
        self.errors_sent += 1
        self.progress.close()
        print(f"learner: rejected a message: {exc.code}: {exc.message}", flush=True)
        self.channel.send(identity, Error.about(exc))

    def _show_progress(self, force: bool = False) -> None:
        now = time.monotonic()
        elapsed = now - self._started
        if force or now - self._metrics_at >= 1.0:
            self._metrics_at = now
            self._metrics.write(json.dumps({
                "seconds": round(elapsed, 3), "frames": self.frames,
                "updates": self.backend.n_updates, "episodes": self.episodes.episodes,
                "bytes_in": self.channel.bytes_in, "bytes_out": self.channel.bytes_out}) + "\n")
            self._metrics.flush()
        total = f"/{self.total_frames:,}" if self.total_frames else ""
        success = self.episodes.success_rate
        self.progress.update(
            f"learner | frames {self.frames:,}{total} | episodes {self.episodes.episodes:,} | "
            f"success(100) {'-' if np.isnan(success) else f'{success:.0%}'} | "
            f"{rate(self.frames, elapsed):,.0f} frames/s | "
            f"{rate(self.backend.n_updates, elapsed):,.0f} updates/s", force)

    def _save(self, name: str) -> Path:
        return save_weights(self.run_dir / "checkpoints" / f"{name}.safetensors",
                            self.arch, self.backend.params(),
                            {"version": self.frames, "config_hash": self.config_hash,
                             "task": self.spec.task, "obs_mode": self.spec.obs_mode,
                             "run_id": self.run_id})

    def _finish(self) -> None:
        self._show_progress(force=True)
        path = self._save("final")
        elapsed = time.monotonic() - self._started
        summary = {"frames": self.frames, "updates": self.backend.n_updates,
                   "episodes": self.episodes.episodes, "seconds": round(elapsed, 3),
                   "success_rate_last_100": self.episodes.success_rate,
                   "replay_bytes": self.replay.nbytes, "errors_sent": self.errors_sent,
                   "bytes_in": self.channel.bytes_in, "bytes_out": self.channel.bytes_out,
                   "final_checkpoint": str(path.relative_to(self.run_dir))}
        (self.run_dir / "learner_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
