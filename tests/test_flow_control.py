"""Credits, weight versions and bad messages, with one real side and one scripted side."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zmq

from experiment.design.config import config_hash, quick_profile, with_overrides
from experiment.runs.run import free_endpoint
from game.client import GameClient
from game.config import env_spec
from protocol.codec import decode, encode
from protocol.messages import (
    Ack, Bye, Error, GetWeights, Hello, Transitions, Weights, WeightsMsg, Welcome, arch_for,
)
from protocol.models import init_params
from protocol.transport import LearnerChannel

CONFIG = with_overrides(quick_profile(), **{"acting.weight_period": 100, "acting.weight_lag": 100,
                                           "acting.send_batch": 50, "total_frames": 600})


def _start_game(endpoint: str, frames: int) -> tuple[threading.Thread, dict]:
    result: dict = {}

    def play() -> None:
        client = GameClient(CONFIG.env, CONFIG.acting, seed=0, config_hash="h", endpoint=endpoint,
                            reply_timeout=10, progress=False)
        try:
            result["summary"] = client.run(frames)
        except Exception as exc:  # reported to the test thread
            result["error"] = exc

    thread = threading.Thread(target=play, daemon=True)
    thread.start()
    return thread, result


def test_game_obeys_credit_and_acts_with_the_versions_it_asked_for():
    endpoint = free_endpoint()
    channel = LearnerChannel(endpoint)
    spec = env_spec(CONFIG.env)
    arch = arch_for(spec)
    thread, result = _start_game(endpoint, 600)
    assert channel.poll(10)
    game, hello = channel.recv()
    assert isinstance(hello, Hello) and hello.env == spec and hello.mode == "deterministic"

    def weights(version: int) -> Weights:
        return Weights(version=version, arch_name=arch.name,
                       params=init_params(arch, np.random.default_rng(version)))

    channel.send(game, Welcome(run_id="t", arch=arch, weights=weights(0), weight_period=100,
                               weight_lag=100, credit=120))
    seqs, asked = [], []
    # Credit 120 lets exactly two batches of 50 through; the third must wait for an Ack.
    while len(seqs) < 2:
        assert channel.poll(10)
        _, msg = channel.recv()
        if isinstance(msg, Transitions):
            seqs.append((msg.seq, len(msg.actions)))
        elif isinstance(msg, GetWeights):
            asked.append(msg.version)
    assert seqs == [(0, 50), (50, 50)]
    time.sleep(0.5)
    while channel.poll(0):  # only the weight request for frame 100 may come meanwhile
        _, msg = channel.recv()
        assert isinstance(msg, GetWeights), f"sent past its credit: {msg.kind}"
        asked.append(msg.version)
        channel.send(game, WeightsMsg(weights=weights(msg.version)))
    next_seq = 100
    channel.send(game, Ack(next_seq=next_seq, credit=10_000, durable_seq=next_seq))
    done = False
    while not done:
        assert channel.poll(10), result
        _, msg = channel.recv()
        if isinstance(msg, Transitions):
            assert msg.seq == next_seq
            next_seq += len(msg.actions)
            channel.send(game, Ack(next_seq=next_seq, credit=10_000, durable_seq=next_seq))
        elif isinstance(msg, GetWeights):
            asked.append(msg.version)
            channel.send(game, WeightsMsg(weights=weights(msg.version)))
        elif isinstance(msg, Bye):
            assert msg.frames == next_seq == 600
            channel.send(game, Ack(next_seq=600, credit=600, durable_seq=600))
            done = True
    thread.join(10)
    channel.close()
    assert "error" not in result and result["summary"]["frames"] == 600
    # Deterministic schedule: at frame m*K the game asks for version m*K (used from m*K + lag).
    assert asked == [100, 200, 300, 400, 500]


def test_learner_answers_bad_messages_and_keeps_serving(tmp_path):
    import torch

    from learner.backends import make_backend
    from learner.server import LearnerServer

    torch.set_num_threads(1)
    config = with_overrides(CONFIG, **{"learner.learning_starts": 200})
    spec = env_spec(config.env)
    arch = arch_for(spec)
    endpoint = free_endpoint()
    server = LearnerServer(config.learner, spec, arch,
                           make_backend("torch-dqn", arch, config.learner.dqn, 0, "cpu"),
                           seed=0, config_hash="h", run_dir=tmp_path, endpoint=endpoint,
                           weight_period=100, weight_lag=100, progress=False)
    serving = threading.Thread(target=server.serve, daemon=True)
    serving.start()
    rogue = zmq.Context.instance().socket(zmq.DEALER)
    rogue.setsockopt(zmq.LINGER, 0)
    rogue.setsockopt(zmq.ROUTING_ID, b"rogue")
    rogue.connect(endpoint)

    def ask(payload: bytes) -> Error:
        rogue.send(payload)
        assert rogue.poll(5000)
        reply = decode(rogue.recv())
        assert isinstance(reply, Error)
        return reply

    assert ask(b"\x00garbage\xff").code == "bad_encoding"
    assert ask(encode(Ack(next_seq=0, credit=1))).code == "out_of_order"  # before any hello
    assert ask(encode(GetWeights(version=100))).code == "out_of_order"  # before any hello
    thread, result = _start_game(endpoint, 3000)
    deadline = time.monotonic() + 60
    while not server.sessions and time.monotonic() < deadline:  # the game is welcomed first
        time.sleep(0.05)
    assert server.sessions, "the game was not welcomed within 60 s"
    other = Hello(game_id="rogue", seed=0, config_hash="h", mode="deterministic", env=spec)
    assert ask(encode(other)).code == "out_of_order"  # one game per learner; the run goes on
    thread.join(60)
    serving.join(30)
    rogue.close()
    assert "error" not in result, result.get("error")
    assert result["summary"]["frames"] == 3000 and server.frames == 3000
    assert server.errors_sent == 4 and len(server.replay) > 2000
