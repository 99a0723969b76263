"""How near its arithmetic one learner update runs: updates/s against the rate of the same GEMMs
(or convolutions) done bare, in the same run.

An update's arithmetic is its matrix products. For the rays network (``dueling_mlp``) they are
exactly these, for a batch of B and the layer widths d, h1..hL, 1+A (``numpy_dqn``'s layout;
torch does the same products through autograd):

* the online net forward over cat(s, s'): 2B rows (the s' rows pick double DQN's argmax);
* the target net forward over s' (B rows), or over cat(s, s') (2B rows) when the config uses the
  target net on s too (advantage learning, Munchausen);
* the backward over B rows: each layer's weight gradient (as many multiply-adds as its forward)
  and every layer's input gradient except the first's.

"Bare" is that list of products alone, on preallocated buffers, in the backend's own library
(numpy's BLAS for numpy-dqn, torch's for torch-dqn) and the faster of the two (the stricter
limit). The limit in updates/s is 1 / (bare seconds of one update's products); the fraction is
updates/s over that limit. Update and bare runs alternate, so machine load hits both alike:
the fraction is a ratio within one run, its rates are not figures to carry to another machine.

For the pixel network the products are convolutions and linears; its bare reference is the
network's own forward passes (no grad) and one forward + backward through autograd of the same
ops, in torch, without the optimiser or the target arithmetic. FLOPs count 2 per multiply-add.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import numpy as np

GemmShape = tuple[int, int, int, bool, bool]
"""(M, K, N, a_transposed, b_transposed): C (M, N) = op(A) op(B), op(A) (M, K)."""


def mlp_sizes(arch) -> list[int]:  # type: ignore[no-untyped-def]
    """d, h1, .., hL, 1 + A: the widths the rays network's products run between."""
    return [arch.in_shape[0], *arch.hidden, 1 + arch.n_actions]


def uses_target_on_s(config) -> bool:  # type: ignore[no-untyped-def]
    return bool(config.al_alpha or config.munchausen_tau)


def mlp_gemms(arch, config, batch: int) -> list[GemmShape]:  # type: ignore[no-untyped-def]
    """The products of one rays update, in the order numpy_dqn does them (module docstring)."""
    sizes = mlp_sizes(arch)
    layers = list(zip(sizes[:-1], sizes[1:]))
    shapes: list[GemmShape] = [(2 * batch, k, n, False, True) for k, n in layers]  # online
    rows = 2 * batch if uses_target_on_s(config) else batch
    shapes += [(rows, k, n, False, True) for k, n in layers]  # target
    for i in range(len(layers) - 1, -1, -1):  # backward, head first
        k, n = layers[i]
        shapes.append((n, batch, k, True, False))  # dW = upstream^T inputs
        if i:
            shapes.append((batch, n, k, False, False))  # dx = upstream W
    return shapes


def flops(shapes: list[GemmShape]) -> int:
    return sum(2 * m * k * n for m, k, n, _, _ in shapes)


def numpy_bare(shapes: list[GemmShape]) -> Callable[[], None]:
    """The products on preallocated float32 numpy buffers, with the update's transposes."""
    rng = np.random.default_rng(0)
    ops = []
    for m, k, n, ta, tb in shapes:
        a = rng.standard_normal((k, m) if ta else (m, k), dtype=np.float32)
        b = rng.standard_normal((n, k) if tb else (k, n), dtype=np.float32)
        ops.append((a.T if ta else a, b.T if tb else b, np.empty((m, n), np.float32)))

    def run() -> None:
        for a, b, out in ops:
            np.matmul(a, b, out=out)
    return run


def torch_bare(shapes: list[GemmShape], device: str = "cpu") -> Callable[[], None]:
    import torch

    gen = torch.Generator().manual_seed(0)
    ops = []
    for m, k, n, ta, tb in shapes:
        a = torch.randn((k, m) if ta else (m, k), generator=gen).to(device)
        b = torch.randn((n, k) if tb else (k, n), generator=gen).to(device)
        ops.append((a.t() if ta else a, b.t() if tb else b, torch.empty((m, n), device=device)))

    def run() -> None:
        for a, b, out in ops:
            torch.mm(a, b, out=out)
    return run


