"""Every message between a game and the learner, as frozen dataclasses.

==============  ==============  ==================================================  =================
message, kind   direction       fields: type [unit]                                 reply
==============  ==============  ==================================================  =================
Hello           game → learner  game_id: str; seed: int; config_hash: str;          Welcome or Error
"hello"                         mode: "deterministic" | "async"; env: EnvSpec;
                                next_seq: int [frames] (sent so far); held_from:
                                int [frames] (it can resend [held_from, next_seq))
Welcome         learner → game  run_id: str; arch: ArchSpec; weights: Weights       —
"welcome"                       (version 0); weight_period K: int [frames];
                                weight_lag: int [frames], a multiple of K (from
                                frame m*K the game acts with version m*K - lag);
                                credit: int [frames], > resume_seq; resume_seq:
                                int [frames] (the learner holds [0, resume_seq))
Transitions     game → learner  game_id: str; seq: int [frames] (number of the      Ack
"transitions"                   batch's first transition); per transition:
                                frames (n, *frame_shape) uint8|float32;
                                actions (n,) uint8; rewards (n,) float32;
                                terminated, truncated, episode_start (n,) bool;
                                branch (n,) uint8 (0 exploit, 1 explore,
                                2 transfer); epsilon (n,) float32 in [0, 1];
                                outcome (n,) uint8 (0 running, else OUTCOME_CODES);
                                first_frames (k, *frame_shape), k = sum(episode_start);
                                blocked_seconds: float [s] (its time blocked on
                                credits so far)
Ack             learner → game  next_seq: int [frames]; credit: int [frames];       —
"ack"                           durable_seq: int [frames] (seqs below it are in a
                                durable learner checkpoint)
GetWeights      game → learner  version: int [frames] (-1: latest, don't wait)      WeightsMsg, when
"get_weights"                                                                       it is available
WeightsMsg      learner → game  weights: Weights                                    —
"weights"
Bye             game → learner  game_id: str; frames: int [frames]; episodes: int   Ack
"bye"
Error           either way      code: str (one of ERROR_CODES); message: str;       —
"error"                         in_reply_to: str (the offending kind, or "")
==============  ==============  ==================================================  =================

Nested maps: EnvSpec (below), ArchSpec (`protocol.models`) and Weights (below). PROTOCOL.md is
the full contract: sockets, handshake, credits, the weight refresh, timeouts. `MESSAGE_TYPES`, at
the end, maps each kind to its class: the registry the codec (`protocol.codec`, the layer above)
reads. `check_weights` (do Weights fit an ArchSpec?) and `arch_for` (the network for an EnvSpec)
join a message to the model format; they live here because `protocol.models` sits below the
messages and knows none of them.

Every dataclass here checks itself on construction, so an invalid message can be neither built
nor decoded: `protocol.fields.check_field` reads each field's type hint and `Rule` (bounds,
choices, array dtypes), then `_invariants` adds the few cross-field rules. A violation raises
`ProtocolError("bad_field", ...)` naming the field, what was expected and what came. Don't modify
a message's arrays after building it: the checks have already run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from protocol.fields import ERROR_CODES, ProtocolError, Struct, fail, rule, schema
from protocol.models import ARCH_NAMES, CNNS, PAPER_CNN, ArchSpec, Shape, param_shapes

__all__ = [
    "GAME_ID_PATTERN", "MESSAGE_TYPES", "OUTCOME_CODE", "OUTCOME_CODES", "Ack", "Bye", "EnvSpec",
    "Error", "GetWeights", "Hello", "Message", "Struct", "Transitions", "Weights", "WeightsMsg",
    "Welcome", "arch_for", "check_weights",
]

OBS_MODES = ("pixels", "rays")  # what a game may observe: the paper's frames, or ray distances
GAME_ID_PATTERN = r"[A-Za-z0-9_.\-]{1,64}"
"""game_id doubles as the DEALER socket's routing id, so keep it short and printable."""
REWARD_BOUND = 1_000.0
"""|reward| of any transition (the game's are +200, -900 and -1)."""
RAY_BOUND = 1.0
"""|value| of any ray observation feature (clipped distances in [0, 1], sin and cos)."""
OUTCOME_CODES: dict[int, tuple[str, str | None]] = {
    1: ("goal", None), 2: ("collision", "obstacle"), 3: ("collision", "wall"), 4: ("timeout", None)}
