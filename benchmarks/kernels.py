"""What pinning one AVX2 kernel set changes and costs: the rays update under each setting.

    PYTHONPATH=. python benchmarks/kernels.py [--rounds 5] [--updates 500]

Each setting runs in its own process (OpenBLAS reads OPENBLAS_CORETYPE, numpy reads
NPY_DISABLE_CPU_FEATURES, only when they load), the settings alternating round by round so that
a change in the machine's load falls on all of them; the figures are medians over the rounds.
A process makes the quick profile's NumpyDQN (rays, 256-256, batch 32) from seed 0, takes
:data:`DIGEST_UPDATES` updates on fixed random batches and prints the digest of the weights
(:func:`sequence_digest`, the one ``tests/test_provenance.py`` holds), then times ``updates``
more. The settings: the machine's own, OpenBLAS's Haswell kernels, numpy's AVX-512 loops off,
and both (what ``--portable-kernels`` sets); a variable the environment sets already is left
as it is (``protocol.provenance.pin_kernels``). One BLAS thread, as in a run. A figure, not a test: nothing here passes or
fails.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DIGEST_UPDATES = 50  # [updates] in the digest the test holds
BATCHES = 8  # distinct random batches, used in turn (their sampling is not what is measured)


def update_sequence(updates: int, model=None):  # type: ignore[no-untyped-def]
    """``updates`` NumpyDQN updates of the quick profile's rays network on fixed batches from
    ``default_rng(0)``; returns the model (a given ``model`` goes on from where it is)."""
    from experiment.design.config import quick_profile
    from learner.backends.numpy_dqn import NumpyDQN
    from learner.replay import Batch
    from protocol.models import ArchSpec

    config = quick_profile().learner.dqn
    arch = ArchSpec("dueling_mlp", (27,), 7, tuple(config.hidden))
    model = model or NumpyDQN(arch, config, seed=0)
    rng = np.random.default_rng(0)
    n = config.batch_size
    batches = [Batch(obs=rng.normal(size=(n, 27)).astype(np.float32),
                     actions=rng.integers(0, 7, n),
                     rewards=rng.choice(np.array([200.0, -900.0, -1.0], np.float32), n),
                     next_obs=rng.normal(size=(n, 27)).astype(np.float32),
                     terminated=(rng.random(n) < 0.2).astype(np.float32),
                     truncated=(rng.random(n) < 0.1).astype(np.float32)) for _ in range(BATCHES)]
    for k in range(updates):
        model.update(batches[k % BATCHES])
    return model


def sequence_digest(model) -> str:  # type: ignore[no-untyped-def]
    """The evaluator's digest of the model's weights (``weights_sha256`` in eval.jsonl)."""
    from experiment.runs.evaluator import weights_digest

    return weights_digest(model.params())


def child(updates: int) -> None:
    """One setting's process: the digest, the kernels it ran, its updates/s, as a JSON line."""
    from protocol.provenance import describe, kernel_set

    model = update_sequence(DIGEST_UPDATES)
    digest = sequence_digest(model)
    start = time.perf_counter()
    update_sequence(updates, model)
    rate = updates / (time.perf_counter() - start)
    print(json.dumps({"digest": digest, "updates_per_s": rate, **kernel_set(describe())}))


def settings() -> dict[str, dict[str, str]]:
    """Setting name -> the variables it adds to this environment."""
    from protocol.provenance import PINNED_VAR, pin_kernels

    pins = {k: v for k, v in pin_kernels().items() if k != PINNED_VAR}
    return {"machine's own": {},
            **({"OPENBLAS_CORETYPE": {k: v for k, v in pins.items() if k == "OPENBLAS_CORETYPE"}}
               if "OPENBLAS_CORETYPE" in pins else {}),
            **({"NPY_DISABLE_CPU_FEATURES": {k: v for k, v in pins.items()
                                             if k == "NPY_DISABLE_CPU_FEATURES"}}
               if "NPY_DISABLE_CPU_FEATURES" in pins else {}),
            **({"both (--portable-kernels)": pins} if len(pins) == 2 else {})}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=500)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.updates)
        return
    from protocol.provenance import describe, summary_line

    print(f"machine: {summary_line(describe())}")
    runs: dict[str, list[dict]] = {name: [] for name in settings()}  # type: ignore[type-arg]
    env_of = settings()
    # One BLAS thread, as launch.py gives every process of a run (the digest depends on it).
    threads = {"OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}
    for _ in range(args.rounds):
        for name, add in env_of.items():
            out = subprocess.run([sys.executable, __file__, "--child", "--updates",
                                  str(args.updates)], env={**os.environ, **add,
                                                           "PYTHONPATH": str(ROOT), **threads},
                                 capture_output=True, text=True, check=True)
            runs[name].append(json.loads(out.stdout.splitlines()[-1]))
    base = statistics.median(r["updates_per_s"] for r in runs["machine's own"])
    print(f"{'setting':28s} {'corename':10s} {'numpy SIMD':12s} {'digest':14s} "
          f"{'updates/s':>10s} {'ratio':>6s}")
    for name, rows in runs.items():
        rate = statistics.median(r["updates_per_s"] for r in rows)
        digests = {r["digest"][:12] for r in rows}
        simd = rows[0]["numpy_simd"] or ["?"]
        print(f"{name:28s} {rows[0]['blas_corename'] or '?':10s} {simd[-1]:12s} "
              f"{','.join(sorted(digests)):14s} {rate:10.0f} {rate / base:6.2f}")


if __name__ == "__main__":
    main()
