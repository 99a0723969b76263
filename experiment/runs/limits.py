"""What a run's config may ask of one machine: a stated estimate of the learner's memory, and its
limit, checked before anything is written or forked (``experiment.runs.settings.resolve_config``).

The estimate, in bytes, is the network's parameters times ``PARAM_COPIES`` float32 copies
(online and target weights, gradients, Adam's two moments, the weight snapshots the games may
still ask for, and a Weights message and a state being written), plus the replay: per stored
frame the observation (a pixel frame once, 84 × 84 bytes; rays twice, as float32) and about 32
bytes of action, reward and flags. A config whose estimate exceeds ``MEMORY_LIMIT`` is refused
with a ValueError naming the field that weighs most (``learner.dqn.hidden`` or
``learner.replay_capacity``) and both figures. The game count is capped in
``learner.config.LearnerConfig`` (``MAX_GAMES``).
"""

from __future__ import annotations

import math

MEMORY_LIMIT = 16 * 2**30  # [bytes] the learner's estimated memory a config may ask for
PARAM_COPIES = 10  # float32 copies of the parameters the learner may hold at once
FRAME_OVERHEAD = 32  # [bytes] per stored frame besides its observation


def estimated_bytes(config) -> tuple[int, int]:  # type: ignore[no-untyped-def]
    """(network bytes, replay bytes) of ``config``'s learner, as the module docstring says."""
    from game.config import env_spec
    from protocol.messages import arch_for
    from protocol.models import param_shapes

    spec = env_spec(config.env)
    arch = arch_for(spec, config.learner.dqn.hidden, config.learner.dqn.network)
    params = sum(math.prod(shape) for _, shape in param_shapes(arch))
    if spec.obs_mode == "pixels":
        frame = math.prod(spec.obs_shape[1:])  # one uint8 frame: stacks are rebuilt
    else:
        frame = 2 * 4 * math.prod(spec.obs_shape)
    return PARAM_COPIES * 4 * params, config.learner.replay_capacity * (frame + FRAME_OVERHEAD)


def check_memory(config) -> None:  # type: ignore[no-untyped-def]
    """ValueError, naming the field, if ``config``'s estimate exceeds MEMORY_LIMIT."""
    network, replay = estimated_bytes(config)
    if network + replay <= MEMORY_LIMIT:
        return
    field = ("learner.dqn.hidden" if network >= replay else "learner.replay_capacity")
    raise ValueError(f"{field}: the learner would need about {(network + replay) / 2**30:.1f} "
                     f"GiB (network {network / 2**30:.1f} GiB, replay {replay / 2**30:.1f} GiB), "
                     f"more than the limit of {MEMORY_LIMIT / 2**30:g} GiB "
                     f"(experiment/runs/limits.py)")