"""Transitions.outcome code -> (how the episode ended, what was hit); 0: it goes on."""
OUTCOME_CODE: dict[tuple[str | None, str | None], int] = {
    (None, None): 0, **{ended: code for code, ended in OUTCOME_CODES.items()}}
"""(info["outcome"], info["collided_with"]) of a step -> its Transitions.outcome code."""
_TIMEOUT = OUTCOME_CODE[("timeout", None)]


class Message(Struct):
    """A top-level message; `kind` names it in the envelope."""

    kind: ClassVar[str]


@dataclass(frozen=True, eq=False)
class EnvSpec(Struct):
    """What the game's observations look like; Hello carries it, the learner must agree.

    pixels: obs_dtype uint8, frame_shape (H, W), obs_shape (stack, H, W), e.g. (4, 84, 84).
    rays: obs_dtype float32, frame_shape = obs_shape = (d,), stack 1.
    """

    task: str = rule(nonempty=True)
    obs_mode: str = rule(choices=OBS_MODES)
    obs_shape: tuple[int, ...] = rule(min=1, nonempty=True)   # one network input
    frame_shape: tuple[int, ...] = rule(min=1, nonempty=True)  # what one transition carries
    obs_dtype: str = rule(choices=("uint8", "float32"))
    n_actions: int = rule(min=1, max=256)  # actions travel as uint8
    stack: int = rule(min=1)                # [frames] per observation

    def _invariants(self) -> None:
        frame, obs = self.frame_shape, self.obs_shape
        if self.obs_mode == "pixels":
            ok = self.obs_dtype == "uint8" and len(frame) == 2 and obs == (self.stack, *frame)
            need = "obs_dtype uint8, frame_shape (H, W), obs_shape (stack, H, W)"
        else:
            ok = (self.obs_dtype == "float32" and len(frame) == 1 and obs == frame
                  and self.stack == 1)
            need = "obs_dtype float32, frame_shape = obs_shape = (d,), stack 1"
        if not ok:
            fail("EnvSpec", f"{self.obs_mode} needs {need}; got obs_dtype {self.obs_dtype}, "
                 f"frame_shape {frame}, obs_shape {obs}, stack {self.stack}")


@dataclass(frozen=True, eq=False)
class Weights(Struct):
    """Network parameters as they were after processing `version` transitions.

    params: float32 arrays in `models.param_shapes` order; the wire carries an ordered list of
    [name, array] pairs. `check_weights` matches them against an ArchSpec.
    """

    version: int = rule(min=0)  # [frames]
    arch_name: str = rule(choices=ARCH_NAMES)
    params: dict[str, np.ndarray] = rule(dtypes=("float32",), nonempty=True)


def check_weights(w: Weights, arch: ArchSpec) -> None:
    """Raise ProtocolError("mismatch") unless `w` has exactly arch's parameter names and shapes,
    in `param_shapes` order."""
    if w.arch_name != arch.name:
        raise ProtocolError("mismatch",
                            f"Weights.arch_name: expected {arch.name!r}, got {w.arch_name!r}")
    want = param_shapes(arch)
    got = [(name, tuple(a.shape)) for name, a in w.params.items()]
    if got != want:
        i = next((i for i, (g, e) in enumerate(zip(got, want)) if g != e), min(len(got), len(want)))
        expected = want[i] if i < len(want) else "nothing"
        came = got[i] if i < len(got) else "nothing"
        raise ProtocolError("mismatch", f"Weights.params: expected {len(want)} parameters for "
                            f"{arch}, got {len(got)}; first difference at #{i}: expected "
                            f"{expected}, got {came}")


