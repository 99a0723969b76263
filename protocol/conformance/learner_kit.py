"""The learner kit: a scripted game that checks a learner endpoint (``check_learner``).

What it checks, in order, is listed and counted (``learner_check_count``) in
``protocol/conformance/__init__.py``; each check's name starts with the PROTOCOL.md section it
tests. It sends what a game may send, and what a game must not (every invalid golden vector,
oversized, split and garbled frames, out-of-order and foreign batches), and checks each reply.
With several games it also plays the lockstep rounds of section 6 (``_check_lockstep``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import msgpack
import numpy as np

from protocol.codec import decode, encode
from protocol.conformance.report import Check, Report
from protocol.fields import DEFAULT_MAX_MESSAGE_BYTES, PROTOCOL_VERSION, ProtocolError
from protocol.messages import (
    Ack, Bye, EnvSpec, Error, GetWeights, Hello, Message, Transitions, Weights, WeightsMsg,
    Welcome, check_weights,
)
from protocol.models import ArchSpec
from protocol.transport import GameChannel, PeerLost, PeerTimeout, RemoteError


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
                  max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, games: int = 1) -> list[Check]:
    """Drive the learner at ``endpoint`` as a scripted game (and, with ``games`` > 1, as that
    many games); the learner must expect ``spec``, ``config_hash``, ``mode`` and ``games`` (start
    it from the same config; ``max_bytes`` is its size limit)."""
    report, rng = Report(), np.random.default_rng(seed)
    channel = GameChannel(endpoint, "conformance")
    opened = [channel]  # every channel the kit opens, closed at the end
    granted = [0]  # the highest credit any Ack has carried

    def ask(payload: bytes | Message | list[bytes] | None, skip_acks: bool = False,
            via: GameChannel | None = None) -> Message | None:
        """Send, and return the reply; with ``skip_acks``, the first reply that is not an Ack
        (late Acks of earlier batches may come first)."""
        ch = via or channel
        if isinstance(payload, list):
            ch.sock.send_multipart(payload)
        elif isinstance(payload, bytes):
            ch.sock.send(payload)
        elif payload is not None:
            ch.send(payload)
        while ch.poll(timeout):
            reply = decode(ch.sock.recv())
            if isinstance(reply, Ack):
                if ch is channel:
                    granted[0] = max(granted[0], reply.credit)
                if skip_acks:
                    continue
            return reply
        return None

    def error(reply: Message | None, code: str) -> bool:
        return isinstance(reply, Error) and reply.code == code

    def hello(game_id: str, next_seq: int = 0, held_from: int = 0) -> Hello:
        return Hello(game_id=game_id, seed=seed, config_hash=config_hash, mode=mode, env=spec,
                     next_seq=next_seq, held_from=held_from)

    def new_channel(game_id: str) -> GameChannel:
        opened.append(GameChannel(endpoint, game_id))
        return opened[-1]

    replied: list[tuple[str, Message | None, str]] = []  # (what, reply, its in_reply_to)

    def refused(what: str, payload: bytes | Message | list[bytes], code: str,
                in_reply_to: str) -> None:
        reply = ask(payload)
        replied.append((what, reply, in_reply_to))
        report.check(f"{what} gets Error({code})", error(reply, code), repr(reply)[:120])

    try:
        # Section 3 and 4, before any session: every invalid golden vector gets its code.
        for vector in invalid_vectors():
            frame = bytes.fromhex(vector["hex"])
            refused(f"§3 {vector['what']}", frame, vector["code"], _in_reply_to(frame))
        refused(f"§3 a frame over the size limit ({max_bytes:,} bytes)",
                b"\x00" * (max_bytes + 1), "too_large", "")
        refused("§2 a message in two ZeroMQ frames",
                [encode(GetWeights(version=0)), encode(GetWeights(version=0))], "bad_encoding", "")
        refused("§3 garbage", b"\x93not msgpack\xff", "bad_encoding", "")
        refused("§3 a newer protocol version", msgpack.packb(
            {"v": PROTOCOL_VERSION + 1, "kind": "hello", "body": {}}, use_bin_type=True),
            "bad_version", "")
        below = msgpack.unpackb(encode(hello("conformance")))
        below["body"]["held_from"] = -1
        refused("§4 a Hello with held_from -1", msgpack.packb(below, use_bin_type=True),
                "bad_field", "hello")
        refused("§5 a message before Hello", GetWeights(version=0), "out_of_order",
                "get_weights")
        refused("§2 transitions naming another game_id before Hello (the session is checked "
                "before the sender)", random_transitions(spec, "someone-else", 0, 2, rng, False),
                "out_of_order", "transitions")
        wrong = [f"{what}: {getattr(reply, 'in_reply_to', reply)!r}, expected {want!r}"
                 for what, reply, want in replied if getattr(reply, "in_reply_to", None) != want]
        report.check("§4 each Error names the offending kind in in_reply_to, or \"\" when the "
                     "frame got no further than its envelope", not wrong, "; ".join(wrong)[:300])
        welcome = ask(hello("conformance"))
        if not report.check("§5 Hello gets a Welcome", isinstance(welcome, Welcome),
                            repr(welcome)[:200]):
            return report.checks
        assert isinstance(welcome, Welcome)
        arch = welcome.arch
        report.check("§5 the architecture fits the EnvSpec", tuple(arch.in_shape) ==
                     spec.obs_shape and arch.n_actions == spec.n_actions, str(arch))
        report.check("§4 the initial weights are version 0 in the protocol layout",
                     welcome.weights.version == 0 and _layout_ok(welcome.weights, arch))
        K = welcome.weight_period
        state = {"credit": welcome.credit, "sent": 0, "acked": 0, "grow": True, "open": False}

        def take(msg: Message) -> None:
            if isinstance(msg, Ack):
                state["grow"] &= msg.credit >= state["credit"] and msg.credit >= msg.next_seq
                state["credit"] = max(state["credit"], msg.credit)
                state["acked"] = max(state["acked"], msg.next_seq)

        def stream(n_frames: int) -> None:
            """n_frames more transitions on ``channel`` in batches within the credit that do not
            cross a multiple of K, then wait until all are acked."""
            end = state["sent"] + n_frames
            while state["sent"] < end:
                n = min(64, end - state["sent"], K - state["sent"] % K)
                while state["sent"] + n > state["credit"]:
                    take(channel.recv(timeout, "an ack"))
                batch = random_transitions(spec, "conformance", state["sent"], n, rng,
                                           state["open"])
                state["open"] = not bool(batch.terminated[-1])
                channel.send(batch)
                state["sent"] += n
            deadline = time.monotonic() + timeout
            while state["acked"] < state["sent"] and time.monotonic() < deadline:
                take(channel.recv(timeout, "acks"))

        others = 0  # [frames] processed for the other games
        if games > 1 and mode == "deterministic":  # async has no rounds
            others = _check_lockstep(report, spec, hello, channel, new_channel, K, state, rng,
                                     games, timeout)
            stream(K - 1)  # one short of 2K, then a batch across it
            seq = state["sent"]
            channel.send(random_transitions(spec, "conformance", seq, 2, rng, state["open"]))
            channel.sock.send(_BARRIER)
            reply = ask(None, True)
            crossed = error(reply, "bad_field") and getattr(reply, "in_reply_to", "") == \
                "transitions"
            report.check(f"§4 (lockstep) a batch across a multiple of K ({seq}..{seq + 1}) gets "
                         f"Error(bad_field)", crossed, repr(reply)[:120])
            if crossed:
                ask(None, True)  # the barrier's own Error
            else:  # taken in: the script goes on past it
                state["sent"] += 2
        elif games == 1:
            reply = ask(hello("conformance-2"), True, via=new_channel("conformance-2"))
            report.check("§5 a new game_id beyond the run's places (games = 1) gets "
                         "Error(out_of_order)", error(reply, "out_of_order"), repr(reply)[:120])
        stream(max(K, 2 * 64) - state["sent"] % K if state["sent"] else max(K, 2 * 64))
        sent = state["sent"]
        report.check("§6 every transition sent is acked", state["acked"] == sent,
                     f"{state['acked']} of {sent}")
        report.check("§6 credits only grow and cover what was acked", state["grow"])
        credit = state["credit"]
        reply = ask(random_transitions(spec, "conformance", sent + 5, 4, rng, state["open"]), True)
        report.check("§4 an out-of-order batch gets Error(out_of_order)",
                     error(reply, "out_of_order"), repr(reply)[:120])
        reply = ask(random_transitions(spec, "someone-else", sent, 4, rng, state["open"]), True)
        report.check("§11 transitions naming another game_id get Error(mismatch)",
                     error(reply, "mismatch"), repr(reply)[:120])
        # Every Ack is in by now (each batch was acked): the credit no longer moves.
        past = max(credit, granted[0]) - sent + 1
        reply = ask(random_transitions(spec, "conformance", sent, past, rng, state["open"]), True)
        report.check(f"§6 a batch past the credit ({past} transitions from {sent}) gets "
                     f"Error(out_of_order)", error(reply, "out_of_order"), repr(reply)[:120])
        reply = ask(Bye(game_id="conformance", frames=sent + 1, episodes=0), True)
        report.check("§4 a Bye with the wrong frame count gets Error(mismatch)",
                     error(reply, "mismatch"), repr(reply)[:120])
        latest = sent // K * K  # still kept: at or above processed - lag - K
        reply = ask(GetWeights(version=latest))
        held_back = " (the finished games hold no version back)" if others else ""
        report.check(f"§6 GetWeights({latest}) answers version {latest} in the layout{held_back}",
                     isinstance(reply, WeightsMsg) and reply.weights.version == latest
                     and _layout_ok(reply.weights, arch), repr(reply)[:120])
        if K > 1:
            reply = ask(GetWeights(version=K + 1))
            report.check("§6 a version that is not a multiple of K gets Error(bad_field)",
                         error(reply, "bad_field"), repr(reply)[:120])
            reply = ask(GetWeights(version=(sent // K + 2) * K + 1))
            report.check("§6 a version neither a multiple of K nor sent yet gets "
                         "Error(bad_field): the multiple of K is checked first",
                         error(reply, "bad_field"), repr(reply)[:120])
        ahead = (sent // K + 1) * K
        reply = ask(GetWeights(version=ahead))
        report.check(f"§6 GetWeights({ahead}), past the {sent} transitions sent, gets "
                     f"Error(out_of_order)", error(reply, "out_of_order"), repr(reply)[:120])
        total = sent + others
        reply = ask(GetWeights(version=-1))
        report.check(f"§6 GetWeights(-1) is answered at once with the current weights, "
                     f"version {total} (every transition processed)",
                     isinstance(reply, WeightsMsg) and reply.weights.version == total
                     and _layout_ok(reply.weights, arch), repr(reply)[:120])

        # Section 11: a game that comes back. A Hello that would lose transitions first.
        reply = ask(hello("conformance", sent + 10, sent + 5), True,
                    via=new_channel("conformance"))
        report.check("§11 a Hello that can send again only transitions past what the learner "
                     "holds gets Error(mismatch)", error(reply, "mismatch"), repr(reply)[:120])
        channel = new_channel("conformance")
        back = ask(hello("conformance", sent, sent), True)
        report.check(f"§11 a game that reconnects (next_seq = held_from = {sent}) gets a "
                     f"Welcome with resume_seq {sent} and the current weights, version {total}",
                     isinstance(back, Welcome) and back.resume_seq == sent
                     and back.credit > sent and back.weights.version == total
                     and _layout_ok(back.weights, arch), repr(back)[:160])
        if isinstance(back, Welcome):
            state["credit"] = back.credit
            stream(min(K - sent % K, 32))
            report.check("§11 after reconnecting its stream goes on from resume_seq",
                         state["acked"] == state["sent"], f"{state['acked']} of {state['sent']}")
        sent = state["sent"]
        channel = new_channel("conformance")
        fresh = ask(hello("conformance"), True)
        report.check(f"§11 a new process for the game (next_seq 0) gets a Welcome with "
                     f"resume_seq {sent}", isinstance(fresh, Welcome) and fresh.resume_seq == sent,
                     repr(fresh)[:160])
        if isinstance(fresh, Welcome):
            state["credit"], state["open"] = fresh.credit, False  # a new episode
            stream(min(K - sent % K, 32))
            report.check("§11 the new process's stream goes on from resume_seq with a new "
                         "episode", state["acked"] == state["sent"],
                         f"{state['acked']} of {state['sent']}")
        sent = state["sent"]
        reply = ask(Bye(game_id="conformance", frames=sent, episodes=0))
        while isinstance(reply, Ack) and reply.credit > reply.next_seq:  # an earlier batch's
            reply = ask(None)
        report.check("§4 Bye gets an Ack for every frame, with no credit beyond",
                     isinstance(reply, Ack) and reply.next_seq == reply.credit
                     == reply.durable_seq == sent, repr(reply)[:120])
    except (RemoteError, PeerTimeout, PeerLost, ProtocolError, AttributeError) as exc:
        # A learner that answers out of turn, not at all, or with nonsense: a failed check
        # that says where the script stopped, never a traceback.
        report.check(f"the learner kept to the protocol until the end of the script "
                     f"(stopped after: {report.checks[-1].name if report.checks else 'nothing'})",
                     False, f"{type(exc).__name__}: {exc}"[:300])
    finally:
        for ch in opened:
            ch.close()
    return report.checks


def _check_lockstep(  # type: ignore[no-untyped-def]
        report: Report, spec, hello, channel, new_channel, K, state, rng, games,
        timeout) -> int:
    """Section 6 with several games: each joins, all send K transitions in equal batches; the
    first game's GetWeights(K) may be served only once every game has K processed, and every
    game gets the same version K; then the others say Bye. Returns the others' frames."""
    ids = [f"conformance-{i}" for i in range(1, games)]
    others = []
    for game_id in ids:
        ch = new_channel(game_id)
        ch.send(hello(game_id))
        msg = ch.recv(timeout, "a welcome")
        report.check(f"§6 game {game_id} of {games} joins", isinstance(msg, Welcome), repr(msg))
        others.append({"id": game_id, "ch": ch, "credit": msg.credit, "sent": 0, "acked": 0,
                       "open": False})
    n = min(50, K)
    marks = list(range(0, K, n))

    def absorb(game: dict, msg: Message) -> None:  # type: ignore[type-arg]
        if isinstance(msg, Ack):
            game["credit"] = max(game["credit"], msg.credit)
            game["acked"] = max(game["acked"], msg.next_seq)

    def send(game: dict, seq: int) -> None:  # type: ignore[type-arg]
        size = min(n, K - seq)
        while seq + size > game["credit"]:
            absorb(game, game["ch"].recv(timeout, "an ack"))
        batch = random_transitions(spec, game["id"], seq, size, rng, game["open"])
        game["open"] = not bool(batch.terminated[-1])
        game["ch"].send(batch)
        game["sent"] = seq + size

    main = {"id": "conformance", "ch": channel, "credit": state["credit"], "sent": 0,
            "acked": 0, "open": False}
    for seq in marks[:-1]:
        for game in [main, *others]:
            send(game, seq)
    send(main, marks[-1])
    # Game 0 has sent K transitions, the others not yet: version K cannot exist.
    channel.send(GetWeights(version=K))
    # A barrier, not a timer: a GetWeights(-2) gets Error(bad_field) at once, and the replies
    # on one connection keep their order, so a WeightsMsg before that Error came too early.
    channel.sock.send(_BARRIER)
    early: Message | None = None
    while True:
        if not channel.poll(timeout):
            break
        msg = decode(channel.sock.recv())
        if isinstance(msg, Error):
            break
        early = msg if isinstance(msg, WeightsMsg) else early
        absorb(main, msg)
    report.check(f"§6 (lockstep) version {K} is not served before every game has sent {K} "
                 f"transitions", early is None, repr(early)[:120])
    for game in others:
        send(game, marks[-1])
    served: dict[str, Weights] = {}
    deadline = time.monotonic() + timeout
    while "conformance" not in served and time.monotonic() < deadline:
        msg = channel.recv(timeout, f"weights version {K}")
        if isinstance(msg, WeightsMsg):
            served["conformance"] = msg.weights
        absorb(main, msg)
    for game in others:
        game["ch"].send(GetWeights(version=K))
        while game["id"] not in served:
            msg = game["ch"].recv(timeout, f"weights version {K}")
            if isinstance(msg, WeightsMsg):
                served[game["id"]] = msg.weights
    first = served.get("conformance")
    report.check(f"§6 (lockstep) every game gets the same version {K}", first is not None
                 and first.version == K and all(
                     w.version == K and all(np.array_equal(w.params[k], first.params[k])
                                            for k in first.params) for w in served.values()),
                 f"versions {[w.version for w in served.values()]}")
    byes = []
    for game in others:
        game["ch"].send(Bye(game_id=game["id"], frames=K, episodes=0))
        msg = game["ch"].recv(timeout, "the final ack")
        while isinstance(msg, Ack) and msg.credit != msg.next_seq:
            msg = game["ch"].recv(timeout, "the final ack")
        byes.append(isinstance(msg, Ack) and msg.next_seq == K)
    report.check(f"§6 (lockstep) the other {games - 1} game(s) end with Bye after {K} frames "
                 f"(a Bye takes no turn in a round)", all(byes), str(byes))
    while main["acked"] < K:
        absorb(main, channel.recv(timeout, "acks"))
    state.update(credit=main["credit"], sent=K, acked=main["acked"], open=main["open"])
    return K * (games - 1)


_BARRIER = msgpack.packb({"v": PROTOCOL_VERSION, "kind": "get_weights", "body": {"version": -2}},
                         use_bin_type=True)  # answered at once with Error(bad_field)


def _in_reply_to(frame: bytes) -> str:
    """The in_reply_to a receiver answers ``frame`` with: the reference decoder's."""
    try:
        decode(frame)
    except ProtocolError as exc:
        return exc.in_reply_to
    return ""


def invalid_vectors() -> list[dict]:  # type: ignore[type-arg]
    return json.loads((Path(__file__).parents[1] / "vectors" / "invalid.json").read_text())


def _layout_ok(weights: Weights, arch: ArchSpec) -> bool:
    """The arch's parameter names and shapes, in wire order (``check_weights``)."""
    try:
        check_weights(weights, arch)
    except ProtocolError:
        return False
    return True
