"""The wire between a game process and the learner: messages, their codec, and the model format.

Importing it loads only numpy, msgpack and the standard library (never torch or pygame), so
both processes can use it; `protocol.transport` (pyzmq sockets) is imported on its own.
PROTOCOL.md at the repository root is the full contract.

The package is built bottom-up, in the order a reader of another language would implement it;
each module imports only those before it (``tests/test_layers.py`` holds this):

====================  =========================================================================
module                owns
====================  =========================================================================
schedule              the weight schedule of PROTOCOL.md section 6 (arithmetic only)
fields                ProtocolError, the error codes, dtypes, version and size limit; a
                      field's Rule and the one checker, check_field; printable
models                the model format: architectures, parameter layout, numpy forward pass
messages              every message as a self-checking dataclass; MESSAGE_TYPES; arch_for
codec                 a message as msgpack bytes and back (envelope, arrays, object scan)
security              endpoints, loopback, CURVE keys: who may connect
monitor               a game connection's liveness: refused handshakes, a broken connection
transport             the ZeroMQ sockets (LearnerChannel, GameChannel)
checkpoint            network files (safetensors); progress: the live progress line
vectors, conformance  golden vectors; the conformance kit
====================  =========================================================================

    from protocol import Hello, encode, decode, q_values
"""

from protocol.codec import decode, decode_array, encode, encode_array
from protocol.fields import (
    DEFAULT_MAX_MESSAGE_BYTES,
    DTYPES,
    ERROR_CODES,
    PROTOCOL_VERSION,
    ProtocolError,
)
from protocol.messages import (
    GAME_ID_PATTERN,
    MESSAGE_TYPES,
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
    arch_for,
    check_weights,
)
from protocol.models import (
    ARCH_NAMES,
    ArchSpec,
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
