"""The golden vectors (protocol/vectors/): the files are what the reference code writes, the codec
decodes and re-encodes them exactly, both backends' networks compute their Q-values, and a real
learner answers every invalid frame with the code the file gives."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from protocol import MESSAGE_TYPES, ProtocolError, decode, encode
from protocol.models import ArchSpec, q_values
from protocol.vectors import (
    FILES, HERE, _describe, build, formula_obs, formula_params, q_tolerance,
)

ROOT = Path(__file__).resolve().parents[1]


def load(name: str):  # type: ignore[no-untyped-def]
    return json.loads((HERE / name).read_text())


def assert_q_close(got, want, rtol: float, what: str) -> None:  # type: ignore[no-untyped-def]
    """Within PROTOCOL.md's tolerance for forward.json, never exactly: the last digits of a
    float32 forward pass differ between CPUs (AVX2 and AVX-512 machines differ here)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, what
    off = np.abs(got - want) - q_tolerance(want, rtol)
    assert (off <= 0).all(), f"{what}: {got.tolist()} vs {want.tolist()} (rtol {rtol} of the row)"


def test_the_files_are_what_the_reference_code_writes() -> None:
    """Byte for byte, except forward.json's Q-values: they come from BLAS and SIMD code, whose
    last digits differ between CPUs, so they are compared within the file's own rtol of each
    row's largest |Q| (PROTOCOL.md, "Golden vectors"); everything else in that file exactly."""
    built = build()
    stale = "is stale: run python -m protocol.vectors"
    for name in FILES:
        kept, fresh = load(name), json.loads(json.dumps(built[name]))
        if name != "forward.json":
            assert kept == fresh, f"{name} {stale}"
            continue
        assert len(kept) == len(fresh), f"{name} {stale}"
        for old, new in zip(kept, fresh):
            assert_q_close(new["q"], old["q"], old["rtol"], f"{name} {stale}")
            assert {k: v for k, v in old.items() if k != "q"} == \
                {k: v for k, v in new.items() if k != "q"}, f"{name} {stale}"
    assert {m["kind"] for m in load("messages.json")} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("vector", load("messages.json"), ids=lambda v: v["kind"])
def test_valid_vectors_decode_to_their_fields_and_encode_back_exactly(vector) -> None:  # type: ignore[no-untyped-def]
    msg = decode(bytes.fromhex(vector["hex"]))
    assert type(msg).kind == vector["kind"]
    assert json.loads(json.dumps(_describe(msg))) == vector["fields"]
    assert encode(msg).hex() == vector["hex"]


@pytest.mark.parametrize("vector", load("invalid.json"), ids=lambda v: v["what"])
def test_invalid_vectors_get_their_code(vector) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ProtocolError) as caught:
        decode(bytes.fromhex(vector["hex"]))
    assert caught.value.code == vector["code"], caught.value.message


def test_the_session_transcript_decodes_in_order() -> None:
    session = load("session.json")
    kinds = [(frame["from"], decode(bytes.fromhex(frame["hex"])).kind) for frame in session]
    assert kinds[0] == ("game", "hello") and kinds[1] == ("learner", "welcome")
    assert kinds[-2:] == [("game", "bye"), ("learner", "ack")]
    game_kinds = {k for who, k in kinds if who == "game"}
    assert game_kinds <= {"hello", "transitions", "get_weights", "bye"}


@pytest.mark.parametrize("case", load("forward.json"), ids=lambda c: c["arch"]["name"])
def test_forward_vectors_hold_for_numpy_and_torch(case) -> None:  # type: ignore[no-untyped-def]
    import torch

    from learner.backends.torch_dqn import build_network, import_params

    a = case["arch"]
    arch = ArchSpec(a["name"], tuple(a["in_shape"]), a["n_actions"], tuple(a["hidden"]))
    params, obs = formula_params(arch), formula_obs(arch)
    want = np.array(case["q"])
    assert_q_close(q_values(arch, params, obs), want, case["rtol"], "numpy")
    net = build_network(arch)
    import_params(net, params)
    with torch.no_grad():
        got = net(torch.from_numpy(obs)).numpy()
    assert_q_close(got, want, 10 * case["rtol"], "torch")  # its own kernels: a looser bound


def test_a_real_learner_answers_every_invalid_vector_with_its_code(tmp_path: Path) -> None:
    from experiment.design.config import quick_profile, save_config
    from experiment.runs.run import free_endpoint

    config = tmp_path / "config.json"
    save_config(quick_profile(), config)
    endpoint = free_endpoint()
    learner = subprocess.Popen([sys.executable, str(ROOT / "launch.py"), "learner", "--config",
                                str(config), "--run-dir", str(tmp_path / "run"), "--endpoint",
                                endpoint, "--backend", "numpy-dqn", "--no-progress",
                                "--no-authentication"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    dealer = zmq.Context.instance().socket(zmq.DEALER)
    got = {}
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "run" / "config.json").exists():
            assert learner.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        dealer.connect(endpoint)
        for vector in load("invalid.json"):
            dealer.send(bytes.fromhex(vector["hex"]))
            assert dealer.poll(30_000), vector["what"]
            got[vector["what"]] = (decode(dealer.recv()).code, vector["code"])
    finally:
        dealer.close(linger=0)
        learner.kill()
        learner.communicate(timeout=30)
    wrong = {what: pair for what, pair in got.items() if pair[0] != pair[1]}
    assert not wrong, wrong
