"""The model format: which architectures exist, their parameters, and a numpy forward pass.

The protocol owns this format so that any learner backend that emits it can drive the game,
whatever framework it trains with. Parameters are float32 and use torch's conventions: a linear
weight is ``(out, in)``, a conv weight is ``(out_channels, in_channels, kh, kw)``. The order of
`param_shapes` is part of the wire layout (``Weights.params`` travels as an ordered list).

``dueling_mlp`` (ray observations; ``in_shape = (d,)`` float32, hidden sizes ``h1 .. hL``)::

    fc1.weight (h1, d)     fc1.bias (h1,)          x = relu(fc1(obs))
    fc2.weight (h2, h1)    fc2.bias (h2,)          x = relu(fc2(x))      ... one pair per layer
    value.weight (1, hL)   value.bias (1,)         V = value(x)
    advantage.weight (A, hL)  advantage.bias (A,)  Adv = advantage(x)

``mnih2013_dueling_cnn`` (pixels; the paper's network: "the same as the original DQN paper
(Mnih et al., 2013)", with the paper's dueling heads; ``in_shape = (C, H, W)`` uint8)::

    x = obs / 255                                          (float32, inside the net)
    conv1.weight (16, C, 8, 8)   conv1.bias (16,)   stride 4, no padding, relu
    conv2.weight (32, 16, 4, 4)  conv2.bias (32,)   stride 2, no padding, relu
    flatten (32, h2, w2) in C order -> F features        (84x84: 20 -> 9, F = 2592)
    value_fc.weight (256, F)      value_fc.bias (256,)      relu
    value.weight (1, 256)         value.bias (1,)           V
    advantage_fc.weight (256, F)  advantage_fc.bias (256,)  relu
    advantage.weight (A, 256)     advantage.bias (A,)       Adv

The 2013 network's one 256-unit layer becomes one 256-unit layer per stream, as Wang et al.
(2016) split the Nature network's 512-unit layer into a value and an advantage stream.

``nature_dueling_cnn`` (pixels; Mnih et al., 2015, with the same dueling heads)::

    x = obs / 255                                          (float32, inside the net)
    conv1.weight (32, C, 8, 8)   conv1.bias (32,)   stride 4, no padding, relu
    conv2.weight (64, 32, 4, 4)  conv2.bias (64,)   stride 2, no padding, relu
    conv3.weight (64, 64, 3, 3)  conv3.bias (64,)   stride 1, no padding, relu
    flatten (64, h3, w3) in C order -> F features        (84x84: 20 -> 9 -> 7, F = 3136)
    value_fc.weight (512, F)      value_fc.bias (512,)      relu
    value.weight (1, 512)         value.bias (1,)           V
    advantage_fc.weight (512, F)  advantage_fc.bias (512,)  relu
    advantage.weight (A, 512)     advantage.bias (A,)       Adv

Each spatial size is ``floor((n - kernel) / stride) + 1``. Both heads end in the dueling
combination ``Q = V + Adv - mean_a(Adv)``, so ``mean_a Q = V``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

NATURE_CONVS = (("conv1", 32, 8, 4), ("conv2", 64, 4, 2), ("conv3", 64, 3, 1))
"""(name, out_channels, kernel, stride) of the Nature DQN trunk."""
NATURE_FC = 512
"""Width of the Nature network's value_fc and advantage_fc."""
MNIH2013_CONVS = (("conv1", 16, 8, 4), ("conv2", 32, 4, 2))
"""(name, out_channels, kernel, stride) of the 2013 DQN trunk (the paper's network)."""
MNIH2013_FC = 256
"""Width of the paper network's value_fc and advantage_fc."""
CNNS: dict[str, tuple[tuple[tuple[str, int, int, int], ...], int]] = {
    "mnih2013_dueling_cnn": (MNIH2013_CONVS, MNIH2013_FC),
    "nature_dueling_cnn": (NATURE_CONVS, NATURE_FC),
}
"""Each pixel network's (trunk, stream width): the table every CNN function here reads."""
ARCH_NAMES = ("dueling_mlp", *CNNS)
PAPER_CNN = "mnih2013_dueling_cnn"
"""The pixel network a config gets unless it names one (``DQNConfig.network``)."""

Shape = tuple[int, ...]