def cnn_flops(arch, config, batch: int) -> int:  # type: ignore[no-untyped-def]
    """2 x multiply-adds of one pixel update: forwards as in `mlp_gemms`, backward 2x forward
    over B (weight and input gradients; the first conv's input gradient is not needed)."""
    from protocol.models import CNNS

    convs, width = CNNS[arch.name]
    c, h, w = arch.in_shape
    per_row, first = 0, 0
    for _, out, kernel, stride in convs:
        h, w = (h - kernel) // stride + 1, (w - kernel) // stride + 1
        macs = out * h * w * c * kernel * kernel
        first = first or macs
        per_row += macs
        c = out
    features = c * h * w
    per_row += 2 * features * width + width * (1 + arch.n_actions)
    target_rows = 2 * batch if uses_target_on_s(config) else batch
    forward_rows = 2 * batch + target_rows  # online on s (with grad) and s', target
    return 2 * (forward_rows * per_row + batch * (2 * per_row - first))


def cnn_bare(arch, batch: int, target_on_s: bool, device: str = "cpu") -> Callable[[], None]:  # type: ignore[no-untyped-def]
    """The pixel network's forwards and one backward through autograd, nothing else."""
    import torch

    from learner.backends.torch_dqn import build_network

    online = build_network(arch, np.random.default_rng(0), device)
    target = build_network(arch, np.random.default_rng(1), device)
    target.requires_grad_(False)
    gen = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (batch, *arch.in_shape), generator=gen, dtype=torch.uint8)
    x = online.prepare(obs.to(device))
    rows = torch.cat([x, x]) if target_on_s else x

    def run() -> None:
        with torch.no_grad():
            online.body(x)
            target.body(rows)
        online.body(x).sum().backward()
        for p in online.parameters():
            p.grad = None
    return run


