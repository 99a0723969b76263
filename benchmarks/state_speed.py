"""What a resumable learner state costs: file size and seconds to write and read it back.

A replay full at the paper's 50,000 frames (rays and pixels, random content so nothing compresses),
plus the network state of the matching backend layout (online, target, Adam moments), written
with ``learner.state.save_state`` (temporary file, fsync, rename) and read with ``load_state``
(digest checked). Medians of ``repeats`` runs.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from learner.replay import FrameReplay
from experiment.runs.run import ROOT
from learner.state import load_state, save_state
from protocol.models import ArchSpec, init_params


def _arrays(obs: str, capacity: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    if obs == "pixels":
        replay = FrameReplay(capacity, (84, 84), np.uint8, 4)
        frame = lambda: rng.integers(0, 256, (84, 84), dtype=np.uint8)  # noqa: E731
        arch = ArchSpec("nature_dueling_cnn", (4, 84, 84), 7, (256, 256))
    else:
        replay = FrameReplay(capacity, (27,), np.float32, 1)
        frame = lambda: rng.uniform(-1, 1, 27).astype(np.float32)  # noqa: E731
        arch = ArchSpec("dueling_mlp", (27,), 7, (256, 256))
    for i in range(capacity):
        if i % 100 == 0:
            replay.add_first(frame())
        replay.add_step(int(rng.integers(7)), -1.0, False, i % 100 == 99, frame())
    arrays = {f"replay/game-0/{k}": v for k, v in replay.state_dict().items()
              if isinstance(v, np.ndarray)}
    params = init_params(arch, rng)
    for prefix in ("online", "target", "adam_m", "adam_v"):
        arrays.update({f"backend/{prefix}.{k}": v for k, v in params.items()})
    return arrays


def main(repeats: int = 3, capacity: int = 50_000) -> None:
    for obs in ("rays", "pixels"):
        arrays = _arrays(obs, capacity)
        writes, reads = [], []
        # Under runs/, on the disk that run directories use (/tmp may be in memory).
        (ROOT / "runs").mkdir(exist_ok=True)
        with tempfile.TemporaryDirectory(dir=ROOT / "runs") as tmp:
            for r in range(repeats):
                t0 = time.perf_counter()
                path = save_state(Path(tmp), r, arrays, {"frames": r})
                t1 = time.perf_counter()
                load_state(path)
                reads.append(time.perf_counter() - t1)
                writes.append(t1 - t0)
            size = path.stat().st_size
        print(f"{obs:6s}: state of {size / 1e6:,.1f} MB (replay of {capacity:,} frames): write "
              f"{statistics.median(writes):.2f} s, read {statistics.median(reads):.2f} s "
              f"(medians of {repeats})", flush=True)
