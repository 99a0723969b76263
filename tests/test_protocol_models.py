"""protocol.models: parameter layout, the numpy forward pass, and its conv against a naive loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol import ArchSpec, EnvSpec, arch_for, conv_output_shape, init_params, param_shapes, q_values
from protocol.models import CNNS, conv2d_nhwc

NATURE = ArchSpec("nature_dueling_cnn", (4, 84, 84), 5)
PAPER = ArchSpec("mnih2013_dueling_cnn", (4, 84, 84), 5)


def naive_conv(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, stride: int) -> np.ndarray:
    """The textbook loop: x (B, C, H, W), weight (O, C, k, k) -> (B, O, Ho, Wo), in float64."""
    batch, _, height, width = x.shape
    out_channels, _, k, _ = weight.shape
    rows, cols = (height - k) // stride + 1, (width - k) // stride + 1
    out = np.zeros((batch, out_channels, rows, cols))
    for b in range(batch):
        for o in range(out_channels):
            for i in range(rows):
                for j in range(cols):
                    patch = x[b, :, i * stride:i * stride + k, j * stride:j * stride + k]
                    out[b, o, i, j] = np.sum(patch.astype(np.float64) * weight[o]) + bias[o]
    return out


@pytest.mark.parametrize("d, hidden, actions", [(27, (256, 256), 5), (3, (7,), 2), (10, (8, 6, 4), 9)])
def test_mlp_param_count(d: int, hidden: tuple[int, ...], actions: int) -> None:
    shapes = param_shapes(ArchSpec("dueling_mlp", (d,), actions, hidden))
    sizes = (d, *hidden)
    h = hidden[-1]
    want = sum(a * b + b for a, b in zip(sizes, sizes[1:])) + (h + 1) + (h * actions + actions)
    assert sum(math.prod(s) for _, s in shapes) == want
    assert shapes[0] == ("fc1.weight", (hidden[0], d))
    assert [n for n, _ in shapes[-4:]] == ["value.weight", "value.bias", "advantage.weight", "advantage.bias"]


def test_nature_layout() -> None:
    assert conv_output_shape((4, 84, 84)) == (64, 7, 7)
    assert param_shapes(NATURE) == [
        ("conv1.weight", (32, 4, 8, 8)), ("conv1.bias", (32,)),
        ("conv2.weight", (64, 32, 4, 4)), ("conv2.bias", (64,)),
        ("conv3.weight", (64, 64, 3, 3)), ("conv3.bias", (64,)),
        ("value_fc.weight", (512, 3136)), ("value_fc.bias", (512,)),
        ("value.weight", (1, 512)), ("value.bias", (1,)),
        ("advantage_fc.weight", (512, 3136)), ("advantage_fc.bias", (512,)),
        ("advantage.weight", (5, 512)), ("advantage.bias", (5,)),
    ]
    assert sum(math.prod(s) for _, s in param_shapes(NATURE)) == 3_293_350  # counted by hand


def test_paper_layout() -> None:
    # Mnih et al. 2013: 16 8x8 stride 4, 32 4x4 stride 2, then 256 units (one layer per stream).
    assert conv_output_shape((4, 84, 84), "mnih2013_dueling_cnn") == (32, 9, 9)
    assert param_shapes(PAPER) == [
        ("conv1.weight", (16, 4, 8, 8)), ("conv1.bias", (16,)),
        ("conv2.weight", (32, 16, 4, 4)), ("conv2.bias", (32,)),
        ("value_fc.weight", (256, 2592)), ("value_fc.bias", (256,)),
        ("value.weight", (1, 256)), ("value.bias", (1,)),
        ("advantage_fc.weight", (256, 2592)), ("advantage_fc.bias", (256,)),
        ("advantage.weight", (5, 256)), ("advantage.bias", (5,)),
    ]
    # (16*4*64 + 16) + (32*16*16 + 32) + 2 (2592*256 + 256) + (256 + 1) + (5*256 + 5), by hand
    assert sum(math.prod(s) for _, s in param_shapes(PAPER)) == 4_112 + 8_224 + 1_327_616 + 257 + 1_285


@pytest.mark.parametrize("arch", [NATURE, PAPER, ArchSpec("dueling_mlp", (27,), 5),
                                  ArchSpec("dueling_mlp", (4,), 2, (3,))], ids=lambda a: a.name)
def test_init_params_fit_the_layout(arch: ArchSpec) -> None:
    params = init_params(arch, np.random.default_rng(0))
    assert [(n, p.shape) for n, p in params.items()] == param_shapes(arch)
    assert all(p.dtype == np.float32 for p in params.values())
    weight = params[param_shapes(arch)[0][0]]
    assert np.abs(weight).max() <= 1 / math.sqrt(math.prod(weight.shape[1:]))
    again = init_params(arch, np.random.default_rng(0))
    assert all(np.array_equal(params[n], again[n]) for n in params)


def observations(arch: ArchSpec, batch: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if arch.is_cnn:
        return rng.integers(0, 256, (batch, *arch.in_shape), dtype=np.uint8)
    return rng.standard_normal((batch, *arch.in_shape)).astype(np.float32)


@pytest.mark.parametrize("arch", [NATURE, PAPER, ArchSpec("dueling_mlp", (27,), 4, (16, 8))],
                         ids=lambda a: a.name)
def test_q_values_shape_dtype_and_dueling_identity(arch: ArchSpec) -> None:
    params = init_params(arch, np.random.default_rng(0))
    obs = observations(arch, 3)
    q = q_values(arch, params, obs)
    assert q.shape == (3, arch.n_actions) and q.dtype == np.float32
    # With the advantage stream zeroed every action's Q is V; the dueling mean must recover it.
    no_advantage = dict(params, **{"advantage.weight": np.zeros_like(params["advantage.weight"]),
                                   "advantage.bias": np.zeros_like(params["advantage.bias"])})
    value = q_values(arch, no_advantage, obs)
    assert np.allclose(value, value[:, :1])
    np.testing.assert_allclose(q.mean(axis=1), value[:, 0], rtol=1e-5, atol=1e-5)
    assert not np.allclose(q, value)  # the advantage stream does matter


def test_tiny_mlp_by_hand() -> None:
    arch = ArchSpec("dueling_mlp", (2,), 2, (2,))
    params = {
        "fc1.weight": np.array([[1, -1], [0.5, 2]], np.float32), "fc1.bias": np.array([0, -1], np.float32),
        "value.weight": np.array([[2, 1]], np.float32), "value.bias": np.array([0.5], np.float32),
        "advantage.weight": np.array([[1, 0], [0, 1]], np.float32),
        "advantage.bias": np.array([0, 1], np.float32),
    }
    # h = relu([1 - 2, 0.5 + 4 - 1]) = [0, 3.5]; V = 3.5 + 0.5 = 4; Adv = [0, 4.5], mean 2.25.
    q = q_values(arch, params, np.array([[1, 2]], np.float32))
    np.testing.assert_allclose(q, [[1.75, 6.25]], rtol=1e-6)


@pytest.mark.parametrize("k, stride, size",
                         [(3, 1, (7, 9)), (4, 2, (11, 10)), (8, 4, (21, 23)), (3, 2, (3, 3))])
def test_im2col_conv_matches_naive_loop(k: int, stride: int, size: tuple[int, int]) -> None:
    rng = np.random.default_rng(k * 10 + stride)
    x = rng.standard_normal((2, 3, *size)).astype(np.float32)
    weight = rng.standard_normal((5, 3, k, k)).astype(np.float32)
    bias = rng.standard_normal(5).astype(np.float32)
    got = conv2d_nhwc(x.transpose(0, 2, 3, 1), weight, bias, stride).transpose(0, 3, 1, 2)
    np.testing.assert_allclose(got, naive_conv(x, weight, bias, stride), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("name, grid", [("nature_dueling_cnn", (64, 2, 3)),
                                        ("mnih2013_dueling_cnn", (32, 4, 5))])
def test_cnn_forward_matches_a_naive_reference(name: str, grid: tuple[int, int, int]) -> None:
    # A non-square input leaves a non-square map, so a wrong flatten order would show.
    arch = ArchSpec(name, (4, 44, 52), 3)
    assert conv_output_shape(arch.in_shape, name) == grid
    params = init_params(arch, np.random.default_rng(2))
    obs = observations(arch, 2)
    x = obs / 255.0
    for name, _, _, stride in CNNS[arch.name][0]:
        x = np.maximum(naive_conv(x, params[f"{name}.weight"], params[f"{name}.bias"], stride), 0)
    flat = x.reshape(len(obs), -1)

    def head(name: str) -> np.ndarray:
        weight = params[f"{name}_fc.weight"].astype(np.float64)
        hidden = np.maximum(flat @ weight.T + params[f"{name}_fc.bias"], 0)
        return hidden @ params[f"{name}.weight"].T.astype(np.float64) + params[f"{name}.bias"]

    value, advantage = head("value"), head("advantage")
    want = value + advantage - advantage.mean(axis=1, keepdims=True)
    np.testing.assert_allclose(q_values(arch, params, obs), want, rtol=1e-4, atol=1e-5)


def test_q_values_rejects_what_does_not_fit() -> None:
    params = init_params(NATURE, np.random.default_rng(0))
    with pytest.raises(ValueError, match="obs"):
        q_values(NATURE, params, np.zeros((1, 4, 84, 84), np.float32))  # pixels travel as uint8
    with pytest.raises(ValueError, match="obs"):
        q_values(NATURE, params, np.zeros((4, 84, 84), np.uint8))  # no batch axis
    with pytest.raises(ValueError, match="conv2.bias"):
        wrong = dict(params, **{"conv2.bias": np.zeros(63, np.float32)})
        q_values(NATURE, wrong, np.zeros((1, 4, 84, 84), np.uint8))


@pytest.mark.parametrize("kwargs, field", [
    (dict(name="resnet", in_shape=(4,), n_actions=2), "ArchSpec.name"),
    (dict(name="dueling_mlp", in_shape=(4, 4), n_actions=2), "ArchSpec.in_shape"),
    (dict(name="dueling_mlp", in_shape=(4,), n_actions=0), "ArchSpec.n_actions"),
    (dict(name="dueling_mlp", in_shape=(4,), n_actions=2, hidden=(True,)), "ArchSpec.hidden"),
    (dict(name="dueling_mlp", in_shape=[4], n_actions=2), "ArchSpec.in_shape"),
    (dict(name="nature_dueling_cnn", in_shape=(4, 84), n_actions=2), "ArchSpec.in_shape"),
    (dict(name="nature_dueling_cnn", in_shape=(4, 35, 84), n_actions=2), "too small"),
    (dict(name="mnih2013_dueling_cnn", in_shape=(4, 84, 19), n_actions=2), "too small"),
])
def test_arch_spec_validation(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        ArchSpec(**kwargs)


def test_smallest_images_the_document_states() -> None:
    # PROTOCOL.md, ArchSpec: H, W >= 20 for mnih2013_dueling_cnn, >= 36 for nature_dueling_cnn.
    assert conv_output_shape((4, 20, 20), "mnih2013_dueling_cnn") == (32, 1, 1)
    assert conv_output_shape((4, 36, 36), "nature_dueling_cnn") == (64, 1, 1)


def test_arch_for() -> None:
    pixels = EnvSpec("lane_keep", "pixels", (4, 84, 84), (84, 84), "uint8", 5, 4)
    rays = EnvSpec("lane_keep", "rays", (27,), (27,), "float32", 3, 1)
    assert arch_for(pixels) == ArchSpec("mnih2013_dueling_cnn", (4, 84, 84), 5)  # the paper's
    assert arch_for(pixels, network="nature_dueling_cnn") == NATURE
    assert arch_for(rays, hidden=(64,)) == ArchSpec("dueling_mlp", (27,), 3, (64,))
    with pytest.raises(ValueError, match="takes pixels, but the game gives rays"):
        arch_for(rays, network="mnih2013_dueling_cnn")
    with pytest.raises(ValueError, match="takes rays, but the game gives pixels"):
        arch_for(pixels, network="dueling_mlp")
    with pytest.raises(ValueError, match="network: expected"):
        arch_for(pixels, network="resnet")