def alternate(named: dict[str, tuple[Callable[[], None], int]], repeats: int,
              sync: Callable[[], None] = lambda: None) -> dict[str, float]:
    """Calls/s of each callable, median of ``repeats`` rounds that run them in turn."""
    for fn, count in named.values():  # warm-up
        for _ in range(max(2, count // 10)):
            fn()
    rates: dict[str, list[float]] = {name: [] for name in named}
    for _ in range(repeats):
        for name, (fn, count) in named.items():
            sync()
            start = time.perf_counter()
            for _ in range(count):
                fn()
            sync()
            rates[name].append(count / (time.perf_counter() - start))
    return {name: statistics.median(values) for name, values in rates.items()}


def rays_rows(config, repeats: int, updates: int = 300,  # type: ignore[no-untyped-def]
              warm: int = 1500) -> list[dict[str, object]]:
    """One row per backend: updates/s, MFLOP, the bare rates and the fraction of the limit."""
    from benchmarks.learner_speed import filled_replay
    from game.config import EnvConfig, env_spec
    from learner.backends.numpy_dqn import NumpyDQN
    from learner.backends.torch_dqn import TorchDQN
    from protocol.messages import arch_for

    arch = arch_for(env_spec(EnvConfig(obs="rays")), config.hidden, "auto")
    replay = filled_replay("rays", 3000)
    rng = np.random.default_rng(0)
    batches = [replay.sample(config.batch_size, rng, config.n_step, config.gamma)
               for _ in range(updates)]
    shapes = mlp_gemms(arch, config, config.batch_size)
    work = flops(shapes)
    backends = {"numpy-dqn": NumpyDQN(arch, config, seed=0),
                "torch-dqn": TorchDQN(arch, config, seed=0)}
    calls: dict[str, tuple[Callable[[], None], int]] = {}
    for name, backend in backends.items():
        # Trained first: after ~1,000 updates dead units' Adam moments have decayed to where
        # the arithmetic is slow unless flushed (learner/backends/flush.py), as in a real run.
        for k in range(warm):
            backend.update(batches[k % len(batches)])
        it = iter(batches * (repeats + 2))  # a fresh batch per call, the same ones for both
        calls[name] = (lambda b=backend, it=it: b.update(next(it)), updates)
    calls["bare numpy"] = (numpy_bare(shapes), updates)
    calls["bare torch"] = (torch_bare(shapes), updates)
    rates = alternate(calls, repeats)
    best = max(rates["bare numpy"], rates["bare torch"])
    rows = []
    for name in backends:
        own = rates["bare numpy" if name == "numpy-dqn" else "bare torch"]
        rows.append({"network": arch.name, "backend": name, "updates_per_s": rates[name],
                     "mflop": work / 1e6, "bare_numpy_gflops": rates["bare numpy"] * work / 1e9,
                     "bare_torch_gflops": rates["bare torch"] * work / 1e9,
                     "fraction_own": rates[name] / own, "fraction": rates[name] / best})
    return rows


def pixel_row(config, repeats: int, updates: int, device: str = "cpu") -> dict[str, object]:  # type: ignore[no-untyped-def]
    """The Mnih 2013 pixel update on torch-dqn against its bare convolutions."""
    import torch

    from benchmarks.learner_speed import filled_replay
    from game.config import EnvConfig, env_spec
    from learner.backends.torch_dqn import TorchDQN
    from protocol.messages import arch_for

    arch = arch_for(env_spec(EnvConfig(obs="pixels")), config.hidden, "mnih2013_dueling_cnn")
    replay = filled_replay("pixels", 600)
    rng = np.random.default_rng(0)
    batches = [replay.sample(config.batch_size, rng) for _ in range(updates)]
    backend = TorchDQN(arch, config, seed=0, device=device)
    it = iter(batches * (repeats + 2))
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    rates = alternate({"torch-dqn": (lambda: backend.update(next(it)), updates),
                       "bare": (cnn_bare(arch, config.batch_size, uses_target_on_s(config),
                                         device), updates)}, repeats, sync)
    work = cnn_flops(arch, config, config.batch_size)
    return {"network": arch.name, "backend": "torch-dqn", "updates_per_s": rates["torch-dqn"],
            "mflop": work / 1e6, "bare_torch_gflops": rates["bare"] * work / 1e9,
            "fraction": rates["torch-dqn"] / rates["bare"]}


def main(repeats: int = 5, device: str = "cpu") -> list[dict[str, object]]:
    import torch

    from benchmarks.common import cpu_model
    from experiment.design.config import quick_profile, pixels_profile

    torch.set_num_threads(1)
    rays_cfg, pixel_cfg = quick_profile().learner.dqn, pixels_profile().learner.dqn
    print(f"how near its arithmetic one update runs ({cpu_model()}, 1 thread, {device}); "
          f"medians of {repeats} alternating rounds; batch {rays_cfg.batch_size}; rays after "
          "1,500 updates of training")
    rows = rays_rows(rays_cfg, repeats) if device == "cpu" else []
    for row in rows:
        print(f"  rays   {row['backend']:9s} {row['updates_per_s']:7.0f} updates/s  "
              f"{row['mflop']:.1f} MFLOP  bare GEMMs: numpy {row['bare_numpy_gflops']:.0f}, "
              f"torch {row['bare_torch_gflops']:.0f} GFLOP/s  -> {100 * row['fraction']:.0f}% "
              f"of the limit ({100 * row['fraction_own']:.0f}% of its own library's)")
    pixel = pixel_row(pixel_cfg, repeats, 20 if device == "cpu" else 200, device)
    print(f"  pixels torch-dqn {pixel['updates_per_s']:7.1f} updates/s  {pixel['mflop']:.0f} MFLOP"
          f"  bare convolutions {pixel['bare_torch_gflops']:.0f} GFLOP/s  -> "
          f"{100 * pixel['fraction']:.0f}% of the limit")
    print("  (the limit: the update's own products done bare, alternating with the updates; "
          "goal 60% for rays)")
    return [*rows, pixel]


if __name__ == "__main__":
    main()
