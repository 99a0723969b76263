"""The connection monitor: is a game's connection to its learner refused, up, or broken?

ZeroMQ reconnects by itself and says nothing on the socket when a connection is refused or lost;
a game would wait out its timeouts to learn either. So ``protocol/transport.py`` puts a ZeroMQ
socket monitor on every game's DEALER (``HandshakeWatch``), from before it connects until it
closes, and reads its events along with the socket's messages:

==========================================  ===================================================
event                                       meaning
==========================================  ===================================================
``ZMQ_EVENT_HANDSHAKE_SUCCEEDED``           ``done``: the connection is up (again: ``rejoined``
                                            after a break, ZeroMQ having reconnected by itself)
``..._FAILED_AUTH``, before the first       ``HandshakeRefused``: the learner refused this
success                                     game's key
``..._FAILED_PROTOCOL`` or                  ``HandshakeRefused``: the two sides disagree on
``..._FAILED_NO_DETAIL``, before the        CURVE (one has keys, the other not) or the game has
first success                               the wrong learner public key
``..._FAILED_NO_DETAIL`` with a reset       not a refusal (a learner starting or dying), unless
(ECONNRESET, EPIPE, ...)                    with keys it happens ``_RESETS_REFUSED`` times
``ZMQ_EVENT_DISCONNECTED``, once up         ``lost``: the learner died or restarted; the game
                                            reconnects (``PeerLost`` in transport)
==========================================  ===================================================

A refused game thus fails at once with a clear message (what to pass, which key to allow), not
after its handshake timeout. The learner's side needs no monitor: it sees its games' messages.
The keys themselves, and who may connect at all, are ``protocol/security.py``'s.
"""

from __future__ import annotations

import errno
import time
from pathlib import Path

import zmq
from zmq.utils.monitor import recv_monitor_message

from protocol.security import ClientKeys


class HandshakeRefused(RuntimeError):
    """The security handshake with the learner failed: this game is not let in."""


LOST_GRACE_S = 0.5  # [s] once a connection is seen broken, how long messages under way may take


_FAILED = {zmq.EVENT_HANDSHAKE_FAILED_AUTH: "refused by the learner's authenticator",
           zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "protocol error",
           zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "no detail"}


# A connection reset or broken mid-handshake (a learner starting or dying) is not a refusal:
# ZeroMQ retries it.
_TRANSIENT = {errno.ECONNRESET, errno.EPIPE, errno.ECONNABORTED, errno.ETIMEDOUT}
_RESETS_REFUSED = 3


class HandshakeWatch:
    """A socket monitor on a game's DEALER: handshake failures and, later, a broken connection.

    ``poll(timeout_s)`` stands in for the socket's own poll: True when a message is waiting,
    False after the timeout, or once ``lost`` (an established connection broke) and the socket
    has had nothing left to read for up to LOST_GRACE_S after the break was seen,
    HandshakeRefused as soon as a handshake fails. ``done``: a handshake has succeeded.
    """

    def __init__(self, sock: zmq.Socket, endpoint: str, keys: ClientKeys | None) -> None:
        self.sock, self.endpoint, self.keys = sock, endpoint, keys
        self.monitor = sock.get_monitor_socket(
            zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_HANDSHAKE_FAILED_AUTH
            | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
            | zmq.EVENT_DISCONNECTED)
        self.poller = zmq.Poller()
        self.poller.register(sock, zmq.POLLIN)
        self.poller.register(self.monitor, zmq.POLLIN)
        self.done = False  # a handshake has succeeded
        self.lost = False  # an established connection has broken since
        self.resets = 0  # handshakes reset by the peer
        self.lost_at = 0.0  # [s, monotonic] when ``lost`` was first seen
        # ZeroMQ reconnected this socket by itself after the break (a learner back on the same
        # endpoint): what arrives now may come from that new learner, which has had no Hello.
        self.rejoined = False
        self.closed = False

    def poll(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.lost:
            left = max(deadline - time.monotonic(), 0.0)
            events = dict(self.poller.poll(int(left * 1000)))
            if self.monitor in events:
                self.read_events()
                if self.lost:
                    break
            if self.sock in events:
                return True
            if not events:
                return False
        return not self.broken()

    def broken(self) -> bool:
        """True once an established connection has broken and nothing it carried is left to read.

        Easy to miss: what the peer sent just before the break (a final Ack) travels on the
        socket's own pipe, not the monitor's. A poll that found neither can be followed by a
        read of the monitor that finds the event, with the message already waiting behind it;
        so a break counts only once the socket has nothing left, up to LOST_GRACE_S after the
        event was seen. Unless ZeroMQ has meanwhile reconnected the socket by itself: then what
        waits may be a new learner's reply (an Error to a message sent in the gap), and the break
        counts at once. The monitor is read again after the socket: a message's connection
        reports its handshake before the message can be read."""
        self.read_events()
        if not self.lost:
            return False
        if self.sock.poll(self._grace_left_ms(), zmq.POLLIN):
            self.read_events()
            return self.rejoined
        return True

    def _grace_left_ms(self) -> int:
        return max(0, int((self.lost_at + LOST_GRACE_S - time.monotonic()) * 1000))

    def read_events(self) -> None:
        """Take in the monitor's events so far, without waiting."""
        while not self.closed and self.monitor.poll(0):
            event = recv_monitor_message(self.monitor)
            if event["event"] == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self.done, self.rejoined = True, self.lost
            elif event["event"] == zmq.EVENT_DISCONNECTED and self.done and not self.lost:
                self.lost, self.lost_at = True, time.monotonic()
            elif event["event"] in _FAILED and not self.done:
                if event["event"] == zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL and \
                        event["value"] in _TRANSIENT:
                    # With keys, a learner that keeps resetting the handshake rejects the key
                    # we hold for it; once may be a learner starting or dying.
                    self.resets += 1
                    if self.keys is None or self.resets < _RESETS_REFUSED:
                        continue
                raise HandshakeRefused(self._explain(event["event"], event["value"]))

    def _explain(self, event: int, value: int) -> str:
        what = f"the security handshake with the learner at {self.endpoint} failed " \
               f"({_FAILED[event]}, {value})"
        if self.keys is None:
            return (f"{what}: the learner probably requires CURVE keys; pass --keys "
                    f"GAME.key_secret --server-key LEARNER.key (`python launch.py keys` makes a "
                    f"pair)")
        if event == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
            public = Path(self.keys.secret_file).with_suffix(".key")
            return (f"{what}: this game's key is not allowed; add its public key ({public}) to "
                    f"the learner's --allow-keys and restart the learner")
        return (f"{what}: check that --server-key {self.keys.server_public_file} is the "
                f"learner's public key and that the learner was started with --keys")

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.sock.disable_monitor()
            self.monitor.close(linger=0)
