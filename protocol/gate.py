"""The learner's door: a hard bound on the connections that have not been admitted.

ZeroMQ accepts every TCP connection to a bound ROUTER and has no option that caps their number
(``ZMQ_MAX_SOCKETS`` counts sockets, not connections; ``ZMQ_BACKLOG`` only the kernel's queue
of connections not yet accepted). ``ZMQ_HANDSHAKE_IVL`` closes a connection that has not
completed ZeroMQ's handshake within the deadline, but a flood opens connections faster than the
deadline closes them, and without keys (NULL security) a stranger completes the handshake at
once and may then stay silent for ever. So the learner watches its ROUTER with a socket monitor,
in a thread of its own (it must react while the serve loop trains), and keeps a table of the
connections ZeroMQ holds, by descriptor:

===========================================  ===============================================
event or call                                effect on the table
===========================================  ===============================================
``ZMQ_EVENT_ACCEPTED`` (fd)                  a **pending** connection, accepted now
``ZMQ_EVENT_DISCONNECTED`` (fd)              gone (closed by either side, or by ZeroMQ's
                                             handshake deadline)
``admit(identity, fd)``: a Welcome sent      **admitted**: kept while its session lasts; a
                                             previous connection of that identity is pending
``release(identity)``: its session ended     pending again, from now
a Hello on a connection welcomed             refused (each Welcome carries the network): a
``WELCOMES_PER_CONNECTION`` times            flood of Hellos queues no more Welcomes
more than ``PENDING_CAP`` pending            the oldest pending are shut down until
                                             ``PENDING_CAP`` are left
pending for ``ADMIT_DEADLINE``               shut down
===========================================  ===============================================

Shutting down is ``shutdown(2)`` on ZeroMQ's own descriptor (no new descriptor is made): ZeroMQ
then sees the connection end, closes its descriptor and says ``DISCONNECTED``. So at most
``PENDING_CAP`` connections that no game holds keep a descriptor, plus those ZeroMQ accepts
before the thread hears of them (a burst: measured in ``tests/test_connection_cap.py`` and the
README), and the admitted ones are at most one per session, that is ``games``. A descriptor
is shut down only after checking that it is still a TCP socket bound to the learner's own
address, so a descriptor that ZeroMQ closed and the process reused (a file) is never touched.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass

import zmq
from zmq.utils.monitor import recv_monitor_message

PENDING_CAP = 64  # connections accepted but not admitted that the learner keeps at once
ADMIT_DEADLINE = 60.0  # [s] a connection not admitted by then is closed (a game's default
#                        handshake_timeout: its game has given up waiting for a Welcome)
WELCOMES_PER_CONNECTION = 8  # a learner welcomes one connection at most this often (a game
#                               says Hello once per connection, the conformance kit a few times)
_TICK = 0.1  # [s] the thread checks deadlines and its stop flag this often


@dataclass
class _Conn:
    since: float  # [s] monotonic: accepted, or released by its session
    identity: bytes | None = None  # admitted: the routing id of its session
    welcomes: int = 0  # Welcomes sent on it


class ConnectionGate:
    """The table of the module docstring, kept by a monitor thread on ``sock`` (a ROUTER that
    is not yet bound: the monitor must see every accept). ``close`` stops the thread before the
    socket closes."""

    def __init__(self, sock: zmq.Socket, cap: int = PENDING_CAP,
                 deadline: float = ADMIT_DEADLINE) -> None:
        self.cap, self.deadline = cap, deadline
        self.conns: dict[int, _Conn] = {}
        self.admitted: dict[bytes, int] = {}  # identity -> fd
        self.shut = 0  # connections this gate has shut down
        self.peak = 0  # the most connections ZeroMQ held at once, as far as the table knows
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._addr: tuple[str, int] | str | None = None  # the listener's, once bound
        self._sock = sock
        self._monitor = sock.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
        self._thread = threading.Thread(target=self._run, name="connection-gate", daemon=True)
        self._thread.start()

    def bound(self, address: tuple[str, int] | str) -> None:
        """The address the ROUTER listens on ((host, port), or an ipc path): only sockets bound
        to it are ever shut down."""
        self._addr = address

    @property
    def pending(self) -> int:
        with self._lock:
            return sum(c.identity is None for c in self.conns.values())

    def admit(self, identity: bytes, fd: int) -> None:
        """The connection ``fd`` carries the session ``identity`` now (its Welcome was sent)."""
        with self._lock:
            old = self.admitted.get(identity)
            if old is not None and old != fd and old in self.conns:
                self.conns[old].identity, self.conns[old].since = None, time.monotonic()
            self.admitted[identity] = fd
            # A connection accepted before the thread heard of it is admitted all the same.
            conn = self.conns.get(fd) or _Conn(time.monotonic())
            conn.identity, conn.welcomes = identity, conn.welcomes + 1
            self.conns[fd] = conn

    def welcomes(self, fd: int) -> int:
        """The Welcomes sent on connection ``fd`` so far."""
        with self._lock:
            conn = self.conns.get(fd)
            return conn.welcomes if conn else 0

    def release(self, identity: bytes) -> None:
        """The session ``identity`` ended: its connection, if still open, is pending again."""
        with self._lock:
            fd = self.admitted.pop(identity, None)
            if fd is not None and fd in self.conns:
                self.conns[fd].identity, self.conns[fd].since = None, time.monotonic()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        try:
            self._sock.disable_monitor()
        except zmq.ZMQError:
            pass
        self._monitor.close(linger=0)

    # ------------------------------------------------------------------------------ the thread
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                if self._monitor.poll(int(_TICK * 1000)):
                    while self._monitor.poll(0):  # all that is queued, before acting on it
                        self._event(recv_monitor_message(self._monitor))
                self._enforce(time.monotonic())
            except zmq.ZMQError:  # the context is ending: the learner is closing
                return

    def _event(self, event: dict) -> None:  # type: ignore[type-arg]
        fd = event["value"]
        with self._lock:
            if event["event"] == zmq.EVENT_ACCEPTED:
                known = self.conns.get(fd)
                # The serve loop may have admitted it (a Welcome sent) before this thread heard
                # of its accept: it stays admitted, or the game's own connection would be shut.
                if known is None or known.identity is None:
                    self.conns[fd] = _Conn(time.monotonic())
                self.peak = max(self.peak, len(self.conns))
            else:
                conn = self.conns.pop(fd, None)
                if conn is not None and conn.identity is not None:
                    if self.admitted.get(conn.identity) == fd:
                        del self.admitted[conn.identity]

    def _enforce(self, now: float) -> None:
        with self._lock:
            pending = sorted((c.since, fd) for fd, c in self.conns.items() if c.identity is None)
            over = len(pending) - self.cap
            doomed = [fd for i, (since, fd) in enumerate(pending)
                      if i < over or now - since > self.deadline]
            for fd in doomed:
                del self.conns[fd]  # DISCONNECTED will follow; a reused number starts afresh
        for fd in doomed:
            self.shut += self._shutdown(fd)

    def _shutdown(self, fd: int) -> bool:
        """End ZeroMQ's connection ``fd`` if it is still one of the listener's: True if done."""
        try:
            conn = socket.socket(fileno=fd)  # no new descriptor: detached below
        except OSError:  # closed meanwhile, or no longer a socket
            return False
        try:
            local = conn.getsockname()
            if self._addr is None or (local if isinstance(local, str) else local[:2]) \
                    != self._addr:
                return False
            conn.shutdown(socket.SHUT_RDWR)
            return True
        except OSError:
            return False
        finally:
            conn.detach()
