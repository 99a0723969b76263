"""The game kit: a scripted learner that checks the game which connects to it (``check_game``).

What it checks is listed in ``protocol/conformance/__init__.py``; each check's name starts with
the PROTOCOL.md section it tests. The scripted learner serves weights that differ for every
version (``kit_params``), so that a game acting on the wrong ones is seen: it rebuilds each
transition's observation from the frames on the wire (``_Observations``) and checks that every
action marked argmax is the argmax of the version in effect at its frame, which the one weight
schedule of section 6 (``protocol.schedule.WeightSchedule``) says. Halfway it goes away as a
crash would and comes back on the same endpoint (section 11).
"""

from __future__ import annotations

import errno
import time

import numpy as np
import zmq

from protocol.conformance.report import Check, Report
from protocol.fields import schema
from protocol.messages import (
    Ack, Bye, EnvSpec, GetWeights, Hello, Message, Transitions, Weights, WeightsMsg, Welcome,
    arch_for,
)
from protocol.models import ArchSpec, init_params, q_values
from protocol.schedule import WeightSchedule
from protocol.transport import LearnerChannel


def kit_params(arch: ArchSpec, version: int) -> dict[str, np.ndarray]:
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
    report = Report()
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
        schedule = WeightSchedule(K, lag)  # (the Welcome just built has checked both numbers)
        next_seq, asked, within_credit, held, contiguous = 0, [], True, False, True
        starts: list[int] = []  # the seq of every message received, in order
        kept: dict[int, Transitions] = {}  # messages the game may send again (not yet durable)
        durable = 0
        came_back: Hello | None = None
        resent_same, resent = True, 0
        async_ok, asked_at = True, []
        window = (frames, frames)  # what a restart may lose: requests sent into the dead socket
        observations = _Observations(spec)
        exploit = follows = telling = ended = 0  # ended: episodes its transitions ended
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
            refresh = t // K * K  # the last multiple of K at or before t
            version = schedule.acting_version(refresh) if schedule.refreshes_at(refresh) else None
            return [version if version is not None else 0]  # None: the initial weights act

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
                ended += int((msg.terminated | msg.truncated).sum())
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
        boundaries = [t for t in range(frames) if schedule.refreshes_at(t)]  # m·K, m >= 1
        if mode == "async":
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
            on_time = [v for v in map(schedule.acting_version, boundaries) if v is not None]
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
        report.check("§4 its Bye counts the episodes its transitions ended", bye is not None
                     and bye.episodes == ended, f"Bye {bye and bye.episodes}, ended {ended}")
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
    """Two Transitions messages carry the same transitions: every field equal but what the game
    reports about itself (``Transitions.reports``: blocked_seconds may differ)."""
    return all(np.array_equal(getattr(a, name), getattr(b, name))
               for name, _, _, _ in schema(Transitions) if name not in Transitions.reports())