def arch_for(env: EnvSpec, hidden: Shape = (256, 256), network: str = "auto") -> ArchSpec:
    """The network for an env: ``network`` by name, or with "auto" the paper's dueling CNN
    (``mnih2013_dueling_cnn``) for pixels and the dueling MLP for rays."""
    if env.obs_mode not in OBS_MODES:
        raise ValueError(f"EnvSpec.obs_mode: expected 'pixels' or 'rays', got {env.obs_mode!r}")
    if network == "auto":
        network = PAPER_CNN if env.obs_mode == "pixels" else "dueling_mlp"
    if network not in ARCH_NAMES:
        raise ValueError(f"network: expected 'auto' or one of {ARCH_NAMES}, got {network!r}")
    if (network in CNNS) != (env.obs_mode == "pixels"):
        kind = "a CNN, which takes pixels" if network in CNNS else "an MLP, which takes rays"
        raise ValueError(f"network {network!r} is {kind}, but the game gives {env.obs_mode}")
    return ArchSpec(network, env.obs_shape, env.n_actions, hidden)


def _game_id() -> Any:
    return rule(pattern=GAME_ID_PATTERN)


@dataclass(frozen=True, eq=False)
class Hello(Message):
    """game → learner, opens the session. Reply: Welcome, or Error then both exit."""

    kind: ClassVar[str] = "hello"
    game_id: str = _game_id()
    seed: int = rule(min=0)
    config_hash: str = rule(nonempty=True)
    mode: str = rule(choices=("deterministic", "async"))
    env: EnvSpec = rule()
    # Resuming (PROTOCOL.md, "Reconnecting"): the game has sent transitions [0, next_seq) and
    # can still send [held_from, next_seq) again. A fresh game: 0 and 0.
    next_seq: int = rule(default=0, min=0)  # [frames]
    held_from: int = rule(default=0, min=0)  # [frames]

    def _invariants(self) -> None:
        if self.held_from > self.next_seq:
            fail("Hello.held_from", f"expected <= next_seq {self.next_seq}, got {self.held_from}")


@dataclass(frozen=True, eq=False)
class Welcome(Message):
    """learner → game: the network, its initial weights (version 0) and the pacing."""

    kind: ClassVar[str] = "welcome"
    run_id: str = rule(nonempty=True)
    arch: ArchSpec = rule()
    weights: Weights = rule()
    weight_period: int = rule(min=1)  # [frames] K: the game refreshes its weights every K frames
    weight_lag: int = rule(min=0)     # [frames] from frame m*K the game acts with m*K - lag
    credit: int = rule(min=1)         # [frames] the game may send transitions with seq < credit
    # [frames] the learner holds this game's transitions [0, resume_seq): the game sends from
    # there (0 for a new game; more after a learner restart or when a game comes back).
    resume_seq: int = rule(default=0, min=0)

    def _invariants(self) -> None:
        if self.credit <= self.resume_seq:
            fail("Welcome.credit", f"expected > resume_seq {self.resume_seq}, got {self.credit}")
        if self.weight_lag % self.weight_period:  # the learner only snapshots multiples of K
            fail("Welcome.weight_lag", f"expected a multiple of weight_period "
                 f"{self.weight_period}, got {self.weight_lag}")
        check_weights(self.weights, self.arch)


