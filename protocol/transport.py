"""The sockets: a ZeroMQ ROUTER for the learner, a DEALER per game (PROTOCOL.md, "Sockets").

Every message is one frame (the ROUTER adds and strips the peer's routing id). These classes only
move bytes and decode them; what a message means is the business of the learner's sessions and
weight book (``learner/sessions.py``, ``learner/weights.py``) and of the game's uplink
(``game/uplink.py``). Every wait has a timeout, so a dead peer is detected, never waited on forever.
"""

from __future__ import annotations

import zmq

from protocol.codec import decode, encode
from protocol.fields import DEFAULT_MAX_MESSAGE_BYTES, ProtocolError, printable
from protocol.gate import ConnectionGate
from protocol.messages import Error, Message
from protocol.monitor import HandshakeWatch
from protocol.security import Security, check_endpoint, secure_client, secure_server

CLOSE_LINGER_MS = 1000  # [ms] the learner's socket, closing, waits this long at most for its sends


class PeerTimeout(RuntimeError):
    """The peer said nothing within the timeout: it is treated as dead."""


class PeerLost(RuntimeError):
    """The connection to the learner broke (it died or was restarted); the game reconnects."""


class RemoteError(RuntimeError):
    """The peer answered with an Error message."""

    def __init__(self, error: Error) -> None:
        super().__init__(f"peer replied with error {error.code}: {printable(error.message)}")
        self.error = error


HANDSHAKE_DEADLINE = 10.0  # [s] a learner closes a connection that has not completed its handshake
SEND_QUEUE = 1000  # [messages] a learner queues at most this many replies per connection


def _local_address(endpoint: str) -> tuple[str, int] | str:
    """What getsockname(2) gives for a connection accepted on ``endpoint``: (host, port) for
    tcp://, the path for ipc://."""
    scheme, _, rest = endpoint.partition("://")
    if scheme == "ipc":
        return rest
    host, _, port = rest.rpartition(":")
    return host.strip("[]"), int(port)


def _socket(kind: int, max_bytes: int, context: zmq.Context | None = None) -> zmq.Socket:
    sock = (context or zmq.Context.instance()).socket(kind)
    sock.setsockopt(zmq.LINGER, 0)  # closing never blocks on a dead peer
    # zmq drops (and disconnects) anything far past the protocol's limit before it reaches memory;
    # messages just over the limit still arrive so that the codec can answer with a clear error.
    sock.setsockopt(zmq.MAXMSGSIZE, 2 * max_bytes)
    return sock


class LearnerChannel:
    """The learner's ROUTER socket, bound to ``endpoint``; beyond loopback it needs ``security``
    (CURVE keys, or insecure: ``protocol/security.py``)."""

    def __init__(self, endpoint: str, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 security: Security | None = None) -> None:
        self.max_bytes = max_bytes
        check_endpoint(endpoint)
        # With keys, a context of its own: a context has at most one ZAP authenticator.
        self._context = zmq.Context() if security and security.keys else None
        self._auth = None
        self.sock = _socket(zmq.ROUTER, max_bytes, self._context)
        self.sock.setsockopt(zmq.ROUTER_MANDATORY, 1)  # sending to a vanished game raises
        # A game that comes back (a new process, or a reconnect) takes its routing id over from a
        # connection ZeroMQ still holds for it; without this its Hello would be dropped unseen.
        self.sock.setsockopt(zmq.ROUTER_HANDOVER, 1)
        # A connection that has not completed ZeroMQ's handshake (with keys: CURVE, which a peer
        # without a run's key never completes) within this is closed: an idle or unauthenticated
        # connection holds a descriptor for at most HANDSHAKE_DEADLINE.
        self.sock.setsockopt(zmq.HANDSHAKE_IVL, int(HANDSHAKE_DEADLINE * 1000))
        # Stated, not left to the default: what one connection can have queued is at most this
        # many messages (PROTOCOL.md section 9); past it a reply is dropped, never blocking.
        self.sock.setsockopt(zmq.SNDHWM, SEND_QUEUE)
        self.gate: ConnectionGate | None = None
        self.last_fd = -1  # the descriptor of the connection the last message came on
        try:
            # Before bind, so that it hears of every connection (protocol/gate.py).
            self.gate = ConnectionGate(self.sock)
            self._auth = secure_server(self.sock, endpoint, security)  # before any peer can come
            self.sock.bind(endpoint)
        except BaseException:
            self.close()
            raise
        self.endpoint = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.gate.bound(_local_address(self.endpoint))
        self.bytes_in = 0
        self.bytes_out = 0
        self.gone = False  # the last send failed because no connection has that routing id

    def poll(self, timeout_s: float) -> bool:
        return bool(self.sock.poll(int(timeout_s * 1000), zmq.POLLIN))

    def recv(self) -> tuple[bytes, Message | ProtocolError]:
        """(routing id, the decoded message or the ProtocolError that decoding raised)."""
        parts = self.sock.recv_multipart(copy=False)
        self.last_fd = parts[-1].get(zmq.SRCFD)
        frames = [part.bytes for part in parts]
        identity, payload = frames[0], b"".join(frames[1:])
        self.bytes_in += len(payload)
        if len(frames) != 2:
            return identity, ProtocolError("bad_encoding",
                                           f"expected one frame per message, got {len(frames) - 1}")
        try:
            return identity, decode(payload, self.max_bytes)
        except ProtocolError as exc:
            return identity, exc

    def send(self, identity: bytes, msg: Message) -> bool:
        """Send ``msg`` to one game; False if that game is gone or its queue is full
        (``gone`` tells which)."""
        data = encode(msg)
        self.gone = False
        try:
            # Never blocks: a game that does not read its replies fills its queue, and then
            # its replies are dropped rather than the learner stopping for every game.
            self.sock.send_multipart([identity, data], copy=False, flags=zmq.NOBLOCK)
        except zmq.Again:
            return False
        except zmq.ZMQError:  # EHOSTUNREACH (ROUTER_MANDATORY): no connection has that id
            self.gone = True
            return False
        self.bytes_out += len(data)
        return True

    def admit(self, identity: bytes) -> None:
        """The last message's connection carries the session ``identity`` (its Welcome was sent):
        the gate keeps it (``protocol/gate.py``)."""
        if self.gate is not None:
            self.gate.admit(identity, self.last_fd)

    def welcomes(self) -> int:
        """The Welcomes sent so far on the last message's connection."""
        return self.gate.welcomes(self.last_fd) if self.gate is not None else 0

    def release(self, identity: bytes) -> None:
        """The session ``identity`` ended: its connection, if open, counts as pending again."""
        if self.gate is not None:
            self.gate.release(identity)

    def close(self) -> None:
        if self.gate is not None:  # its thread stops before the socket it watches closes
            self.gate.close()
            self.gate = None
        # Replies still queued (a game's final Ack) get up to CLOSE_LINGER_MS to leave; a dead
        # game cannot hold the close up longer than that.
        self.sock.close(linger=CLOSE_LINGER_MS)
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._context is not None:
            self._context.destroy(linger=0)
            self._context = None


