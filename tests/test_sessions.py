"""The learner's games (learner/sessions.py): admission, batch checks, rounds and liveness, table
by table and without a socket."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from learner.replay import FrameReplay
from learner.sessions import (
    PROBE_AFTER, Session, Stream, Terms, admit, all_finished, check_sender, due_probe, not_back,
    owes, round_ready, silence,
)
from protocol.messages import Bye, EnvSpec, Hello, ProtocolError, Transitions
from protocol.schedule import WeightSchedule

SPEC = EnvSpec(task="t", obs_mode="rays", obs_shape=(3,), frame_shape=(3,), obs_dtype="float32",
               n_actions=5, stack=1)
OTHER = EnvSpec(task="u", obs_mode="rays", obs_shape=(3,), frame_shape=(3,), obs_dtype="float32",
                n_actions=5, stack=1)
TERMS = Terms(SPEC, "deterministic", "h", Path("run/config.json"), games=2)


def hello(game: str = "g0", next_seq: int = 0, held_from: int = 0, **more: object) -> Hello:
    fields = {"game_id": game, "seed": 0, "config_hash": "h", "mode": "deterministic",
              "env": SPEC, "next_seq": next_seq, "held_from": held_from, **more}
    return Hello(**fields)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------- admission
@pytest.mark.parametrize(("msg", "streams", "code", "text"), [
    (hello(env=OTHER), {}, "mismatch", f"environment differs: the game runs {OTHER}, the "
                                       f"learner expects {SPEC}"),
    (hello(mode="async"), {}, "mismatch", "mode differs: the game runs async, the learner "
                                          "deterministic"),
    (hello(config_hash="x"), {}, "mismatch", "config hash differs: game x, learner h; start both "
                                             "from the same config (the fields that differ: "
                                             "launch.py config-diff run/config.json "
                                             "THE_GAMES_CONFIG)"),
    (hello("g2"), {"g0": Stream(), "g1": Stream()}, "out_of_order",
     "this learner serves 2 game(s) and has no place left for g2"),
    (hello(next_seq=50, held_from=10), {"g0": Stream(next_seq=30, status="finished")},
     "out_of_order", "game g0 has already finished this run with 30 transitions"),
    (hello(next_seq=50, held_from=40), {"g0": Stream(next_seq=30)}, "mismatch",
     "the learner holds transitions [0, 30) of g0, but the game can send only [40, 50) again, "
     "so transitions would be lost or counted twice"),
    (hello(next_seq=20, held_from=0), {"g0": Stream(next_seq=30)}, "mismatch",
     "the learner holds transitions [0, 30) of g0, but the game can send only [0, 20) again, "
     "so transitions would be lost or counted twice"),
])
def test_refusals_say_why(msg: Hello, streams: dict[str, Stream], code: str, text: str) -> None:
    with pytest.raises(ProtocolError) as refused:
        admit(TERMS, msg, streams)
    assert (refused.value.code, refused.value.message) == (code, text)


@pytest.mark.parametrize(("msg", "streams", "held", "rejoin"), [
    (hello(), {}, 0, False),  # a new game
    (hello("g1"), {"g0": Stream()}, 0, False),  # the second place
    (hello(next_seq=50, held_from=10), {"g0": Stream(next_seq=30)}, 30, False),  # goes on
    (hello(next_seq=30, held_from=30), {"g0": Stream(next_seq=30)}, 30, False),
    (hello(), {"g0": Stream(next_seq=30)}, 30, True),  # a new process: a new episode from 30
    (hello(), {"g0": Stream(next_seq=30, status="finished")}, 30, True),
    (hello(next_seq=30, held_from=0), {"g0": Stream(next_seq=30, status="finished")}, 30, False),
    (hello(), {"g0": Stream(), "g1": Stream()}, 0, False),  # a known game has its place
])
def test_admissions(msg: Hello, streams: dict[str, Stream], held: int, rejoin: bool) -> None:
    admission = admit(TERMS, msg, streams)
    assert (admission.game_id, admission.held, admission.rejoin) == (msg.game_id, held, rejoin)


def test_a_game_speaks_only_for_itself() -> None:
    check_sender(b"g0", "g0", hello())
    with pytest.raises(ProtocolError, match="Hello.game_id 'g1' is not the sender's routing id"):
        check_sender(b"g0", "g1", hello("g1"))


# ----------------------------------------------------------------------------------- batches
def session(game: str = "g0", received: int = 0, credit: int = 100, open_: bool = False,
            queued: int = 0) -> Session:
    s = Session(game.encode(), game, FrameReplay(50, SPEC.frame_shape, np.dtype("float32"), 1),
                Stream(next_seq=received), received_seq=received, credit=credit,
                episode_open=open_)
    for _ in range(queued):
        s.queue.append(batch(received, 1, start=not open_))
    return s


def batch(seq: int, n: int, start: bool = True, end: bool = False) -> Transitions:
    starts = np.zeros(n, bool)
    starts[0] = start
    ends = np.zeros(n, bool)
    ends[-1] = end
    return Transitions(game_id="g0", seq=seq, frames=np.zeros((n, 3), np.float32),
                       actions=np.zeros(n, np.uint8), rewards=np.zeros(n, np.float32),
                       terminated=ends, truncated=np.zeros(n, bool), episode_start=starts,
                       first_frames=np.zeros((int(start), 3), np.float32),
                       branch=np.zeros(n, np.uint8), epsilon=np.zeros(n, np.float32),
                       outcome=np.where(ends, 1, 0).astype(np.uint8), blocked_seconds=0.0)


@pytest.mark.parametrize(("s", "b", "lockstep", "code", "text"), [
    (session(received=10), batch(20, 5), False, "out_of_order",
     "Transitions.seq: expected 10, got 20"),
    (session(received=10, open_=True), batch(10, 5, start=True), False, "bad_field",
     "Transitions.episode_start: transition 10 must continue the open episode"),
    (session(received=10), batch(10, 5, start=False), False, "bad_field",
     "Transitions.episode_start: transition 10 must start an episode"),
    (session(credit=4), batch(0, 5), False, "out_of_order",
     "Transitions: 0..4 run past the credit 4 granted"),
    (session(received=98, credit=200), batch(98, 5), True, "bad_field",
     "Transitions: in deterministic mode with several games a message must not cross a "
     "multiple of K = 100 (got 98..102)"),
])
def test_bad_batches_are_refused_and_not_queued(s: Session, b: Transitions, lockstep: bool,
                                                code: str, text: str) -> None:
    received = s.received_seq
    with pytest.raises(ProtocolError) as refused:
        s.receive(b, SPEC, WeightSchedule(100, 100), lockstep)
    assert (refused.value.code, refused.value.message) == (code, text)
    assert (s.received_seq, len(s.queue)) == (received, 0)


@pytest.mark.parametrize(("b", "lockstep", "open_after"), [
    (batch(98, 5), False, True),  # crossing K is fine outside lockstep
    (batch(98, 2), True, True),
    (batch(98, 2, end=True), True, False),
])
def test_good_batches_are_queued(b: Transitions, lockstep: bool, open_after: bool) -> None:
    s = session(received=98, credit=200)
    s.receive(b, SPEC, WeightSchedule(100, 100), lockstep)
    assert (s.received_seq, list(s.queue), s.episode_open) == (
        98 + len(b.actions), [b], open_after)


def test_a_bye_must_count_what_was_received() -> None:
    s = session(received=10, queued=1)
    with pytest.raises(ProtocolError, match="Bye.frames: the learner received 10 transitions, "
                                            "the game says 9"):
        s.say_bye(Bye(game_id="g0", frames=9, episodes=0))
    s.say_bye(Bye(game_id="g0", frames=10, episodes=0))
    assert s.bye and not s.finishing  # its queue first
    s.queue.clear()
    assert s.finishing


# ----------------------------------------------------------------------------------- rounds
@pytest.mark.parametrize(("queued", "statuses", "games", "ready"), [
    ({"a": 1, "b": 1}, {"a": "active", "b": "active"}, 2, True),
    ({"a": 1, "b": 0}, {"a": "active", "b": "active"}, 2, False),  # b has nothing yet
    ({"a": 1}, {"a": "active"}, 2, False),  # b has not joined
    ({"a": 1}, {"a": "active", "b": "dropped"}, 2, True),  # b is gone: no longer waited for
    ({"a": 1}, {"a": "active", "b": "active"}, 2, False),  # b is expected back
    ({}, {"a": "finished", "b": "finished"}, 2, False),  # no session: nothing to do
])
def test_a_round_waits_for_every_active_game(queued: dict[str, int], statuses: dict[str, str],
                                             games: int, ready: bool) -> None:
    sessions = [session(g, queued=n) for g, n in queued.items()]
    streams = {g: Stream(status=status) for g, status in statuses.items()}
    assert round_ready(sessions, streams, games) is ready


@pytest.mark.parametrize(("statuses", "games", "done"), [
    (["finished", "finished"], 2, True), (["finished"], 2, False),
    (["finished", "dropped"], 2, False), (["finished", "active"], 2, False),
])
def test_the_run_is_done_when_every_game_has_finished(statuses: list[str], games: int,
                                                      done: bool) -> None:
    streams = {f"g{i}": Stream(status=s) for i, s in enumerate(statuses)}
    assert all_finished(streams, games) is done


# ----------------------------------------------------------------------------------- liveness
@pytest.mark.parametrize(("queued", "received", "credit", "asked", "owed"), [
    (0, 10, 100, False, False), (1, 10, 100, False, True),  # a message to process
    (0, 100, 100, False, True),  # its credit used up: it waits for an Ack
    (0, 10, 100, True, True),  # it waits for weights
])
def test_what_the_learner_owes(queued: int, received: int, credit: int, asked: bool,
                               owed: bool) -> None:
    assert owes(session(received=received, credit=credit, queued=queued), asked) is owed


@pytest.mark.parametrize(("seen", "probed", "due"), [  # [s] since it was heard from, probed
    (0.0, 10.0, False),  # just heard from
    (PROBE_AFTER, 10.0, True), (5.0, 0.5, False),  # probed a moment ago
    (5.0, PROBE_AFTER, True),
])
def test_silent_sessions_are_probed_about_once_a_second(seen: float, probed: float,
                                                        due: bool) -> None:
    s = session()
    now = 1000.0
    s.last_seen, s.probed = now - seen, now - probed
    assert due_probe(s, now) is due


@pytest.mark.parametrize(("silent", "gone", "owed", "reason"), [
    (2.0, True, True, "its connection is gone"),
    (2.0, False, False, None),
    (31.0, False, False, "silent for 31 s (limit 30 s)"),
    (31.0, False, True, None),  # blocked on the learner: waiting, not dead
])
def test_dead_or_alive(silent: float, gone: bool, owed: bool, reason: str | None) -> None:
    s = session()
    s.last_seen = 1000.0 - silent
    assert silence(s, 1000.0, 30.0, gone, owed) == reason


def test_games_expected_back_that_do_not_come_are_named() -> None:
    streams = {"a": Stream(status="active", since=0.0), "b": Stream(status="active", since=0.0),
               "c": Stream(status="finished", since=0.0), "d": Stream(status="active", since=95.0)}
    assert not_back(streams, {"b"}, now=100.0, limit=30.0) == ["a"]
