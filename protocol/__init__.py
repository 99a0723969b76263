"""The wire between a game process and the learner: messages, their codec, and the model format.

Importing it loads only numpy, msgpack and the standard library (never torch or pygame), so
both processes can use it; `protocol.transport` (pyzmq sockets) is imported on its own.
PROTOCOL.md at the repository root is the full contract.

    from protocol import Hello, encode, decode, q_values
"""

from protocol.codec import (
    DEFAULT_MAX_MESSAGE_BYTES,
    DTYPES,
    ERROR_CODES,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    ProtocolError,
    decode,
    decode_array,
    encode,
    encode_array,
)
from protocol.messages import (
    GAME_ID_PATTERN,
    OUTCOME_CODE,
    OUTCOME_CODES,
    Ack,
    Bye,
    EnvSpec,
    Error,
    GetWeights,
    Hello,
    Message,
    Transitions,
    Weights,
    WeightsMsg,
    Welcome,
    check_weights,
)
from protocol.models import (
    ARCH_NAMES,
    ArchSpec,
    arch_for,
    conv_output_shape,
    init_params,
    param_shapes,
    q_values,
)

__all__ = [
    "ARCH_NAMES", "DEFAULT_MAX_MESSAGE_BYTES", "DTYPES", "ERROR_CODES", "GAME_ID_PATTERN",
    "MESSAGE_TYPES", "OUTCOME_CODE", "OUTCOME_CODES", "PROTOCOL_VERSION",
    "Ack", "ArchSpec", "Bye", "EnvSpec", "Error", "GetWeights", "Hello", "Message", "ProtocolError",
    "Transitions", "Weights", "WeightsMsg", "Welcome",
    "arch_for", "check_weights", "conv_output_shape", "decode", "decode_array", "encode",
    "encode_array", "init_params", "param_shapes", "q_values",
]
