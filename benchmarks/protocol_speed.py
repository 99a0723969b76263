"""Protocol throughput: pixel transitions/s from a game process to a learner process over TCP.

Both ends use the real stack: ``GameChannel``/``LearnerChannel``, ``Transitions`` built, encoded,
decoded and checked against the EnvSpec (shape, dtype, actions, sequence, episode flags), and
``Ack`` credits flowing back. The receiver stores nothing, so this measures the wire alone.
Target (issue 3): >= 50,000 pixel transitions/s. Each repeat moves ``frames`` transitions; the
figure is the median over repeats. ``train`` runs every run over CURVE with keys of its own
(issue 17), so the batched case is measured both ways, plain and CURVE runs alternating: the
ratio is what authentication and encryption cost the wire.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from game.config import EnvConfig, env_spec
from game.outbox import Columns
from protocol.messages import Ack, Transitions
from protocol.transport import GameChannel, LearnerChannel

ROOT = Path(__file__).resolve().parents[1]
SPEC = env_spec(EnvConfig(obs="pixels"))
WINDOW = 2_000  # [frames] credit window, as the learner's default


def _security(keys: str, role: str):  # type: ignore[no-untyped-def]
    """CURVE keys of ``experiment.runs.run.run_keys`` in directory ``keys`` ("" : none)."""
    if not keys:
        return None
    from protocol.security import ClientKeys, Security, ServerKeys

    k = Path(keys)
    if role == "learner":
        return Security(ServerKeys(k / "learner.key_secret", (k / "games",)))
    return Security(ClientKeys(k / "game-0.key_secret", k / "learner.key"))


def receiver(endpoint: str, total: int, keys: str = "") -> None:
    """The learner side: decode, check, ack with credit, until ``total`` transitions arrived."""
    channel = LearnerChannel(endpoint, security=_security(keys, "learner"))
    print("ready", flush=True)
    next_seq = 0
    while next_seq < total:
        if not channel.poll(30):
            raise SystemExit("receiver: sender went silent")
        identity, msg = channel.recv()
        assert isinstance(msg, Transitions), msg
        msg.check(SPEC, next_seq)
        next_seq += len(msg.actions)
        channel.send(identity, Ack(next_seq=next_seq, credit=next_seq + WINDOW))
    channel.close()


def _batch(rng: np.random.Generator, n: int, seq: int) -> Columns:
    box = Columns()
    frames = rng.integers(0, 256, size=(n, 84, 84), dtype=np.uint8)
    for i in range(n):
        box.frames.append(frames[i])
        box.actions.append(int(i % 7))
        box.rewards.append(-1.0)
        box.terminated.append(False)
        box.truncated.append(False)
        box.episode_start.append(seq + i == 0)
        box.branch.append(1)
        box.epsilon.append(1.0)
        box.outcome.append(0)
    if seq == 0:
        box.first_frames.append(frames[0])
    return box


def send(endpoint: str, total: int, batch: int, keys: str = "") -> float:
    """The game side: transitions/s for ``total`` transitions in messages of ``batch``."""
    rng = np.random.default_rng(0)
    boxes = [_batch(rng, batch, seq) for seq in (0, batch)]  # seq 0 starts the episode
    channel = GameChannel(endpoint, "bench", security=_security(keys, "game"))
    credit, acked, seq = WINDOW, 0, 0
    start = time.perf_counter()
    while seq < total:
        while seq + batch > credit:
            ack = channel.recv(30, "an ack")
            assert isinstance(ack, Ack)
            credit, acked = ack.credit, ack.next_seq
        box = boxes[0] if seq == 0 else boxes[1]
        # Building the message from per-step frames is part of the game's real cost.
        channel.send(box.message("bench", seq, SPEC.frame_shape, np.dtype(np.uint8)))
        seq += batch
    while acked < total:
        ack = channel.recv(30, "the final ack")
        acked = ack.next_seq  # type: ignore[union-attr]
    elapsed = time.perf_counter() - start
    channel.close()
    return total / elapsed


def run_once(total: int, batch: int, keys: str = "") -> float:
    from experiment.runs.run import free_endpoint

    endpoint = free_endpoint()
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r});"
            f"from benchmarks.protocol_speed import receiver; "
            f"receiver({endpoint!r}, {total}, {keys!r})")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    try:
        return send(endpoint, total, batch, keys)
    finally:
        proc.wait(timeout=60)


def main(frames: int = 100_000, repeats: int = 5) -> list[dict[str, object]]:
    print(f"pixel transitions/s over TCP loopback between two processes, {frames:,} per run, "
          f"median of {repeats}")
    import tempfile

    from experiment.runs.run import run_keys

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        run_keys(Path(tmp), 1)
        plain, curve = [], []
        for _ in range(repeats):  # alternating, so that machine noise hits both alike
            plain.append(run_once(frames, 50))
            curve.append(run_once(frames, 50, str(Path(tmp) / "keys")))
    ratio = statistics.median(curve) / statistics.median(plain)
    print(f"   50 per message, plain {statistics.median(plain):10,.0f}/s, CURVE (train's run "
          f"keys) {statistics.median(curve):10,.0f}/s: CURVE / plain {ratio:.2f}  (CURVE runs: "
          f"{', '.join(f'{r:,.0f}' for r in curve)})")
    rows.append({"batch": 50, "curve": True, "median": statistics.median(curve), "runs": curve,
                 "plain_median": statistics.median(plain), "ratio": ratio})
    for batch in (50, 1):
        total = frames if batch > 1 else frames // 5
        rates = [run_once(total, batch) for _ in range(repeats)]
        median = statistics.median(rates)
        mb = median * (84 * 84 + 12) / 1e6
        verdict = ("meets" if median >= 50_000 else "MISSES") + " target 50,000" if batch == 50 else \
            "(one transition per message, for reference)"
        print(f"  {batch:3d} per message: {median:10,.0f} transitions/s (~{mb:,.0f} MB/s)  runs: "
              f"{', '.join(f'{r:,.0f}' for r in rates)}  {verdict}")
        rows.append({"batch": batch, "median": median, "runs": rates})
    return rows