@dataclass(frozen=True)
class ArchSpec:
    """Which network the learner trains and the game acts with.

    name: "dueling_mlp" (rays), "mnih2013_dueling_cnn" or "nature_dueling_cnn" (pixels).
    in_shape: one observation as the network sees it, e.g. (27,) or (4, 84, 84).
    n_actions: A, the number of Q-values per observation.
    hidden: MLP hidden sizes h1..hL (ignored by the CNN, still validated).
    """

    name: str
    in_shape: Shape
    n_actions: int
    hidden: Shape = (256, 256)

    def __post_init__(self) -> None:
        if self.name not in ARCH_NAMES:
            raise ValueError(f"ArchSpec.name: expected one of {ARCH_NAMES}, got {self.name!r}")
        _require_dims("ArchSpec.in_shape", self.in_shape)
        _require_dims("ArchSpec.hidden", self.hidden)
        if type(self.n_actions) is not int or self.n_actions < 1:
            raise ValueError(f"ArchSpec.n_actions: expected an int >= 1, got {self.n_actions!r}")
        if self.name == "dueling_mlp" and len(self.in_shape) != 1:
            raise ValueError(f"ArchSpec.in_shape: dueling_mlp takes (d,), got {self.in_shape}")
        if self.name in CNNS:
            if len(self.in_shape) != 3:
                raise ValueError(f"ArchSpec.in_shape: {self.name} takes (C, H, W), "
                                 f"got {self.in_shape}")
            conv_output_shape(self.in_shape, self.name)  # raises when the image is too small

    @property
    def is_cnn(self) -> bool:
        """Whether the network takes uint8 pixels (a CNN) rather than float32 rays."""
        return self.name in CNNS


def _require_dims(where: str, dims: object) -> None:
    if type(dims) is not tuple or not dims or any(type(d) is not int or d < 1 for d in dims):
        raise ValueError(f"{where}: expected a non-empty tuple of ints >= 1, got {dims!r}")


def conv_output_shape(in_shape: Shape, name: str = "nature_dueling_cnn") -> Shape:
    """(channels, h, w) that network ``name``'s trunk makes of a (C, H, W) input: (64, 7, 7) for
    the Nature network at 84x84, (32, 9, 9) for the paper's."""
    convs = CNNS[name][0]
    _, h, w = in_shape
    for layer, _, kernel, stride in convs:
        h, w = (h - kernel) // stride + 1, (w - kernel) // stride + 1
        if h < 1 or w < 1:
            raise ValueError(f"ArchSpec.in_shape: {in_shape} is too small for {name}'s {layer} "
                             f"(kernel {kernel})")
    return (convs[-1][1], h, w)


def param_shapes(arch: ArchSpec) -> list[tuple[str, Shape]]:
    """Every parameter's name and shape, in wire order (see the module docstring)."""
    shapes: list[tuple[str, Shape]] = []

    def linear(name: str, out: int, fan_in: int) -> None:
        shapes.extend([(f"{name}.weight", (out, fan_in)), (f"{name}.bias", (out,))])

    if arch.name == "dueling_mlp":
        sizes = (arch.in_shape[0], *arch.hidden)
        for i in range(1, len(sizes)):
            linear(f"fc{i}", sizes[i], sizes[i - 1])
        linear("value", 1, sizes[-1])
        linear("advantage", arch.n_actions, sizes[-1])
        return shapes
    convs, fc = CNNS[arch.name]
    channels = arch.in_shape[0]
    for name, out, kernel, _ in convs:
        shapes += [(f"{name}.weight", (out, channels, kernel, kernel)), (f"{name}.bias", (out,))]
        channels = out
    features = math.prod(conv_output_shape(arch.in_shape, arch.name))
    for head, width in (("value", 1), ("advantage", arch.n_actions)):
        linear(f"{head}_fc", fc, features)
        linear(head, width, fc)
    return shapes


