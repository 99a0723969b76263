"""The arithmetic `bench learner` holds an update to: the products it counts are the ones the
update does (checked against a count by hand and against numpy_dqn's own buffers)."""

from __future__ import annotations

import numpy as np

from benchmarks.update_limit import cnn_flops, flops, mlp_gemms, numpy_bare
from experiment.design.config import pixels_profile, quick_profile
from learner.config import DQNConfig
from protocol.models import ArchSpec

RAYS = ArchSpec("dueling_mlp", (27,), 7, (256, 256))


def test_the_rays_update_is_counted_product_by_product() -> None:
    per_row = 27 * 256 + 256 * 256 + 256 * 8  # multiply-adds of one forward row
    backward = per_row + 256 * 256 + 256 * 8  # weight gradients + input gradients past layer 1
    plain = flops(mlp_gemms(RAYS, DQNConfig(), 32))
    assert plain == 2 * (64 * per_row + 32 * per_row + 32 * backward)
    # advantage learning (the quick profile) runs the target net on s too: 32 rows more
    assert flops(mlp_gemms(RAYS, quick_profile().learner.dqn, 32)) == plain + 2 * 32 * per_row
    assert round(flops(mlp_gemms(RAYS, quick_profile().learner.dqn, 32)) / 1e6, 1) == 28.2


def test_the_bare_products_have_the_updates_shapes() -> None:
    shapes = mlp_gemms(RAYS, DQNConfig(), 32)
    assert shapes[0] == (64, 27, 256, False, True)  # online forward over cat(s, s')
    assert (256, 32, 27, True, False) in shapes  # fc1's weight gradient
    assert not any(k == 256 and n == 27 for m, k, n, _, _ in shapes)  # no input gradient of fc1
    numpy_bare(shapes)()  # runs with those shapes and transposes


def test_the_pixel_update_counts_convolutions_from_the_network_table() -> None:
    arch = ArchSpec("mnih2013_dueling_cnn", (4, 84, 84), 7)
    conv1 = 16 * 20 * 20 * 4 * 8 * 8
    conv2 = 32 * 9 * 9 * 16 * 4 * 4
    per_row = conv1 + conv2 + 2 * 2592 * 256 + 256 * 8
    config = pixels_profile().learner.dqn
    rows = 4 * 32 if config.al_alpha else 3 * 32
    assert cnn_flops(arch, config, 32) == 2 * (rows * per_row + 32 * (2 * per_row - conv1))
    assert np.isclose(cnn_flops(arch, DQNConfig(), 32) / cnn_flops(arch, DQNConfig(), 16), 2)
