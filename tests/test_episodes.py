"""The one episode loop (``experiment.runs.evaluate.play_episodes``) that demo, a task's levels,
greedy evaluation and a fresh greedy video share: it plays as the loops it replaced did, and
keeps what each of them needs."""

import numpy as np
import pytest

from experiment.runs.evaluate import constant_policy, play_episodes, random_policy
from game.env import CollisionAvoidanceEnv


def _by_hand(env, choose, episodes, seed):
    """The loop as demo and the task levels wrote it before they shared one."""
    results = []
    observation, _ = env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            observation, _ = env.reset()
        total, done, actions, info = 0.0, False, [], {}
        while not done:
            action = choose(observation)
            observation, reward, terminated, truncated, info = env.step(action)
            actions.append(action)
            total += reward
            done = terminated or truncated
        results.append((tuple(actions), total, info["outcome"], info["steps"]))
    return results


@pytest.mark.parametrize("policy, choose", [
    (lambda: random_policy(np.random.default_rng(5)),
     lambda: (lambda rng: lambda _: int(rng.integers(7)))(np.random.default_rng(5))),
    (lambda: constant_policy(3), lambda: lambda _: 3),
])
def test_the_episode_loop_plays_as_the_loops_it_replaced(policy, choose):
    played = [(e.actions, e.episode_return, e.info["outcome"], e.info["steps"])
              for e in play_episodes(CollisionAvoidanceEnv("target", "rays"), policy(), 4, 5)]
    assert played == _by_hand(CollisionAvoidanceEnv("target", "rays"), choose(), 4, 5)


def test_an_episode_keeps_its_layout_steps_and_values():
    env = CollisionAvoidanceEnv("source", "rays")
    episodes = list(play_episodes(env, constant_policy(3), 3, seed=1))
    assert [e.index for e in episodes] == [0, 1, 2]
    first = CollisionAvoidanceEnv("source", "rays")
    first.reset(seed=1)
    assert episodes[0].layout == first.layout  # the seed's layout, then the stream's next ones
    for e in episodes:
        assert len(e.actions) == len(e.rewards) == len(e.values) == e.info["steps"]
        assert set(e.values) == {None} and e.episode_return == sum(e.rewards, 0.0)
        assert e.outcome == e.info["outcome"] + (f"_{e.info['collided_with']}"
                                                 if e.info["collided_with"] else "")


def test_the_greedy_policy_takes_the_best_action_and_reports_its_value():
    from experiment.runs.evaluate import greedy_policy
    from protocol.models import ArchSpec, init_params, q_values

    arch = ArchSpec("dueling_mlp", (27,), 7, (16,))
    params = init_params(arch, np.random.default_rng(0))
    act = greedy_policy(arch, params)
    for seed in range(5):
        observation = np.random.default_rng(seed).uniform(-1, 1, 27).astype(np.float32)
        q = q_values(arch, params, observation[None])[0]
        action, value = act(observation)
        assert action == int(np.argmax(q)) and value == float(q[action])
