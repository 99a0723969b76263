"""The learner's durable record: its state written and restored, the end of a run.

Part of ``LearnerServer`` (``learner/server.py``), which mixes this class in: it gathers the
server's parts into ``learner/resume.py``'s ``Parts`` (weights, optimiser, replay, generator,
counters, streams), writes them atomically (``learner/state.py``) and restores them, and at the
end writes the final checkpoint and ``learner_summary.json``, which says whether the run got
its budget and, if not, the command that goes on (``resume_command``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from learner.resume import Parts, capture, restore
from learner.state import completion, save_state
from protocol.checkpoint import snapshots


class Persistence:
    """States, resume and the run's end for ``LearnerServer``; see the module docstring."""

    def resume_command(self) -> str:
        """The command that goes on from this learner's state, with every option the games need
        to find it again (its endpoint; the key options, if it had any)."""
        keys = self.security.keys if self.security else None
        own = keys is not None and Path(keys.secret_file).parent == self.run_dir / "keys"
        keys = ("" if own else " and the same --keys/--allow-keys options" if keys
                else " --insecure" if self.security and self.security.insecure
                else " --no-authentication")
        return (f"launch.py learner --resume {self.run_dir} --endpoint {self.endpoint}"
                f"{keys}")

    def _parts(self) -> Parts:
        """This learner's state, part by part (``learner/resume.py``)."""
        return Parts(arch=self.arch, run_id=self.trainer.run_id, config_hash=self.config_hash,
                     backend_name=self.backend_name, frames=self.frames,
                     errors_sent=self.errors_sent, degraded=self.book.degraded,
                     bytes_in=self.channel.bytes_in, bytes_out=self.channel.bytes_out,
                     snapshots=self.book.snapshots, streams=self.streams, backend=self.backend,
                     replay=self.replay, rng=self.trainer.rng, episodes=self.episodes,
                     accounting=self.accounting)

    def _save_state_if_due(self) -> None:
        if self.durable.due(self.frames, self.config.state_period):
            self._save_state()

    def _save_state(self) -> Path:
        """Write the whole learner state (``learner/resume.py``); what it holds becomes durable."""
        arrays, state = capture(self._parts(), self.run_dir,
                                (self.episodes.file, self.output.metrics_file))
        path = save_state(self.run_dir, self.frames, arrays, state, keep=self.config.states_kept)
        self.durable.wrote(path, self.frames, self.streams)
        return path

    def _restore(self, path: Path, arrays: dict, state: dict) -> None:  # type: ignore[type-arg]
        parts = self._parts()
        restore(parts, arrays, state)
        self.trainer.run_id, self.trainer.frames = parts.run_id, parts.frames
        self.errors_sent = parts.errors_sent
        self.book.snapshots, self.book.degraded = parts.snapshots, parts.degraded
        self.channel.bytes_in, self.channel.bytes_out = parts.bytes_in, parts.bytes_out
        # Snapshots past the state are the dead learner's: this one writes its own (the same
        # weights if its games are the same processes; the evaluator tells).
        for frame, snapshot in snapshots(self.run_dir):
            if frame > self.frames:
                snapshot.unlink(missing_ok=True)
        self.durable.resumed(path, self.frames, self.streams)
        self._say(f"resumed from {path}: {self.frames:,} frames, {self.backend.n_updates:,} "
                  f"updates, {self.episodes.episodes:,} episodes; waiting for the game(s) at "
                  f"{self.endpoint}")

    def _finish(self) -> None:
        self._show_progress(force=True)
        if self.frames != self.durable.frames or self.durable.path is None:
            self._save_state()  # an incomplete run too can go on with --resume
        path = self.trainer.finish()
        elapsed = time.monotonic() - self.accounting.started
        summary = {"frames": self.frames, "updates": self.backend.n_updates,
                   "episodes": self.episodes.episodes, "seconds": round(elapsed, 3),
                   "success_rate_last_100": self.episodes.success_rate,
                   "replay_bytes": self.replay.nbytes, "errors_sent": self.errors_sent,
                   "bytes_in": self.channel.bytes_in, "bytes_out": self.channel.bytes_out,
                   "games": len(self.streams),
                   "games_finished": sum(s.status == "finished" for s in self.streams.values()),
                   "final_checkpoint": str(path.relative_to(self.run_dir)),
                   "state": str(self.state_path.relative_to(self.run_dir))
                   if self.state_path else None}
        # Whether the run got its budget (learner/state.py): an incomplete one says why and how
        # to go on, and the learner's command exits non-zero.
        summary.update(completion(self.frames, self.total_frames, summary["games_finished"],
                                  self._refused, self.resume_command()))
        (self.run_dir / "learner_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
