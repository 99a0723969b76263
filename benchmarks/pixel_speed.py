"""What a pixel update costs on a CPU, and what each lever buys (issue 13).

Every figure is the learner's own update (``TorchDQN.update`` with the pixels profile's DQN:
advantage learning, a Polyak target, batch 32) on a fixed batch, in updates/s, median of
``repeats`` runs that alternate between the variants so that machine noise hits all alike:

* network: the paper's ``mnih2013_dueling_cnn`` against Nature's ``nature_dueling_cnn``;
* memory format: channels-last (NHWC, what the backend uses on a CPU) against NCHW;
* bf16 autocast: the same update under ``torch.autocast("cpu", torch.bfloat16)``; a lever we
  measure and do not use, since it changes the arithmetic the paper's float32 network does;
* threads: one update process with 2 torch threads against two processes with 1 thread each,
  run at the same time (the total of both), i.e. one run with two threads against two runs;
* replay: one ``FrameReplay.sample(32)`` of a pixel replay (stacks rebuilt from single frames),
  in ms and as a share of an update.

The update period does not change an update's cost; its lever is frames per update, which the
learner-alone stage of ``bench pipeline --profile pixels`` measures (frames/s = updates/s x
train_period), and which runs decide for learning (README, "Pixels").
"""

from __future__ import annotations

import contextlib
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NETWORKS = ("mnih2013_dueling_cnn", "nature_dueling_cnn")


def make_agent(network: str, channels_last: bool = True):  # type: ignore[no-untyped-def]
    """The pixels profile's TorchDQN for ``network`` on the CPU, optionally in NCHW."""
    import torch

    from experiment.design.config import pixels_profile
    from learner.backends.torch_dqn import TorchDQN
    from protocol.models import ArchSpec

    dqn = pixels_profile().learner.dqn
    agent = TorchDQN(ArchSpec(network, (4, 84, 84), 7), dqn, seed=0, device="cpu")
    if not channels_last:
        for net in (agent.online, agent.target):
            net.to(memory_format=torch.contiguous_format)
            net.channels_last = False
        agent._optim = torch.optim.Adam(agent.online.parameters(), lr=dqn.lr, eps=dqn.adam_eps,
                                        fused=True)
    return agent


def fixed_batch(seed: int = 0):  # type: ignore[no-untyped-def]
    from learner.replay import Batch

    rng = np.random.default_rng(seed)
    frames = lambda: rng.integers(0, 256, (32, 4, 84, 84), dtype=np.uint8)  # noqa: E731
    return Batch(obs=frames(), actions=rng.integers(0, 7, 32),
                 rewards=rng.choice(np.array([200.0, -900.0, -1.0], np.float32), 32),
                 next_obs=frames(), terminated=(rng.random(32) < 0.1).astype(np.float32),
                 truncated=np.zeros(32, np.float32))


def update_loop(network: str, updates: int, channels_last: bool = True,
                bf16: bool = False) -> float:
    """updates/s of ``updates`` updates after a warm-up (torch's thread count is the caller's)."""
    import torch

    agent, batch = make_agent(network, channels_last), fixed_batch()
    context = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext
    with context():
        for _ in range(3):
            agent.update(batch)
        start = time.perf_counter()
        for _ in range(updates):
            agent.update(batch)
    return updates / (time.perf_counter() - start)


def _child(network: str, updates: int, threads: int) -> subprocess.Popen:  # type: ignore[type-arg]
    code = (f"import sys, json, torch; sys.path.insert(0, {str(ROOT)!r}); "
            f"torch.set_num_threads({threads}); "
            f"from benchmarks.pixel_speed import update_loop; "
            f"print(json.dumps(update_loop({network!r}, {updates})))")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


def thread_lever(network: str, updates: int) -> tuple[float, float]:
    """(updates/s of one process with 2 threads, total updates/s of two 1-thread processes)."""
    one = _child(network, updates, 2)
    two_threads = json.loads(one.communicate(timeout=600)[0])
    pair = [_child(network, updates, 1) for _ in range(2)]
    total = sum(json.loads(p.communicate(timeout=600)[0]) for p in pair)
    return two_threads, total


def sample_ms(repeats: int = 200) -> float:
    """Median ms of one 32-transition sample from a pixel FrameReplay (stacks rebuilt)."""
    from benchmarks.learner_speed import filled_replay

    replay, rng, times = filled_replay("pixels", 3000), np.random.default_rng(0), []
    for _ in range(repeats):
        start = time.perf_counter()
        replay.sample(32, rng)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main(updates: int = 30, repeats: int = 3) -> dict[str, object]:
    import torch

    torch.set_num_threads(1)
    print(f"pixel update levers: updates/s at batch 32 on one CPU thread, the pixels profile's "
          f"DQN, {updates} updates per run, median of {repeats} alternating runs")
    variants = {(network, fmt, bf16): [] for network in NETWORKS
                for fmt, bf16 in (("channels-last", False), ("nchw", False),
                                  ("channels-last", True))}
    for _ in range(repeats):
        for (network, fmt, bf16), rates in variants.items():
            rates.append(update_loop(network, updates, fmt == "channels-last", bf16))
    result: dict[str, object] = {}
    for network in NETWORKS:
        cl, nchw, bf = (statistics.median(variants[(network, fmt, b)])
                        for fmt, b in (("channels-last", False), ("nchw", False),
                                       ("channels-last", True)))
        result[network] = {"channels_last": cl, "nchw": nchw, "bf16": bf}
        print(f"  {network:22s} channels-last {cl:6.1f}/s  NCHW {nchw:6.1f}/s "
              f"(channels-last x{cl / nchw:.2f})  bf16 autocast {bf:6.1f}/s (x{bf / cl:.2f}, "
              f"not used)")
    paper, nature = (result[n]["channels_last"] for n in NETWORKS)  # type: ignore[index]
    print(f"  the paper's network: x{paper / nature:.2f} the updates/s of Nature's")
    two_threads, two_runs = thread_lever(NETWORKS[0], updates * 2)
    print(f"  threads ({NETWORKS[0]}): one run with 2 threads {two_threads:6.1f}/s, two runs "
          f"with 1 thread each {two_runs:6.1f}/s in total (x{two_runs / two_threads:.2f})")
    ms = sample_ms()
    share = ms / (1e3 / paper)
    print(f"  replay: one pixel sample of 32 (stacks rebuilt) {ms:.2f} ms, {100 * share:.1f}% "
          f"of a paper-network update")
    result.update(two_threads=two_threads, two_runs=two_runs, sample_ms=ms)
    return result