@dataclass(frozen=True, eq=False)
class Transitions(Message):
    """game → learner: n consecutive transitions, numbered seq .. seq+n-1. Reply: Ack."""

    kind: ClassVar[str] = "transitions"
    game_id: str = _game_id()
    seq: int = rule(min=0)  # [frames]
    frames: np.ndarray = rule(dtypes=("uint8", "float32"))  # (n, *frame_shape): newest of s_{t+1}
    actions: np.ndarray = rule(dtypes=("uint8",), ndim=1)
    # The game's rewards are +200, -900 and -1 (game/world.py); any game's must lie in this
    # bound, so that no finite but absurd value (1e30) reaches a TD target.
    rewards: np.ndarray = rule(dtypes=("float32",), ndim=1, min=-REWARD_BOUND, max=REWARD_BOUND)
    terminated: np.ndarray = rule(dtypes=("bool",), ndim=1)
    truncated: np.ndarray = rule(dtypes=("bool",), ndim=1)
    episode_start: np.ndarray = rule(dtypes=("bool",), ndim=1)  # s_t is a reset observation
    first_frames: np.ndarray = rule(dtypes=("uint8", "float32"))  # (k, *frame_shape): reset frames
    branch: np.ndarray = rule(dtypes=("uint8",), ndim=1, max=2)  # 0 exploit, 1 explore, 2 transfer
    epsilon: np.ndarray = rule(dtypes=("float32",), ndim=1, min=0.0, max=1.0)
    outcome: np.ndarray = rule(dtypes=("uint8",), ndim=1, max=max(OUTCOME_CODES))
    blocked_seconds: float = rule(min=0.0)  # [s] the game's total time blocked on credits so far

    @classmethod
    def per_transition(cls) -> tuple[str, ...]:
        """Its fields with one entry per transition, in order: every array but first_frames."""
        return tuple(name for name, kind, _, _ in schema(cls)
                     if kind == "array" and name != "first_frames")

    @classmethod
    def reports(cls) -> tuple[str, ...]:
        """The figures a game reports with each batch, about itself (blocked_seconds): its
        float fields. The learner keeps each game's latest (``learner/accounting.py``)."""
        return tuple(name for name, kind, _, _ in schema(cls) if kind == "float")

    def _invariants(self) -> None:
        n = len(self.actions)
        if n < 1:
            fail("Transitions.actions", "a batch needs at least one transition")
        for name in self.per_transition():
            length = len(getattr(self, name))
            if length != n:
                fail(f"Transitions.{name}", f"expected length {n} (= len(actions)), got {length}")
        frames, first = self.frames, self.first_frames
        if frames.ndim < 2:
            fail("Transitions.frames", f"expected (n, *frame_shape), got shape {frames.shape}")
        want = (int(self.episode_start.sum()), *frames.shape[1:])
        if first.dtype != frames.dtype or first.shape != want:
            fail("Transitions.first_frames", f"expected shape {want} (k = sum(episode_start)) "
                 f"dtype {frames.dtype}, got {first.shape} {first.dtype}")
        both = self.terminated & self.truncated
        if both.any():
            fail("Transitions.truncated",
                 f"transition {self.seq + int(np.argmax(both))} is both terminated and truncated")
        # A timeout is the one truncation; goals and collisions terminate; other steps go on.
        code = self.outcome
        ended = np.where(self.terminated, (code > 0) & (code != _TIMEOUT), code == 0)
        wrong = ~np.where(self.truncated, code == _TIMEOUT, ended)
        if wrong.any():
            i = int(np.argmax(wrong))
            fail("Transitions.outcome", f"transition {self.seq + i}: outcome {code[i]} with "
                 f"terminated {bool(self.terminated[i])}, truncated {bool(self.truncated[i])} "
                 f"(expected 0 while running, {_TIMEOUT} on truncation, others on termination)")
        # Easy to miss: the step after an episode's end starts from a reset observation, and no
        # other step does; transition 0 starts the first episode. (Across batches: the learner.)
        done = self.terminated | self.truncated
        start = np.concatenate([[self.seq == 0 or bool(self.episode_start[0])], done[:-1]])
        if (self.episode_start != start).any():
            i = int(np.argmax(self.episode_start != start))
            fail("Transitions.episode_start", f"transition {self.seq + i}: expected "
                 f"{bool(start[i])} (True exactly after a terminated or truncated step, and at "
                 "seq 0)")

    def check(self, spec: EnvSpec, next_seq: int) -> None:
        """Raise ProtocolError unless the batch fits the session's EnvSpec and comes next in line.

        "mismatch": frame shape or dtype differs from spec, or an action >= spec.n_actions.
        "out_of_order": seq != next_seq.
        """
        frames, top = self.frames, int(self.actions.max())
        if frames.shape[1:] != spec.frame_shape or frames.dtype.name != spec.obs_dtype:
            raise ProtocolError("mismatch", f"Transitions.frames: expected (n, *{spec.frame_shape})"
                                f" {spec.obs_dtype} per the EnvSpec, got {frames.shape} "
                                f"{frames.dtype}", self.kind)
        if top >= spec.n_actions:
            raise ProtocolError("mismatch", f"Transitions.actions: expected values < n_actions = "
                                f"{spec.n_actions}, got {top}", self.kind)
        if spec.obs_mode == "rays":  # every ray feature is a clipped distance, a sin or a cos
            for name in ("frames", "first_frames"):
                values = getattr(self, name)
                if values.size and (values.min() < -RAY_BOUND or values.max() > RAY_BOUND):
                    raise ProtocolError("bad_field", f"Transitions.{name}: ray observations lie "
                                        f"in [-{RAY_BOUND:g}, {RAY_BOUND:g}], got values in "
                                        f"[{values.min():.3g}, {values.max():.3g}]", self.kind)
        if self.seq != next_seq:
            raise ProtocolError("out_of_order",
                                f"Transitions.seq: expected {next_seq}, got {self.seq}", self.kind)