def init_params(arch: ArchSpec, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Fresh float32 parameters, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases.

    That is the bound torch's default Linear/Conv2d init gives both (kaiming_uniform, a=sqrt(5)).
    """
    params: dict[str, np.ndarray] = {}
    fan_in = 1
    for name, shape in param_shapes(arch):
        if name.endswith(".weight"):
            fan_in = math.prod(shape[1:])  # the bias that follows reuses its weight's fan-in
        bound = 1.0 / math.sqrt(fan_in)
        params[name] = rng.uniform(-bound, bound, size=shape).astype(np.float32)
    return params


def q_values(arch: ArchSpec, params: Mapping[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """Q(s, .) for a batch: obs (B, *in_shape), uint8 (CNN) or float32 (MLP) -> (B, A) float32.

    Raises ValueError when params or obs do not fit `arch`. A caller that acts many times with
    the same params checks them once (``check_params``) and then calls ``forward``.
    """
    check_params(arch, params)
    check_obs(arch, obs)
    return forward(arch, params, obs)


def check_params(arch: ArchSpec, params: Mapping[str, np.ndarray]) -> None:
    """Raises ValueError unless ``params`` hold every parameter of ``arch`` in its layout."""
    for name, shape in param_shapes(arch):
        p = params.get(name)
        if p is None or p.shape != shape or p.dtype != np.float32:
            got = "missing" if p is None else f"{p.shape} {p.dtype}"
            raise ValueError(f"params[{name!r}]: expected {shape} float32, got {got}")


def check_obs(arch: ArchSpec, obs: np.ndarray) -> None:
    """Raises ValueError unless ``obs`` is a batch of ``arch``'s observations."""
    want = np.uint8 if arch.is_cnn else np.float32
    if obs.dtype != want or obs.shape[1:] != arch.in_shape or obs.ndim != len(arch.in_shape) + 1:
        raise ValueError(f"obs: expected (B, *{arch.in_shape}) {np.dtype(want)}, "
                         f"got {obs.shape} {obs.dtype}")


def forward(arch: ArchSpec, params: Mapping[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """``q_values`` without its checks: for params already checked and obs known to fit."""
    if arch.is_cnn:
        # NHWC inside the trunk: the im2col windows then come out in torch's (C, kh, kw) order.
        x = (obs.astype(np.float32) / np.float32(255.0)).transpose(0, 2, 3, 1)
        for name, _, _, stride in CNNS[arch.name][0]:
            x = _relu(conv2d_nhwc(x, params[f"{name}.weight"], params[f"{name}.bias"], stride))
        flat = x.transpose(0, 3, 1, 2).reshape(len(obs), -1)  # (C, h, w) in C order: the layout
        value_in = _relu(_linear(flat, params, "value_fc"))
        advantage_in = _relu(_linear(flat, params, "advantage_fc"))
    else:
        x = obs
        for i in range(1, len(arch.hidden) + 1):
            x = _relu(_linear(x, params, f"fc{i}"))
        value_in = advantage_in = x
    value = _linear(value_in, params, "value")
    advantage = _linear(advantage_in, params, "advantage")
    q = value + advantage - advantage.mean(axis=-1, keepdims=True)
    return q.astype(np.float32, copy=False)


def forward_rows(arch: ArchSpec, params: Mapping[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """``forward`` of each row of a batch of MLP observations as a batch of its own, in one call:
    row i of the result has the bits of ``forward(arch, params, obs[i:i + 1])[0]``.

    A GEMM over B rows rounds differently from the GEMV a batch of one takes (in the last bits of
    nearly every row; ``bench eval`` counts it), which can flip an argmax at a near-tie. Here
    each layer is a stacked matmul of (1, k) rows: numpy makes for every row the GEMV call, with
    the same arguments, that the batch of one makes; the bias, ReLU and dueling mean are
    elementwise or per row. The rows are copied 16-byte aligned, as a fresh batch of one is.
    """
    if arch.is_cnn:
        raise ValueError(f"forward_rows: MLPs only, got {arch.name}")
    width = -(-obs.shape[1] // 4) * 4  # float32 rows padded to a multiple of 16 bytes
    rows = np.zeros((len(obs), 1, width), dtype=np.float32)
    rows[:, 0, :obs.shape[1]] = obs
    return forward(arch, params, rows[:, :, :obs.shape[1]])[:, 0]


def conv2d_nhwc(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, stride: int) -> np.ndarray:
    """Unpadded convolution by im2col: x (B, H, W, C), weight (O, C, k, k) -> (B, Ho, Wo, O)."""
    out_channels, in_channels, kernel, _ = weight.shape
    # (B, H-k+1, W-k+1, C, k, k) view, strided down to the output grid: floor((H-k)/s)+1 rows.
    windows = sliding_window_view(x, (kernel, kernel), axis=(1, 2))[:, ::stride, ::stride]
    batch, rows, cols = windows.shape[:3]
    patches = windows.reshape(batch * rows * cols, in_channels * kernel * kernel)  # the one copy
    out = patches @ weight.reshape(out_channels, -1).T + bias
    return out.reshape(batch, rows, cols, out_channels)


def _linear(x: np.ndarray, params: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    return x @ params[f"{name}.weight"].T + params[f"{name}.bias"]


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, np.float32(0.0))