class GameChannel:
    """A game's DEALER socket, connected to the learner's endpoint with ``game_id`` as routing id;
    beyond loopback it needs ``security`` (``protocol/security.py``). A refused handshake raises
    HandshakeRefused (``protocol/monitor.py``) from ``poll``/``recv`` at once; a connection that
    breaks once established raises PeerLost from ``send``/``poll``/``recv`` (open a new channel
    to reconnect)."""

    def __init__(self, endpoint: str, game_id: str,
                 max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 security: Security | None = None) -> None:
        self.max_bytes = max_bytes
        check_endpoint(endpoint)
        self.sock = _socket(zmq.DEALER, max_bytes)
        self.sock.setsockopt(zmq.ROUTING_ID, game_id.encode())
        self.endpoint = endpoint
        self._handshake: HandshakeWatch | None = None
        try:
            keys = secure_client(self.sock, endpoint, security)
            self._handshake = HandshakeWatch(self.sock, endpoint, keys)  # before it connects
            self.sock.connect(endpoint)
        except BaseException:
            self.close()
            raise
        self.bytes_in = 0
        self.bytes_out = 0

    def send(self, msg: Message) -> None:
        self._check_lost()
        data = encode(msg)
        self.sock.send(data, copy=False)
        self.bytes_out += len(data)

    def poll(self, timeout_s: float) -> bool:
        if self._handshake is None:
            return bool(self.sock.poll(int(timeout_s * 1000), zmq.POLLIN))
        if self._handshake.poll(timeout_s):  # the socket and its monitor (monitor.py)
            return True
        self._check_lost()
        return bool(self.sock.poll(0, zmq.POLLIN))  # what came in since, ahead of a break

    def _check_lost(self) -> None:
        if self._handshake is not None and self._handshake.broken():
            raise PeerLost(f"the connection to the learner at {self.endpoint} broke")

    def recv(self, timeout_s: float, waiting_for: str) -> Message:
        """The next message; PeerTimeout after ``timeout_s``; RemoteError for an Error message."""
        if not self.poll(timeout_s):
            raise PeerTimeout(f"no reply from the learner within {timeout_s:g} s while waiting for "
                              f"{waiting_for}; is it running and reachable?")
        data = self.sock.recv(copy=True)
        self.bytes_in += len(data)
        msg = decode(data, self.max_bytes)
        if isinstance(msg, Error):
            raise RemoteError(msg)
        return msg

    def close(self) -> None:
        if self._handshake is not None:
            self._handshake.close()
            self._handshake = None
        # A game's last words (the Error that says why it refuses a Welcome, its Bye) get up to
        # CLOSE_LINGER_MS to leave: with no linger, zmq may drop them still queued, and the
        # learner would never learn why the game left. A dead learner holds this up no longer.
        self.sock.close(linger=CLOSE_LINGER_MS)