@dataclass(frozen=True, eq=False)
class Ack(Message):
    """learner → game: every seq below next_seq is received and processed; new credit."""

    kind: ClassVar[str] = "ack"
    next_seq: int = rule(min=0)  # [frames]
    credit: int = rule(min=0)    # [frames] the game may send transitions with seq < credit
    # [frames] every seq below it is in a durable learner checkpoint: the game may forget it
    durable_seq: int = rule(default=0, min=0)

    def _invariants(self) -> None:
        if self.credit < self.next_seq:
            fail("Ack.credit", f"expected >= next_seq {self.next_seq}, got {self.credit}")
        if self.durable_seq > self.next_seq:
            fail("Ack.durable_seq", f"expected <= next_seq {self.next_seq}, got {self.durable_seq}")


@dataclass(frozen=True, eq=False)
class GetWeights(Message):
    """game → learner: weights as they were right after processing `version` transitions."""

    kind: ClassVar[str] = "get_weights"
    version: int = rule(min=-1)  # [frames] -1: the latest weights, without waiting


@dataclass(frozen=True, eq=False)
class WeightsMsg(Message):
    """learner → game: the answer to GetWeights."""

    kind: ClassVar[str] = "weights"
    weights: Weights = rule()


@dataclass(frozen=True, eq=False)
class Bye(Message):
    """game → learner: the game is done after `frames` frames. Reply: Ack."""

    kind: ClassVar[str] = "bye"
    game_id: str = _game_id()
    frames: int = rule(min=0)    # [frames]
    episodes: int = rule(min=0)


@dataclass(frozen=True, eq=False)
class Error(Message):
    """Either way: the reply to a bad message; the receiver prints it and keeps running."""

    kind: ClassVar[str] = "error"
    code: str = rule(choices=ERROR_CODES)
    message: str = rule(nonempty=True)
    in_reply_to: str = rule()  # the offending message's kind, or "" if unknown

    @classmethod
    def about(cls, exc: ProtocolError) -> Error:
        """The reply a receiver sends for a message that raised `exc`."""
        return cls(code=exc.code, message=exc.message, in_reply_to=exc.in_reply_to)

    def _invariants(self) -> None:
        if self.in_reply_to and self.in_reply_to not in MESSAGE_TYPES:
            fail("Error.in_reply_to",
                 f"expected \"\" or one of {list(MESSAGE_TYPES)}, got {self.in_reply_to!r:.40}")


MESSAGE_TYPES: dict[str, type[Message]] = {cls.kind: cls for cls in (
    Hello, Welcome, Transitions, Ack, GetWeights, WeightsMsg, Bye, Error)}
"""kind -> message class: every message there is (the codec's envelope names one of them)."""
