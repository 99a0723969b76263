"""A conformance kit: a scripted game that checks a learner endpoint, and a scripted learner that
checks a game. Anyone writing a backend or a game, in any language, can run it against theirs:

    python launch.py conformance learner --endpoint tcp://127.0.0.1:5555 --config run/config.json
    python launch.py conformance game --endpoint tcp://127.0.0.1:5556 --config run/config.json

Each returns a list of :class:`Check` (name, passed, detail) and prints them; each name starts
with the PROTOCOL.md section it tests. What is checked:

* learner (46 checks for one game, 49 for two): every invalid golden vector
  (``protocol/vectors/invalid.json``) gets its error code; a frame over the size limit gets
  Error(too_large); a message in two ZeroMQ frames, garbage, a wrong version and a message
  before Hello get theirs; the Welcome's architecture fits the EnvSpec and its weights have the
  protocol's layout, version 0; with one place, a second game_id is refused; with several
  (``games``), the lockstep rounds: version K is not served before every game has sent K
  transitions, and all get the same version K; transitions up to the credit are all acked and
  credits only grow; out-of-order, foreign-id and past-credit batches and a Bye with the wrong
  count get their codes; GetWeights: the latest multiple of K, the order of its checks
  (multiple of K first, then "past what was sent"), ``-1`` answered at once with the current
  weights; section 11: a Hello that would lose transitions is refused, a reconnect gets
  resume_seq = what the learner holds and the current weights, a new process (next_seq 0) goes
  on from there with a new episode; Bye gets the final Ack.
* game (11 checks): its Hello is valid, its EnvSpec and mode the expected ones; it never sends
  past its credit (checked while the credit is held back); its transitions are contiguous; its
  weight requests follow one of the two deterministic schedules of section 6 (at frame m·K it
  asks for version m·K - lag when needed, or for m·K early), or in async mode ``GetWeights(-1)``
  at every multiple of K; halfway, the scripted learner goes away as a crash would and comes
  back on the same endpoint from its last durable_seq: the game must come back with a Hello
  that holds from there and send the very same messages again; it acts on the weights it is
  served (every action marked argmax, branch 0, is the argmax of the version in effect; the kit's
  weights differ for every version); it ends with a Bye whose frame count matches.
"""

from __future__ import annotations

import errno
import time
from dataclasses import dataclass

import msgpack
import numpy as np
import zmq

