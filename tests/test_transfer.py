"""Transfer: students start from the expert's weights; the game follows the expert's top actions."""

import numpy as np
import pytest

from experiment.design.config import quick_profile, with_overrides
from experiment.design.plan import PROFILES, configurations, target_config
from experiment.runs.run import build_backend
from game.config import env_spec
from protocol.checkpoint import CheckpointError, save_weights
from protocol.messages import arch_for
from protocol.models import init_params


@pytest.fixture()
def expert(tmp_path):
    arch = arch_for(env_spec(quick_profile().env))
    params = init_params(arch, np.random.default_rng(123))
    path = tmp_path / "expert.safetensors"
    save_weights(path, arch, params, {"version": 0})
    return path, arch, params


def test_copy_expert_starts_with_the_expert_weights(expert):
    path, arch, params = expert
    copy = next(c for c in configurations(PROFILES["quick"]) if c.kind == "copy_expert")
    config = target_config(PROFILES["quick"], copy, seed=3, expert=path)
    student = build_backend(config, arch, device="cpu").params()
    assert list(student) == list(params)
    assert all(np.array_equal(student[k], params[k]) for k in params)
    bootstrap = next(c for c in configurations(PROFILES["quick"]) if c.kind == "bootstrap")
    fresh = build_backend(target_config(PROFILES["quick"], bootstrap, 3, path), arch,
                          device="cpu").params()
    assert not np.array_equal(fresh["fc1.weight"], params["fc1.weight"])


def test_quick_profile_keeps_each_transfer_period_ratio_to_annealing(expert):
    path, _, _ = expert
    profile = PROFILES["quick"]
    for configuration in configurations(profile):
        config = target_config(profile, configuration, 0, path)
        assert config.env.task == "target" and config.env.obs == "rays"
        anneal = config.acting.epsilon.anneal_frames
        assert anneal == round(1_000_000 * profile.frame_scale)
        if configuration.kind == "transfer":
            ratio = config.acting.transfer.transfer_period / anneal
            assert ratio == pytest.approx(configuration.paper_transfer_period / 1_000_000)
            assert config.acting.transfer.transfer_belief == 0.9
            assert config.acting.expert == str(path) and config.learner.init_from == str(path)
        else:
            assert not config.acting.transfer.enabled
        if configuration.kind == "copy_matched":  # copy expert, exploring as 1M's ε(1 − p)
            assert config.learner.init_from == str(path) and not config.acting.expert
            assert config.acting.explore_matched.transfer_period == round(1e6 * profile.frame_scale)
            assert config.acting.explore_rate(0) == pytest.approx(0.1)  # ε 1 × (1 − 0.9)
            assert config.acting.explore_rate(anneal) == pytest.approx(0.1)  # past T_tran: ε
        frozen = config.learner.learning_starts > config.total_frames
        assert frozen == bool(configuration.twin_of)  # a twin never updates; the arm does
    by_name = {c.name: c for c in configurations(profile)}
    jsrl = target_config(profile, by_name["transfer_150k"], 0, path, student_init="random")
    assert jsrl.learner.init_from == "" and jsrl.acting.transfer.enabled


def test_paper_profile_is_the_paper_table(expert):
    path, _, _ = expert
    profile = PROFILES["paper"]
    config = target_config(profile, configurations(profile)[-1], 0, path)
    assert config.env.obs == "pixels" and profile.seeds == 10
    assert config.learner.replay_capacity == 50_000 and config.learner.dqn.batch_size == 32
    assert config.learner.dqn.gamma == 0.99 and config.learner.dqn.lr == 0.001
    assert config.acting.epsilon.anneal_frames == 1_000_000
    assert config.acting.transfer.transfer_period == 1_000_000


def test_an_expert_of_another_architecture_is_refused(tmp_path):
    pixels = arch_for(env_spec(with_overrides(quick_profile(), **{"env.obs": "pixels"}).env))
    path = tmp_path / "pixels.safetensors"
    save_weights(path, pixels, init_params(pixels, np.random.default_rng(0)), {})
    by_name = {c.name: c for c in configurations(PROFILES["quick"])}
    copy = by_name["copy_expert"]
    config = target_config(PROFILES["quick"], copy, 0, path)
    with pytest.raises(CheckpointError, match="holds a"):
        build_backend(config, arch_for(env_spec(config.env)), device="cpu")
    from game.client import GameClient

    transfer = by_name["transfer_150k"]
    config = target_config(PROFILES["quick"], transfer, 0, path)
    with pytest.raises(CheckpointError, match="expert"):
        GameClient(config.env, config.acting, seed=0, config_hash="x", endpoint="tcp://127.0.0.1:9")
