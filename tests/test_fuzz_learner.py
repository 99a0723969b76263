"""Fuzzing the learner end of the protocol with hypothesis (PROTOCOL.md sections 3, 4, 8 and 9;
the strategies are ``tests/fuzz_strategies.py``'s).

Learner (`test_learner_survives_fuzzing_and_keeps_training_a_good_game`). A real LearnerServer
(numpy-dqn, rays, async mode, four places) runs in a thread on loopback. Before the fuzzing, a
fuzzing session says Hello and sends 30 valid transitions, and a game says Hello and then nothing
ever again (a fifth socket connects and never says anything at all). Four DEALER sockets (that
session, two named sockets that never complete a Hello, one with no routing id) then send at
least 10,000 messages that hypothesis generates: random bytes,
msgpack junk, truncated and bit-flipped valid messages, envelope and field mutations (wrong
version, unknown kind, missing or extra keys, wrong types), transitions with wrong shapes, dtypes,
NaN or infinite numbers, out-of-range actions, branches and epsilons, inconsistent episode flags,
repeated and out-of-order seqs, Hellos with a wrong hash, mode or EnvSpec, GetWeights with bad
versions, Byes with wrong counts, learner-to-game kinds, multi-part frames and a few messages over
the size limit. Each message is checked against a prediction (the reference decoder's code, or
what the session's state makes of it): every reply must be that Error, in order, and none may be
anything else; a message the learner could rightly accept (a valid Hello, the next batch in line)
is never sent. A well-behaved GameClient joins a quarter of the way in and plays 1,500 frames
amid the fuzzing; it must finish. Then the learner must finish normally, having trained, with one
Error sent per bad message, and its replay must hold exactly the valid transitions (the good
game's and the session's 30, compared one by one with what was sent), all finite and in range,
with no shard for a socket that never completed a Hello.

The run is reproducible (hypothesis derandomized, no example database, generation only) and
bounded in count and wall-clock time. After it come the bugs that fuzzing found, each pinned by
a test.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from hypothesis import given, settings
from hypothesis import strategies as st

from experiment.design.config import config_hash, save_config, with_overrides
from experiment.runs.run import free_endpoint
from fuzz_strategies import (
    CONFIG, FUZZ_BUDGET_S, GOOD, GOOD_FRAMES, HASH, K, LEARNER_FUZZ, LEARNER_MESSAGES, MAX_BYTES,
    MAX_OVERSIZE, MODE, OUTCOME_REWARD, PER_EXAMPLE, PREFIX, ROOT, SESSION, SESSION_FRAMES,
    SESSION_OPEN, SETTINGS, SILENT, SPEC, UINT, Fuzz, SetupError, batch, hello, pack, require,
    truncated,
)
from game.client import GameClient
from learner.backends import make_backend
from learner.server import LearnerServer
from protocol.codec import decode, encode
from protocol.fields import PROTOCOL_VERSION, ProtocolError
from protocol.messages import (
    Ack, Bye, Error, GetWeights, Hello, Message, Transitions, Welcome, arch_for,
)

# ------------------------------------------------------------------------------- learner side
BYE_FRAMES = UINT.filter(lambda f: f != SESSION_FRAMES)


def expected_codes(parts: tuple[bytes, ...], session: bool) -> frozenset[str] | None:
    """The Error codes the learner may answer with, or None where it might accept the message
    (those are not sent). ``session``: sent by the fuzzing session (30 frames in, episode open)."""
    if len(parts) != 1:
        return frozenset({"bad_encoding"})
    try:
        msg = decode(parts[0], MAX_BYTES)
    except ProtocolError as exc:
        return frozenset({exc.code})
    if isinstance(msg, Error):
        return None  # PROTOCOL.md: never answered (logged only); not sent
    if isinstance(msg, Hello):
        if msg.env == SPEC and msg.mode == MODE and msg.config_hash == HASH:
            return None  # could take the free place, or stand for a connected game
        return frozenset({"mismatch", "out_of_order"})
    if not session:
        return frozenset({"out_of_order"})
    if isinstance(msg, (Transitions, Bye)) and msg.game_id != SESSION:
        return frozenset({"mismatch"})  # speaking for another game
    if isinstance(msg, Transitions):
        try:
            msg.check(SPEC, SESSION_FRAMES)
        except ProtocolError as exc:
            return frozenset({exc.code})
        if bool(msg.episode_start[0]) == SESSION_OPEN:
            return frozenset({"bad_field"})
        return None  # the next batch in line: it would be stored
    if isinstance(msg, GetWeights):
        return frozenset({"bad_field"}) if msg.version != -1 and msg.version % K else None
    if isinstance(msg, Bye):
        return frozenset({"mismatch"}) if msg.frames != SESSION_FRAMES else None
    return frozenset({"unknown_kind"})  # Ack, Welcome, WeightsMsg


class Peer:
    """A DEALER that sends raw frames and checks, in order, that each reply is the Error
    predicted for it."""

    def __init__(self, endpoint: str, identity: str | None = None) -> None:
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        if identity:
            self.sock.setsockopt(zmq.ROUTING_ID, identity.encode())
        self.sock.connect(endpoint)
        self.name = identity or "(no routing id)"
        self.session = False
        self.expected: deque[tuple[frozenset[str], str]] = deque()
        self.codes: Counter[str] = Counter()

    def request(self, msg: Message | bytes, timeout: float = 10.0) -> Message:
        self.sock.send(msg if isinstance(msg, bytes) else encode(msg))
        if not self.sock.poll(int(timeout * 1000)):
            raise SetupError(f"{self.name}: no reply within {timeout} s")
        return decode(self.sock.recv())

    def send(self, parts: tuple[bytes, ...], codes: frozenset[str], what: str) -> None:
        self.sock.send_multipart(list(parts))
        self.expected.append((codes, what))

    def collect(self, timeout: float = 10.0) -> list[str]:
        """Match every awaited reply; what went wrong, if anything."""
        problems = []
        while self.expected:
            codes, what = self.expected.popleft()
            if not self.sock.poll(int(timeout * 1000)):
                self.expected.clear()
                return problems + [f"{self.name}: no reply to {what} within {timeout} s"]
            reply = decode(self.sock.recv())
            if isinstance(reply, Ack):  # the learner checking a silent game is still there
                self.expected.appendleft((codes, what))
                continue
            if not isinstance(reply, Error):
                problems.append(f"{self.name}: {what} was answered with {reply.kind}, not Error")
            elif reply.code not in codes:
                problems.append(f"{self.name}: {what} got {reply.code} ({reply.message}), "
                                f"expected {sorted(codes)}")
            else:
                self.codes[reply.code] += 1
        return problems

    def close(self) -> None:
        self.sock.close(linger=0)


def start_learner(run_dir: Path, config=CONFIG):  # type: ignore[no-untyped-def]
    arch = arch_for(SPEC, hidden=config.learner.dqn.hidden)
    backend = make_backend("numpy-dqn", arch, config.learner.dqn, seed=config.seed, device="cpu")
    server = LearnerServer(config.learner, SPEC, arch, backend, seed=config.seed,
                           config_hash=config_hash(config), run_dir=run_dir,
                           endpoint=free_endpoint(), weight_period=config.acting.weight_period,
                           weight_lag=config.acting.weight_lag, mode=config.acting.mode,
                           total_frames=config.total_frames, progress=False)
    outcome: dict[str, BaseException] = {}

    def serve() -> None:
        try:
            server.serve()
        except BaseException as exc:  # reported to the test thread
            outcome["error"] = exc

    thread = threading.Thread(target=serve, daemon=True, name="learner")
    thread.start()
    return server, thread, outcome


def stop_learner(server: LearnerServer, thread: threading.Thread) -> None:
    server.done = True  # the loop ends within its poll interval
    thread.join(10)


Stored = tuple[np.ndarray, int, float, np.ndarray, bool, bool]  # (s, a, r, s', term., trunc.)


def stored(shard) -> list[Stored]:  # type: ignore[no-untyped-def]
    """Every sampleable transition of a replay shard: (s, a, r, s', terminated, truncated)."""
    lo, hi = shard.window
    idx = np.arange(lo, max(lo, hi - 1))
    idx = idx[shard.is_valid(idx)]
    if not idx.size:
        return []
    b = shard.batch_at(idx)
    return [(b.obs[j], int(b.actions[j]), float(b.rewards[j]), b.next_obs[j],
             bool(b.terminated[j]), bool(b.truncated[j])) for j in range(len(idx))]


def expected(batches: list[Transitions]) -> list[Stored]:
    """The same list rebuilt from the transitions as they were sent (stack 1: s' = frame)."""
    out, last = [], None
    for b in sorted(batches, key=lambda b: b.seq):
        firsts = iter(b.first_frames)
        for i in range(len(b.actions)):
            obs = next(firsts) if b.episode_start[i] else last
            out.append((obs, int(b.actions[i]), float(b.rewards[i]), b.frames[i],
                        bool(b.terminated[i]), bool(b.truncated[i])))
            last = b.frames[i]
    return out


def assert_same(got: list, want: list, who: str) -> None:  # type: ignore[type-arg]
    assert len(got) == len(want), f"{who}: replay holds {len(got)} transitions, sent {len(want)}"
    for j, (g, w) in enumerate(zip(got, want)):
        same = (np.array_equal(g[0], w[0]) and g[1:3] == w[1:3] and np.array_equal(g[3], w[3])
                and g[4:] == w[4:])
        assert same, f"{who}: stored transition {j} differs from the one sent"


def assert_in_range(transitions: list, who: str) -> None:  # type: ignore[type-arg]
    for obs, action, reward, next_obs, terminated, truncated in transitions:
        for frame in (obs, next_obs):
            assert frame.dtype == np.float32 and frame.shape == SPEC.frame_shape, who
            assert np.isfinite(frame).all() and frame.min() >= -1 and frame.max() <= 1, who
        assert 0 <= action < SPEC.n_actions, who
        assert math.isfinite(reward) and reward in OUTCOME_REWARD.values(), who
        assert not (terminated and truncated), who


def test_learner_survives_fuzzing_and_keeps_training_a_good_game(tmp_path):
    run_dir = tmp_path / "run"
    server, thread, outcome = start_learner(run_dir)
    endpoint = server.endpoint
    session, silent = Peer(endpoint, SESSION), Peer(endpoint, SILENT)
    strangers = [Peer(endpoint, "fz-a"), Peer(endpoint, "fz-b"), Peer(endpoint)]
    mute = Peer(endpoint, "fz-mute")  # connects and never says anything
    peers = [session, *strangers]
    good: dict[str, Any] = {}
    good_batches: list[Transitions] = []
    try:
        # The first Hello must be a good one: a refused first Hello ends a run on purpose.
        assert isinstance(session.request(hello(SESSION)), Welcome)
        session.session = True
        for b in PREFIX:
            ack = session.request(b)
            assert isinstance(ack, Ack) and ack.next_seq == b.seq + len(b.actions), ack
        assert isinstance(silent.request(hello(SILENT)), Welcome)  # and then never a word

        def play() -> None:
            try:
                client = GameClient(CONFIG.env, CONFIG.acting, seed=CONFIG.seed,
                                    config_hash=HASH, endpoint=endpoint, game_id=GOOD,
                                    reply_timeout=30.0, progress=False)
                send = client.uplink.channel.send

                def recording(msg: Message) -> None:
                    if isinstance(msg, Transitions):
                        good_batches.append(msg)
                    send(msg)

                client.uplink.channel.send = recording  # type: ignore[method-assign]
                good["summary"] = client.run(GOOD_FRAMES)
            except BaseException as exc:  # reported to the test thread
                good["error"] = exc

        # The good game joins a quarter of the way into the fuzzing, and plays amid it.
        game = threading.Thread(target=play, daemon=True, name="good game")

        stats: Counter[str] = Counter()
        problems: list[str] = []
        started = time.monotonic()

        @settings(SETTINGS, max_examples=LEARNER_MESSAGES // (PER_EXAMPLE + 1) + 40)
        @given(st.data())
        def fuzz(data: st.DataObject) -> None:
            # Draws do not depend on how far the run is (hypothesis checks that); sends do.
            done = problems or stats["sent"] >= LEARNER_MESSAGES or \
                time.monotonic() - started > FUZZ_BUDGET_S
            for _ in range(PER_EXAMPLE):
                item = data.draw(LEARNER_FUZZ, label="message")
                first = data.draw(st.integers(0, len(peers) - 1), label="sender")
                if done:
                    continue
                if stats["sent"] >= LEARNER_MESSAGES // 4 and not game.ident:
                    game.start()
                if item.what == "over the size limit":
                    if stats[item.what] >= MAX_OVERSIZE:
                        item = Fuzz("truncated", (item.parts[0][:4096],))
                first = 0 if item.for_session else first
                for peer in [peers[first], *(p for p in peers if p is not peers[first])]:
                    codes = expected_codes(item.parts, peer.session)
                    if codes is not None:
                        peer.send(item.parts, codes, item.what)
                        stats["sent"] += 1
                        stats[item.what.split(" (")[0]] += 1
                        stats[f"from {peer.name}"] += 1
                        break
                else:
                    stats["not sent (could be accepted)"] += 1
            # The session says something decodable in every example, so it is never idle.
            frames = data.draw(BYE_FRAMES, label="bye frames")
            if done:
                return
            session.send((encode(Bye(game_id=SESSION, frames=frames, episodes=0)),),
                         frozenset({"mismatch"}), "bye (frames)")
            stats["sent"] += 1
            stats["bye"] += 1
            stats[f"from {session.name}"] += 1
            for peer in peers:
                problems.extend(peer.collect())

        fuzz()
        elapsed = time.monotonic() - started
        print(f"\nlearner fuzz: {stats['sent']:,} messages in {elapsed:.1f} s; "
              f"{dict(sorted(stats.items()))}")
        for peer in peers:
            print(f"replies to {peer.name}: {dict(peer.codes)}")
        assert not problems, "\n".join(problems[:20])
        assert stats["sent"] >= LEARNER_MESSAGES, \
            f"only {stats['sent']} messages within the {FUZZ_BUDGET_S} s budget"
        assert stats["over the size limit"] >= 3
        assert game.ident, "the good game never started"
        assert thread.is_alive() and not outcome, outcome

        # zmq drops a frame over twice the limit with the connection; the learner goes on.
        huge = Peer(endpoint, "fz-huge")
        huge.sock.send(bytes(2 * MAX_BYTES + 1))
        time.sleep(0.2)
        huge.close()
        reply = strangers[0].request(b"\xc1")
        assert isinstance(reply, Error) and reply.code == "bad_encoding"

        ack = session.request(Bye(game_id=SESSION, frames=SESSION_FRAMES, episodes=3))
        assert isinstance(ack, Ack) and ack.next_seq == SESSION_FRAMES, ack
        game.join(90)
        assert not game.is_alive(), "the good game did not finish: blocked by the fuzzing?"
        assert "error" not in good, f"the good game failed: {good.get('error')!r}"
        assert good["summary"]["frames"] == GOOD_FRAMES
        assert good["summary"]["seconds"] < 60, "the fuzzing held the good game up"
        print(f"good game: {GOOD_FRAMES} frames in {good['summary']['seconds']:.1f} s, while "
              "fuzzed")
        thread.join(30)  # the silent game is dropped after idle_timeout, then join_timeout
        assert not thread.is_alive(), "the learner did not finish"
        assert not outcome, f"the learner stopped with {outcome['error']!r}"
    finally:
        for peer in [*peers, silent, mute]:
            peer.close()
        if thread.is_alive():
            stop_learner(server, thread)

    summary = json.loads((run_dir / "learner_summary.json").read_text())
    assert summary["frames"] == server.frames == GOOD_FRAMES + SESSION_FRAMES
    assert summary["errors_sent"] == stats["sent"] + 1  # and one for the probe after the fuzz
    assert server.backend.n_updates > 0, "the learner never trained"
    assert all(np.isfinite(p).all() for p in server.backend.params().values())
    # Exactly the valid transitions: the good game's and the session's; none for the others.
    assert set(server.replay.shards) == {SESSION, SILENT, GOOD}
    assert stored(server.replay.shards[SILENT]) == []
    for who, batches in ((GOOD, good_batches), (SESSION, PREFIX)):
        unique = list({b.seq: b for b in reversed(batches)}.values())  # any resent once
        got = stored(server.replay.shards[who])
        assert_same(got, expected(unique), who)
        assert_in_range(got, who)
    assert len(server.replay) == GOOD_FRAMES + SESSION_FRAMES  # nothing left the window



# ------------------------------------------------------------------------------- found by fuzzing
def test_an_empty_array_with_huge_dimensions_is_a_bad_field_not_an_internal_error():
    """Fixed in protocol/codec.py: numpy refuses such a shape even when it has a zero in it."""
    arrays = {"dtype": "<f4", "shape": [0, 2**32, 2**32, 2**32], "data": b""}
    tree = {"v": PROTOCOL_VERSION, "kind": "weights", "body": {"weights": {
        "version": 0, "arch_name": "dueling_mlp", "params": [["fc1.weight", arrays]]}}}
    with pytest.raises(ProtocolError) as caught:
        decode(pack(tree))
    assert caught.value.code == "bad_field" and "shape" in caught.value.message


def test_learner_refuses_a_game_id_that_is_not_the_senders(tmp_path):
    config = with_overrides(CONFIG, **{"learner.games": 2})
    server, thread, _ = start_learner(tmp_path / "run", config)
    ok, rogue = Peer(server.endpoint, "ok"), Peer(server.endpoint, "rogue")
    try:
        require(isinstance(ok.request(hello("ok", config)), Welcome), "no welcome")
        reply = rogue.request(hello("other", config))
        assert isinstance(reply, Error) and reply.code == "mismatch", \
            f"a Hello naming game 'other' from socket 'rogue' got {reply.kind}"
        reply = ok.request(batch("zzz", 0, 5, np.random.default_rng(0), False))
        assert isinstance(reply, Error) and reply.code == "mismatch", \
            f"transitions naming game 'zzz' from socket 'ok' got {reply.kind}"
    finally:
        ok.close()
        rogue.close()
        stop_learner(server, thread)


def test_learner_never_answers_an_error(tmp_path):
    server, thread, _ = start_learner(tmp_path / "run")
    ok, stranger = Peer(server.endpoint, "ok"), Peer(server.endpoint, "stranger")
    try:
        require(isinstance(ok.request(hello("ok")), Welcome), "no welcome")
        for peer in (ok, stranger):
            peer.sock.send(encode(Error(code="bad_field", message="fuzz", in_reply_to="ack")))
            reply = peer.request(b"\xc1")  # never msgpack: answered with bad_encoding
            assert isinstance(reply, Error) and reply.code == "bad_encoding", \
                f"{peer.name}: the learner answered an Error with {reply.code}: {reply.message}"
    finally:
        ok.close()
        stranger.close()
        stop_learner(server, thread)


def test_learner_refuses_transitions_past_the_credit(tmp_path):
    config = with_overrides(CONFIG, **{"learner.games": 1, "learner.credit_window": 50})
    server, thread, _ = start_learner(tmp_path / "run", config)
    ok = Peer(server.endpoint, "ok")
    try:
        welcome = ok.request(hello("ok", config))
        require(isinstance(welcome, Welcome), f"no welcome: {welcome}")
        reply = ok.request(batch("ok", 0, welcome.credit + 1, np.random.default_rng(0), False))
        assert isinstance(reply, Error) and reply.code == "out_of_order", \
            f"{welcome.credit + 1} transitions against a credit of {welcome.credit} got {reply}"
    finally:
        ok.close()
        stop_learner(server, thread)


def test_a_peer_that_never_reads_its_replies_does_not_block_the_learner(tmp_path):
    config = with_overrides(CONFIG, **{"learner.games": 1, "learner.join_timeout": 60.0})
    save_config(config, tmp_path / "config.json")
    endpoint = free_endpoint()
    log = (tmp_path / "learner.log").open("w")
    learner = subprocess.Popen(  # a process of its own: it may stay blocked until killed
        [sys.executable, str(ROOT / "launch.py"), "learner", "--config",
         str(tmp_path / "config.json"), "--run-dir", str(tmp_path / "run"), "--endpoint",
         endpoint, "--backend", "numpy-dqn", "--device", "cpu", "--no-progress",
         "--no-authentication"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log)
    probe = Peer(endpoint, "probe")
    rogue = zmq.Context.instance().socket(zmq.DEALER)
    try:
        probe.sock.send(b"\xc1")  # queued until the learner is up (imports take a moment)
        deadline = time.monotonic() + 30
        while not probe.sock.poll(200):
            require(learner.poll() is None and time.monotonic() < deadline,
                    "the learner did not start: " + (tmp_path / "learner.log").read_text())
        require(isinstance(decode(probe.sock.recv()), Error), "the probe got no Error")
        rogue.setsockopt(zmq.LINGER, 0)
        rogue.setsockopt(zmq.RCVHWM, 1)
        rogue.setsockopt(zmq.SNDTIMEO, 500)
        rogue.setsockopt(zmq.ROUTING_ID, b"rogue")
        rogue.connect(endpoint)
        for _ in range(200_000):  # requests, never reading a reply, until it cannot send
            try:
                rogue.send(b"\xc1" * 400)
            except zmq.Again:
                break
        probe.sock.send(b"\xc1")
        assert probe.sock.poll(2000), "the learner stopped answering other games"
    finally:
        rogue.close(linger=0)
        probe.close()
        learner.kill()
        learner.wait(10)
        log.close()