from protocol.codec import decode, encode
from protocol.fields import DEFAULT_MAX_MESSAGE_BYTES, PROTOCOL_VERSION, ProtocolError
from protocol.messages import (
    Ack, Bye, EnvSpec, Error, GetWeights, Hello, Message, Transitions, Weights, WeightsMsg,
    Welcome, arch_for, check_weights,
)
from protocol.models import init_params, param_shapes, q_values
from protocol.transport import GameChannel, LearnerChannel, PeerLost, PeerTimeout, RemoteError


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
                  max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, games: int = 1) -> list[Check]:
    """Drive the learner at ``endpoint`` as a scripted game (and, with ``games`` > 1, as that
    many games); the learner must expect ``spec``, ``config_hash``, ``mode`` and ``games`` (start
    it from the same config; ``max_bytes`` is its size limit)."""
    report, rng = _Report(), np.random.default_rng(seed)
    channel = GameChannel(endpoint, "conformance")
    opened = [channel]  # every channel the kit opens, closed at the end

    granted = [0]  # the highest credit any Ack has carried

    def ask(payload: bytes | Message | list[bytes] | None, skip_acks: bool = False,
            via: GameChannel | None = None, wait: float | None = None) -> Message | None:
        """Send, and return the reply; with ``skip_acks``, the first reply that is not an Ack
        (late Acks of earlier batches may come first)."""
        ch = via or channel
        if isinstance(payload, list):
            ch.sock.send_multipart(payload)
        elif isinstance(payload, bytes):
            ch.sock.send(payload)
        elif payload is not None:
            ch.send(payload)
        while ch.poll(timeout if wait is None else wait):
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
        report.check("§3 garbage gets Error(bad_encoding)", error(reply, "bad_encoding"),
                     repr(reply)[:120])
        wrong = msgpack.packb({"v": 99, "kind": "hello", "body": {}}, use_bin_type=True)
        reply = ask(wrong)
        report.check("§3 another protocol version gets Error(bad_version)",
                     error(reply, "bad_version"), repr(reply)[:120])
        reply = ask(GetWeights(version=0))
        report.check("§5 a message before Hello gets Error(out_of_order)",
                     error(reply, "out_of_order"), repr(reply)[:120])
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
        report.check(f"§6 GetWeights({latest}) answers version {latest} in the layout",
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
        report: _Report, spec, hello, channel, new_channel, K, state, rng, games,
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
    channel.sock.send(msgpack.packb({"v": PROTOCOL_VERSION, "kind": "get_weights",
                                     "body": {"version": -2}}, use_bin_type=True))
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
    report.check(f"§6 (lockstep) the other {games - 1} game(s) end with Bye after {K} frames",
                 all(byes), str(byes))
    while main["acked"] < K:
        absorb(main, channel.recv(timeout, "acks"))
    state.update(credit=main["credit"], sent=K, acked=main["acked"], open=main["open"])
    return K * (games - 1)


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


def kit_params(arch, version: int) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    """The scripted learner's weights of ``version``: different for every version, so that a
    game acting on the wrong ones is seen."""
    return init_params(arch, np.random.default_rng([7, version]))


class _Observations:
    """Rebuilds s_t of each transition from the frames on the wire (PROTOCOL.md section 4)."""

    def __init__(self, spec: EnvSpec) -> None:
        self.stack, self.first, self.recent = spec.stack, None, []  # type: ignore[var-annotated]

    def states(self, batch: Transitions) -> list[np.ndarray]:
        out, j = [], 0
        for i in range(len(batch.actions)):
            if batch.episode_start[i]:
                self.first, self.recent = batch.first_frames[j], [batch.first_frames[j]]
                j += 1
            if self.first is None:  # the stream did not start an episode: nothing to rebuild
                out.append(None)
            else:
                pad = [self.first] * (self.stack - len(self.recent))
                out.append(np.stack(pad + self.recent[-self.stack:]) if self.stack > 1
                           else self.recent[-1])
            self.recent = (self.recent + [batch.frames[i]])[-self.stack:]
        return out


def _is_argmax(q: np.ndarray, action: int) -> bool:
    """``action`` is a best action of ``q``, up to float rounding in another implementation."""
    return bool(q[action] >= q.max() - 1e-4 * max(1.0, abs(float(q.max()))))


def check_game(endpoint: str, spec: EnvSpec, weight_period: int, weight_lag: int,
               frames: int, timeout: float = 60.0, hold: float = 1.0,
               mode: str = "deterministic", restart: bool = True) -> list[Check]:
    """Bind ``endpoint`` as a scripted learner and check the game that connects to it, which
    must play ``frames`` frames in ``mode`` with the given K and lag. With ``restart``, the
    scripted learner goes away once half the frames are in and comes back on the same endpoint
    from its last durable state (section 11). A game must choose some actions by argmax (branch
    0) for the acting check: run it with ε well below 1."""
    report = _Report()
    channel = LearnerChannel(endpoint)
    K, lag = weight_period, weight_lag
    try:
        if not report.check("§5 a game connects and says Hello", channel.poll(timeout)):
            return report.checks
        game, hello = channel.recv()
        if not report.check("§4 its Hello is valid", isinstance(hello, Hello), repr(hello)[:200]):
            return report.checks
        assert isinstance(hello, Hello)
        report.check("§5 its EnvSpec is the expected one", hello.env == spec, str(hello.env))
        report.check(f"§5 its mode is {mode}", hello.mode == mode, hello.mode)
        arch = arch_for(spec)
        served = {0: kit_params(arch, 0)}
        credit = min(2 * 50, frames)
        channel.send(game, Welcome(run_id="conformance", arch=arch,
                                   weights=Weights(version=0, arch_name=arch.name,
                                                   params=served[0]),
                                   weight_period=K, weight_lag=lag, credit=credit))
        next_seq, asked, within_credit, held, contiguous = 0, [], True, False, True
        starts: list[int] = []  # the seq of every message received, in order
        kept: dict[int, Transitions] = {}  # messages the game may send again (not yet durable)
        durable = 0
        came_back: Hello | None = None
        resent_same, resent = True, 0
        async_ok, asked_at = True, []
        window = (frames, frames)  # what a restart may lose: requests sent into the dead socket
        observations = _Observations(spec)
        exploit = follows = telling = 0
        wrong: list[int] = []
        backlog: list[Message] = []
        bye = None

        def serve(version: int) -> Weights:
            if version not in served:
                served[version] = kit_params(arch, version)
            return Weights(version=version, arch_name=arch.name, params=served[version])

        def in_effect(t: int) -> list[int]:
            """The versions frame t may act with: exactly one in deterministic mode."""
            if mode == "async":
                return sorted(served)
            return [max(0, t // K * K - lag) if t >= K else 0]

        while bye is None:
            if backlog:
                msg = backlog.pop(0)
            elif channel.poll(timeout):
                msg = channel.recv()[1]
            else:
                report.check("§9 the game keeps talking", False, f"silent for {timeout} s")
                break
            if isinstance(msg, Transitions):
                n = len(msg.actions)
                if msg.seq < next_seq:  # sent again after the restart: the very same message
                    resent += n
                    old = kept.get(msg.seq)
                    resent_same &= old is not None and _same(old, msg)
                    channel.send(game, Ack(next_seq=msg.seq + n, credit=credit,
                                           durable_seq=durable))
                    continue
                within_credit &= msg.seq + n <= credit
                contiguous &= msg.seq == next_seq
                for t, s in enumerate(observations.states(msg), msg.seq):
                    if msg.branch[t - msg.seq] != 0 or s is None:
                        continue
                    exploit += 1
                    action = int(msg.actions[t - msg.seq])
                    qs = {v: q_values(arch, served[v], s[None])[0] for v in in_effect(t)}
                    ok = any(_is_argmax(q, action) for q in qs.values())
                    follows += ok
                    if not ok and len(wrong) < 5:
                        wrong.append(t)
                    if mode == "deterministic" and in_effect(t)[0] != 0:
                        q0 = q_values(arch, served[0], s[None])[0]
                        telling += int(np.argmax(q0)) != int(np.argmax(qs[in_effect(t)[0]]))
                starts.append(msg.seq)
                kept[msg.seq] = msg
                next_seq = msg.seq + n
                if next_seq >= credit and not held:
                    time.sleep(hold)  # hold the credit back: nothing may come past it meanwhile
                    while channel.poll(0):
                        early = channel.recv()[1]
                        within_credit &= not isinstance(early, Transitions)
                        backlog.append(early)
                    held = True
                if held:  # until the hold is over, the Welcome's credit stands
                    credit = max(credit, next_seq + 1_000)
                # Durable up to the previous message's start: the game must still hold the last
                # two messages, and a restart goes on from there.
                durable = starts[-2] if len(starts) > 1 else 0
                for seq in [s for s in kept if s + len(kept[s].actions) <= durable]:
                    del kept[seq]
                channel.send(game, Ack(next_seq=next_seq, credit=credit, durable_seq=durable))
                if restart and came_back is None and held and next_seq >= frames // 2:
                    backlog.clear()  # the old learner's unread messages die with it
                    channel.sock.close(linger=0)  # as a crash would: nothing more leaves
                    channel = _rebind(endpoint, timeout)
                    came_back = _await_hello(channel, timeout)
                    # What it sent into the dead socket is lost, so next_seq may be higher.
                    report.check(
                        f"§11 after the learner is lost the game comes back with Hello(next_seq "
                        f">= {next_seq}, held_from <= {durable}), the durable_seq it last had",
                        came_back is not None and came_back.next_seq >= next_seq
                        and came_back.held_from <= durable,
                        f"next_seq {came_back.next_seq}, held_from {came_back.held_from}"
                        if came_back else "no Hello")
                    if came_back is None:
                        break
                    window = (next_seq, came_back.next_seq)
                    game = came_back.game_id.encode()
                    channel.send(game, Welcome(run_id="conformance-2", arch=arch,
                                               weights=serve(durable), weight_period=K,
                                               weight_lag=lag, credit=credit, resume_seq=durable))
            elif isinstance(msg, GetWeights):
                if mode == "async" or not (came_back is not None and msg.version in asked):
                    asked.append(msg.version)  # (a version asked again after the restart: not)
                if mode == "async":
                    async_ok &= msg.version == -1
                    asked_at.append(next_seq)  # it flushes first: a multiple of K
                    version = next_seq
                else:
                    version = max(msg.version, 0)
                channel.send(game, WeightsMsg(weights=serve(version)))
            elif isinstance(msg, Bye):
                bye = msg
        report.check("§6 its transitions are contiguous", contiguous)
        report.check("§6 the game never sends past its credit", within_credit)
        if restart:
            report.check("§11 after coming back it sends its held messages again, the very same "
                         "ones", came_back is not None and resent_same and resent > 0,
                         f"{resent} transitions sent again, same: {resent_same}")
        if mode == "async":
            boundaries = list(range(K, frames, K))
            # A request sent into the dead socket is not asked again: those of the restart's
            # window may be missing.
            due = [b for b in boundaries if not window[0] <= b <= window[1]]
            # (one asked again while it sends its held messages is placed before their end)
            placed = [b for b in asked_at if not window[0] <= b <= window[1]]
            report.check("§6 (async) at every multiple of K it asks for GetWeights(-1)", async_ok
                         and set(due) <= set(asked_at) and all(b % K == 0 for b in placed),
                         f"asked {asked[:6]}... after transitions {asked_at[:6]}..., expected "
                         f"-1 after each of {due[:6]}...")
        else:
            # Section 6 allows two schedules with the same weights per frame: at frame m·K ask
            # for m·K - lag when it is needed (if >= 1), or ask for m·K at once, early.
            boundaries = list(range(K, frames, K))
            on_time = [b - lag for b in boundaries if b - lag >= 1]
            which = "asks early" if asked == boundaries else \
                "asks on time" if asked == on_time else ""
            report.check(f"§6 weight requests follow a deterministic schedule"
                         f"{f' ({which})' if which else ''}", bool(which),
                         f"asked {asked[:6]}..., expected {boundaries[:6]}... or {on_time[:6]}...")
        report.check(f"§6 it acts on the weights it is served: every action chosen by argmax "
                     f"(branch 0) is the argmax of the version in effect",
                     exploit > 0 and follows == exploit,
                     f"{follows} of {exploit} argmax actions follow the served weights "
                     f"({telling} of them differ from version 0's)"
                     + (f"; first wrong at frames {wrong}" if wrong else "")
                     + ("; the game chose no action by argmax: run it with a lower ε"
                        if not exploit else ""))
        report.check("§4 its Bye counts every frame", bye is not None and bye.frames == next_seq
                     == frames, f"Bye {bye and bye.frames}, received {next_seq}, expected {frames}")
        if bye is not None:
            channel.send(game, Ack(next_seq=next_seq, credit=next_seq, durable_seq=next_seq))
    finally:
        channel.close()
    return report.checks


def _rebind(endpoint: str, timeout: float) -> LearnerChannel:
    """A new learner socket on ``endpoint``, as soon as the old one has let the port go."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return LearnerChannel(endpoint)
        except zmq.ZMQError as exc:
            if exc.errno != errno.EADDRINUSE or time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def _await_hello(channel: LearnerChannel, timeout: float) -> Hello | None:
    """The first Hello on a new learner socket (anything else before it is dropped)."""
    deadline = time.monotonic() + timeout
    while channel.poll(max(deadline - time.monotonic(), 0.0)):
        _, msg = channel.recv()
        if isinstance(msg, Hello):
            return msg
        if time.monotonic() >= deadline:
            break
    return None


def _same(a: Transitions, b: Transitions) -> bool:
    """Two Transitions messages carry the same transitions (blocked_seconds may differ)."""
    for name in ("frames", "actions", "rewards", "terminated", "truncated", "episode_start",
                 "first_frames", "branch", "epsilon", "outcome"):
        if not np.array_equal(getattr(a, name), getattr(b, name)):
            return False
    return a.seq == b.seq and a.game_id == b.game_id


def format_checks(checks: list[Check]) -> str:
    lines = [f"{'PASS' if c.passed else 'FAIL'}  {c.name}" + (f"  ({c.detail})" if c.detail and
                                                             not c.passed else "")
             for c in checks]
    passed = sum(c.passed for c in checks)
    lines.append(f"{passed} of {len(checks)} conformance checks pass")
    return "\n".join(lines)
