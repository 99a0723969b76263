"""Shared helpers for benchmarks: one-core pinning and medians of repeated runs."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable


def pin_to_one_core() -> int | None:
    """Pin this process to one CPU (the last one it may use); returns it, or None if unsupported."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def median_rate(work: Callable[[], int], repeats: int) -> tuple[float, list[float]]:
    """Run ``work`` (which returns how many items it did) ``repeats`` times; items/s median, all."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        items = work()
        rates.append(items / (time.perf_counter() - start))
    return statistics.median(rates), rates


def cpu_model() -> str:
    """The CPU's model name (``protocol.provenance.cpu``; "unknown CPU" where none is found):
    every figure names the machine it ran on."""
    from protocol.provenance import cpu

    return cpu()["model_name"] or "unknown CPU"
