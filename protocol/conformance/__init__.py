"""A conformance kit: a scripted game that checks a learner endpoint, and a scripted learner that
checks a game. Anyone writing a backend or a game, in any language, can run it against theirs:

    python launch.py conformance learner --endpoint tcp://127.0.0.1:5555 --config run/config.json
    python launch.py conformance game --endpoint tcp://127.0.0.1:5556 --config run/config.json

Each returns a list of :class:`Check` (name, passed, detail) and prints them; each name starts
with the PROTOCOL.md section it tests. What is checked, and how many checks an implementation
that passes them all gets (``learner_check_count``, ``game_check_count``; PROTOCOL.md section 13
states them):

* learner (49 checks for one game, 53 for two in deterministic mode, 48 for two in async
  mode): every invalid golden vector (``protocol/vectors/invalid.json``) gets its error code; a
  frame over the size limit gets Error(too_large); a message in two ZeroMQ frames, garbage, a
  newer version, a Hello with held_from -1, a message before Hello and transitions naming
  another game before Hello get theirs, and every one of these Errors names the offending kind
  in ``in_reply_to`` (or "" when the frame got no further than its envelope); the Welcome's
  architecture fits the EnvSpec and its weights have the protocol's layout, version 0; with
  one place, a second game_id is refused; with several (``games``) in deterministic mode, the
  lockstep rounds: version K is not served before every game has sent K transitions, all get
  the same version K, the others' Byes take no turn in a round, and a batch across a multiple
  of K gets Error(bad_field); transitions up to the credit are all acked and credits only
  grow; out-of-order, foreign-id and past-credit batches and a Bye with the wrong count get
  their codes; GetWeights: the latest multiple of K (which finished games do not hold back),
  the order of its checks (multiple of K first, then "past what was sent"), ``-1`` answered at
  once with the current weights, all games' frames; section 11: a Hello that would lose
  transitions is refused, a reconnect gets resume_seq = what the learner holds and the current
  weights, a new process (next_seq 0) goes on from there with a new episode; Bye gets the final
  Ack.
* game (12 checks, 10 without the restart): its Hello is valid, its EnvSpec and mode the
  expected ones; it never sends past its credit (checked while the credit is held back); its
  transitions are contiguous; its weight requests follow one of the two deterministic schedules
  of section 6 (at frame m·K it asks for version m·K - lag when needed, or for m·K early), or in
  async mode ``GetWeights(-1)`` at every multiple of K; halfway, the scripted learner goes away
  as a crash would and comes back on the same endpoint from its last durable_seq: the game must
  come back with a Hello that holds from there and send the very same messages again; it acts
  on the weights it is served (every action marked argmax, branch 0, is the argmax of the
  version in effect; the kit's weights differ for every version); it ends with a Bye whose
  frame count matches and whose episode count is the episodes its transitions ended.

The package: ``report`` (``Check``, ``Report``, ``format_checks``), ``learner_kit``
(``check_learner``, ``random_transitions``) and ``game_kit`` (``check_game``, ``kit_params``);
the kits share only the report. Every name is importable from ``protocol.conformance``.
"""

from protocol.conformance.game_kit import check_game, kit_params
from protocol.conformance.learner_kit import invalid_vectors, check_learner, random_transitions
from protocol.conformance.report import Check, Report, format_checks

__all__ = ["Check", "Report", "check_game", "check_learner", "format_checks", "game_check_count",
           "kit_params", "learner_check_count", "random_transitions"]


def learner_check_count(games: int = 1, mode: str = "deterministic",
                        weight_period: int = 2) -> int:
    """How many checks ``check_learner`` makes of a learner that passes them all: one per
    invalid golden vector and 11 more up to the Welcome; with one place, the refused second
    game_id; with several games in deterministic mode, the ``games`` + 3 of the rounds (each
    other game joins; version K held back; the same K for all; their Byes; a batch across K);
    then 17, or 15 when K is 1 (every version is a multiple of it)."""
    lockstep = games > 1 and mode == "deterministic"
    places = 1 if games == 1 else games + 3 if lockstep else 0
    return len(invalid_vectors()) + 11 + places + 15 + 2 * (weight_period > 1)


def game_check_count(restart: bool = True) -> int:
    """How many checks ``check_game`` makes of a game that passes them all: 10, and 2 more with
    the scripted learner's restart (the game comes back; it sends the very same messages)."""
    return 10 + 2 * restart
