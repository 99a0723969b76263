"""A conformance kit: a scripted game that checks a learner endpoint, and a scripted learner that
checks a game. Anyone writing a backend or a game, in any language, can run it against theirs:

    python launch.py conformance learner --endpoint tcp://127.0.0.1:5555 --config run/config.json
    python launch.py conformance game --endpoint tcp://127.0.0.1:5556 --config run/config.json

Each returns a list of :class:`Check` (name, passed, detail) and prints them. What is checked:

* learner: every invalid golden vector (``protocol/vectors/invalid.json``) gets its error code;
  a frame over the size limit gets Error(too_large); a message in two ZeroMQ frames gets
  Error(bad_encoding); a garbage frame gets Error(bad_encoding); a wrong version gets Error(bad_version); a
  message before Hello gets Error(out_of_order); the Welcome's architecture fits the EnvSpec and
  its weights have the protocol's layout, version 0; transitions up to the credit are all acked,
  credits only grow and cover what was acked; an out-of-order batch gets Error(out_of_order) and
  the session goes on; transitions naming another game_id get Error(mismatch); a batch past the
  credit gets Error(out_of_order); a Bye with the wrong frame count gets Error(mismatch);
  GetWeights(K) after K frames answers version K in the layout;
  GetWeights(K + 1) gets Error(bad_field); Bye gets an Ack for every frame sent.
* game: its Hello is valid and its EnvSpec consistent; it never sends past its credit (checked
  while the credit is held back); its transitions are contiguous; its weight requests follow one
  of the two deterministic schedules of PROTOCOL.md section 6 (at frame m·K it asks for version
  m·K - lag when needed, or for m·K early); it ends with a Bye whose frame count matches.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import msgpack
import numpy as np

from protocol.codec import DEFAULT_MAX_MESSAGE_BYTES, decode, encode
from protocol.messages import (
    Ack, Bye, EnvSpec, Error, GetWeights, Hello, Message, Transitions, Weights, WeightsMsg,
    Welcome, check_weights,
)
from protocol.models import arch_for, init_params, param_shapes
from protocol.transport import GameChannel, LearnerChannel


@dataclass(frozen=True)
class Check:
    name: str
    passed: bool
    detail: str = ""


class _Report:
    def __init__(self) -> None:
        self.checks: list[Check] = []

    def check(self, name: str, passed: bool, detail: str = "") -> bool:
        self.checks.append(Check(name, bool(passed), detail))
        return bool(passed)


def random_transitions(spec: EnvSpec, game_id: str, seq: int, n: int, rng: np.random.Generator,
                       episode_open: bool) -> Transitions:
    """n valid transitions of random content (episodes end now and then)."""
    shape, dtype = spec.frame_shape, np.dtype(spec.obs_dtype)

    def frames(k: int) -> np.ndarray:
        if dtype == np.uint8:
            return rng.integers(0, 256, size=(k, *shape), dtype=np.uint8)
        return rng.uniform(-1, 1, size=(k, *shape)).astype(np.float32)

    terminated = rng.random(n) < 0.05
    start = np.concatenate([[seq == 0 or not episode_open], terminated[:-1]])
    outcome = np.where(terminated, 2, 0).astype(np.uint8)
    return Transitions(game_id=game_id, seq=seq, frames=frames(n),
                       actions=rng.integers(0, spec.n_actions, n).astype(np.uint8),
                       rewards=np.where(terminated, -900.0, -1.0).astype(np.float32),
                       terminated=terminated, truncated=np.zeros(n, bool), episode_start=start,
                       first_frames=frames(int(start.sum())),
                       branch=np.ones(n, np.uint8), epsilon=np.ones(n, np.float32),
                       outcome=outcome, blocked_seconds=0.0)


def check_learner(endpoint: str, spec: EnvSpec, config_hash: str, seed: int = 0,
                  mode: str = "deterministic", timeout: float = 60.0,
                  max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[Check]:
    """Drive the learner at ``endpoint`` as a scripted game; the learner must expect ``spec``
    and ``config_hash`` (start it from the same config; ``max_bytes`` is its size limit)."""
    report, rng = _Report(), np.random.default_rng(seed)
    channel = GameChannel(endpoint, "conformance")

    granted = [0]  # the highest credit any Ack has carried

    def ask(payload: bytes | Message | list[bytes], skip_acks: bool = False) -> Message | None:
        """Send, and return the reply; with ``skip_acks``, the first reply that is not an Ack
        (late Acks of earlier batches may come first)."""
        if isinstance(payload, list):
            channel.sock.send_multipart(payload)
        elif isinstance(payload, bytes):
            channel.sock.send(payload)
        else:
            channel.send(payload)
        while channel.poll(timeout):
            reply = decode(channel.sock.recv())
            if isinstance(reply, Ack):
                granted[0] = max(granted[0], reply.credit)
                if skip_acks:
                    continue
            return reply
        return None

    def error(reply: Message | None, code: str) -> bool:
        return isinstance(reply, Error) and reply.code == code

    try:
        # Section 3 and 4, before any session: every invalid golden vector gets its code.
        for vector in _invalid_vectors():
            reply = ask(bytes.fromhex(vector["hex"]))
            report.check(f"§3 {vector['what']} gets Error({vector['code']})",
                         error(reply, vector["code"]), repr(reply)[:120])
        reply = ask(b"\x00" * (max_bytes + 1))
        report.check(f"§3 a frame over the size limit ({max_bytes:,} bytes) gets "
                     f"Error(too_large)", error(reply, "too_large"), repr(reply)[:120])
        reply = ask([encode(GetWeights(version=0)), encode(GetWeights(version=0))])
        report.check("§2 a message in two ZeroMQ frames gets Error(bad_encoding)",
                     error(reply, "bad_encoding"), repr(reply)[:120])
        reply = ask(b"\x93not msgpack\xff")
        report.check("garbage gets Error(bad_encoding)",
                     isinstance(reply, Error) and reply.code == "bad_encoding", repr(reply)[:120])
        wrong = msgpack.packb({"v": 99, "kind": "hello", "body": {}}, use_bin_type=True)
        reply = ask(wrong)
        report.check("another protocol version gets Error(bad_version)",
                     isinstance(reply, Error) and reply.code == "bad_version", repr(reply)[:120])
        reply = ask(GetWeights(version=0))
        report.check("a message before Hello gets Error(out_of_order)",
                     isinstance(reply, Error) and reply.code == "out_of_order", repr(reply)[:120])
        welcome = ask(Hello(game_id="conformance", seed=seed, config_hash=config_hash, mode=mode,
                            env=spec))
        if not report.check("Hello gets a Welcome", isinstance(welcome, Welcome), repr(welcome)[:200]):
            return report.checks
        assert isinstance(welcome, Welcome)
        arch = welcome.arch
        report.check("the architecture fits the EnvSpec", tuple(arch.in_shape) == spec.obs_shape
                     and arch.n_actions == spec.n_actions, str(arch))
        report.check("the initial weights are version 0 in the protocol layout",
                     welcome.weights.version == 0 and _layout_ok(welcome.weights, arch))
        K, credit, sent, acked, credits_grow = welcome.weight_period, welcome.credit, 0, 0, True
        target = max(K, 2 * 64)
        episode_open = False
        while sent < target:
            n = min(64, target - sent, K - sent % K)
            while sent + n > credit:
                msg = channel.recv(timeout, "an ack")
                if isinstance(msg, Ack):
                    credits_grow &= msg.credit >= credit and msg.credit >= msg.next_seq
                    credit, acked = max(credit, msg.credit), max(acked, msg.next_seq)
            batch = random_transitions(spec, "conformance", sent, n, rng, episode_open)
            episode_open = not bool(batch.terminated[-1])
            channel.send(batch)
            sent += n
        deadline = time.monotonic() + timeout
        while acked < sent and time.monotonic() < deadline:
            msg = channel.recv(timeout, "acks")
            if isinstance(msg, Ack):
                credits_grow &= msg.credit >= msg.next_seq and msg.credit >= credit
                credit, acked = max(credit, msg.credit), max(acked, msg.next_seq)
        report.check("every transition sent is acked", acked == sent, f"{acked} of {sent}")
        report.check("credits only grow and cover what was acked", credits_grow)
        reply = ask(random_transitions(spec, "conformance", sent + 5, 4, rng, episode_open), True)
        report.check("an out-of-order batch gets Error(out_of_order)",
                     isinstance(reply, Error) and reply.code == "out_of_order", repr(reply)[:120])
        reply = ask(random_transitions(spec, "someone-else", sent, 4, rng, episode_open), True)
        report.check("§5 transitions naming another game_id get Error(mismatch)",
                     error(reply, "mismatch"), repr(reply)[:120])
        # Every Ack is in by now (each batch was acked): the credit no longer moves.
        past = max(credit, granted[0]) - sent + 1
        reply = ask(random_transitions(spec, "conformance", sent, past, rng, episode_open), True)
        report.check(f"§6 a batch past the credit ({past} transitions from {sent}) gets "
                     f"Error(out_of_order)", error(reply, "out_of_order"), repr(reply)[:120])
        reply = ask(Bye(game_id="conformance", frames=sent + 1, episodes=0), True)
        report.check("§4 a Bye with the wrong frame count gets Error(mismatch)",
                     error(reply, "mismatch"), repr(reply)[:120])
        reply = ask(GetWeights(version=K))
        report.check(f"GetWeights({K}) answers version {K} in the layout",
                     isinstance(reply, WeightsMsg) and reply.weights.version == K
                     and _layout_ok(reply.weights, arch), repr(reply)[:120])
        reply = ask(GetWeights(version=K + 1))
        report.check("a version that is not a multiple of K gets Error(bad_field)",
                     isinstance(reply, Error) and reply.code == "bad_field", repr(reply)[:120])
        reply = ask(Bye(game_id="conformance", frames=sent, episodes=0))
        report.check("Bye gets an Ack for every frame", isinstance(reply, Ack)
                     and reply.next_seq == sent, repr(reply)[:120])
    finally:
        channel.close()
    return report.checks


def _invalid_vectors() -> list[dict]:  # type: ignore[type-arg]
    import json
    from pathlib import Path

    return json.loads((Path(__file__).parent / "vectors" / "invalid.json").read_text())


def _layout_ok(weights: Weights, arch) -> bool:  # type: ignore[no-untyped-def]
    try:
        check_weights(weights, arch)
    except Exception:
        return False
    return list(weights.params) == [name for name, _ in param_shapes(arch)]


def check_game(endpoint: str, spec: EnvSpec, weight_period: int, weight_lag: int,
               frames: int, timeout: float = 60.0, hold: float = 1.0) -> list[Check]:
    """Bind ``endpoint`` as a scripted learner and check the game that connects to it, which
    must play ``frames`` frames in deterministic mode with the given K and lag."""
    report = _Report()
    channel = LearnerChannel(endpoint)
    try:
        if not report.check("a game connects and says Hello", channel.poll(timeout)):
            return report.checks
        game, hello = channel.recv()
        if not report.check("its Hello is valid", isinstance(hello, Hello), repr(hello)[:200]):
            return report.checks
        assert isinstance(hello, Hello)
        report.check("its EnvSpec is the expected one", hello.env == spec, str(hello.env))
        arch = arch_for(spec)
        params = init_params(arch, np.random.default_rng(0))
        credit = min(2 * 50, frames)
        channel.send(game, Welcome(run_id="conformance", arch=arch,
                                   weights=Weights(version=0, arch_name=arch.name, params=params),
                                   weight_period=weight_period, weight_lag=weight_lag,
                                   credit=credit))
        next_seq, asked, within_credit, held, contiguous = 0, [], True, False, True
        backlog: list[Message] = []
        bye = None
        while bye is None:
            if backlog:
                msg = backlog.pop(0)
            elif channel.poll(timeout):
                msg = channel.recv()[1]
            else:
                report.check("the game keeps talking", False, f"silent for {timeout} s")
                break
            if isinstance(msg, Transitions):
                within_credit &= msg.seq + len(msg.actions) <= credit
                contiguous &= msg.seq == next_seq
                next_seq = msg.seq + len(msg.actions)
                if next_seq >= credit and not held:
                    time.sleep(hold)  # hold the credit back: nothing may come past it meanwhile
                    while channel.poll(0):
                        early = channel.recv()[1]
                        within_credit &= not isinstance(early, Transitions)
                        backlog.append(early)
                    held = True
                if held:  # until the hold is over, the Welcome's credit stands
                    credit = max(credit, next_seq + 1_000)
                channel.send(game, Ack(next_seq=next_seq, credit=credit, durable_seq=next_seq))
            elif isinstance(msg, GetWeights):
                asked.append(msg.version)
                channel.send(game, WeightsMsg(weights=Weights(
                    version=max(msg.version, 0), arch_name=arch.name, params=params)))
            elif isinstance(msg, Bye):
                bye = msg
        report.check("its transitions are contiguous", contiguous)
        report.check("the game never sends past its credit", within_credit)
        # PROTOCOL.md section 6 allows two schedules with the same weights per frame: at frame
        # m·K ask for m·K - lag when it is needed (if >= 1), or ask for m·K at once, early.
        boundaries = range(weight_period, frames, weight_period)
        on_time = [b - weight_lag for b in boundaries if b - weight_lag >= 1]
        early = list(boundaries)
        which = "asks early" if asked == early else "asks on time" if asked == on_time else ""
        report.check(f"weight requests follow a deterministic schedule of section 6"
                     f"{f' ({which})' if which else ''}", bool(which),
                     f"asked {asked[:6]}..., expected {early[:6]}... or {on_time[:6]}...")
        report.check("its Bye counts every frame", bye is not None and bye.frames == next_seq
                     == frames, f"Bye {bye and bye.frames}, received {next_seq}, expected {frames}")
        if bye is not None:
            channel.send(game, Ack(next_seq=next_seq, credit=next_seq, durable_seq=next_seq))
    finally:
        channel.close()
    return report.checks


def format_checks(checks: list[Check]) -> str:
    lines = [f"{'PASS' if c.passed else 'FAIL'}  {c.name}" + (f"  ({c.detail})" if c.detail and
                                                             not c.passed else "")
             for c in checks]
    passed = sum(c.passed for c in checks)
    lines.append(f"{passed} of {len(checks)} conformance checks pass")
    return "\n".join(lines)
