"""Who may talk to a learner: loopback by default, CURVE keys beyond it (PROTOCOL.md, "Security").

The rules, which ``protocol/transport.py`` applies to every socket it opens (``check_endpoint``
first: ``tcp://HOST:PORT`` or ``ipc://PATH``):

- **Loopback is the default and needs nothing.** ``tcp://127.0.0.1``, any other loopback address,
  ``localhost`` and ``ipc://`` are reachable only from this machine.
- **Anything else needs CURVE keys or ``insecure``.** A learner binding, or a game connecting to,
  any other address (``0.0.0.0``, ``*``, a LAN address, a host name) without keys raises a
  ValueError that says what to do. ``Security(insecure=True)`` allows it anyway and prints a
  warning on stderr: then anyone who can reach the port can join the run, send it transitions and
  read its weights, in clear text.
- **Keys** are CURVE certificates in pyzmq's (czmq's) format, made by ``write_key_pair``
  (``python launch.py keys``): ``NAME.key`` holds the public key and may be copied anywhere;
  ``NAME.key_secret`` holds the secret key too, is written with mode 0600 and stays on its
  machine. Keys work on loopback as well.
- **The learner** (``ServerKeys``) is a CURVE server with its own secret key; a ZAP authenticator
  (``zmq.auth.thread.ThreadAuthenticator``, on a ZeroMQ context of the learner's own, ZAP domain
  ``ZAP_DOMAIN``, ``ZMQ_ZAP_ENFORCE_DOMAIN`` set) accepts a game only if its public key is one of
  the allowed ones: files ``NAME.key`` and/or directories, of which every ``*.key`` counts. A game
  with another key, or without CURVE, fails the handshake: none of its messages reaches the
  learner, which prints the refused key once. The authenticator starts before the socket binds
  and stops when the channel closes.
- **A game** (``ClientKeys``) is a CURVE client with its own secret key and the learner's public
  key, so it also authenticates the learner: a peer without the learner's secret key cannot
  complete the handshake. Traffic is encrypted both ways.
- **A refused game fails at once with a clear message**, not after its handshake timeout: the
  connection monitor (``protocol/monitor.py``) watches the game's socket from the start.

Nothing here pickles anything; key files are plain text.
"""

from __future__ import annotations

import errno
import ipaddress
import os
import re
import stat
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Union
from urllib.parse import urlsplit

import zmq
import zmq.auth
import zmq.utils.z85

IPC_PATH_MAX = 107  # [bytes] the longest ipc:// path Linux takes (sockaddr_un.sun_path)
ZAP_DOMAIN = "trl"  # the learner's ZAP domain; libzmq asks the authenticator only if one is set
_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")


@dataclass(frozen=True)
class ServerKeys:
    """The learner's keys: its secret certificate and the game public keys it accepts.

    ``allowed``: public certificate files (``NAME.key``) and/or directories; a directory stands
    for every ``*.key`` file in it (not recursively). At least one key must result.
    """

    secret_file: Path
    allowed: tuple[Path, ...]


@dataclass(frozen=True)
class ClientKeys:
    """A game's keys: its secret certificate and the learner's public certificate."""

    secret_file: Path
    server_public_file: Path


@dataclass(frozen=True)
class Security:
    """What a channel may do beyond loopback: use ``keys``, or, with ``insecure``, go in clear.

    ``Security()`` is the default (loopback only, no keys). With keys, ``insecure`` is ignored.
    """

    keys: Union[ServerKeys, ClientKeys, None] = None
    insecure: bool = False


# ------------------------------------------------------------------------------- key files
def write_key_pair(out_dir: Path, name: str, force: bool = False) -> tuple[Path, Path]:
    """Write ``out_dir/name.key`` (public) and ``out_dir/name.key_secret`` (secret, mode 0600)
    with ``zmq.auth.create_certificates``; FileExistsError if either exists, unless ``force``."""
    if not _NAME.fullmatch(name):
        raise ValueError(f"key name {name!r} must match [A-Za-z0-9_.-]{{1,64}}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    public, secret = out_dir / f"{name}.key", out_dir / f"{name}.key_secret"
    existing = [p for p in (public, secret) if p.exists() or p.is_symlink()]
    if existing and not force:
        raise FileExistsError(f"{' and '.join(map(str, existing))} already "
                              f"exist{'s' if len(existing) == 1 else ''}; pass --force to "
                              f"overwrite (games or learners holding the old key lose access)")
    for path in existing:
        path.unlink()
    # The secret file exists with mode 0600 before a key is written into it: create_certificates
    # rewrites it in place, which keeps the mode, so the secret is never readable by others.
    os.close(os.open(secret, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    zmq.auth.create_certificates(out_dir, name)
    os.chmod(secret, 0o600)
    return public, secret


def load_secret(path: Path) -> tuple[bytes, bytes]:
    """(public, secret) z85 keys from a ``NAME.key_secret`` file; ValueError if it has none."""
    public, secret = _load(path)
    if secret is None:
        raise ValueError(f"{path} holds no secret key: pass the NAME.key_secret file made by "
                         f"`python launch.py keys`, not the public NAME.key")
    return public, secret


def _warn_if_readable(path: Path) -> None:
    mode = os.stat(path).st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        print(f"warning: secret key file {path} is accessible by other users "
              f"(mode {stat.S_IMODE(mode):o}); run chmod 600 {path}", file=sys.stderr, flush=True)


def load_public(path: Path) -> bytes:
    """The z85 public key of a ``NAME.key`` file; ValueError for a secret file."""
    public, secret = _load(path)
    if secret is not None:
        raise ValueError(f"{path} holds a secret key; give the other side only the public "
                         f"{Path(path).with_suffix('.key').name}")
    _check_z85(path, public)
    return public


def _check_z85(path: Path, key: bytes | None) -> None:
    """ValueError unless ``key`` is a Curve25519 key in Z85: 40 characters for 32 bytes."""
    try:
        if key is None or len(key) != 40 or len(zmq.utils.z85.decode(key)) != 32:
            raise ValueError
    except (ValueError, KeyError, TypeError):
        raise ValueError(f"{path} does not hold a CURVE public key (40 Z85 characters): remake "
                         f"it with `python launch.py keys`") from None


def load_allowed(paths: tuple[Path, ...]) -> frozenset[bytes]:
    """The z85 public keys of ``ServerKeys.allowed``: files, and every ``*.key`` in directories."""
    keys: set[bytes] = set()
    for path in map(Path, paths):
        files = sorted(path.glob("*.key")) if path.is_dir() else [path]
        keys.update(load_public(f) for f in files)
    if not keys:
        raise ValueError(f"no game public keys (*.key) in {', '.join(map(str, paths)) or '(none)'}"
                         f": pass --allow-keys with the games' NAME.key files or their directory")
    return frozenset(keys)


def _load(path: Path) -> tuple[bytes, bytes | None]:
    if not Path(path).is_file():
        raise ValueError(f"key file {path} not found (make a key pair with "
                         f"`python launch.py keys --out DIR --name NAME`)")
    try:
        return zmq.auth.load_certificate(path)
    except OSError as exc:
        if exc.errno in (errno.EMFILE, errno.ENFILE):  # the process, not the file
            raise ValueError(f"could not read {path}: Too many open files (raise the limit on "
                             f"open files (ulimit -n))") from None
        raise ValueError(f"{path} is not a CURVE certificate: {exc}") from None
    except ValueError as exc:
        raise ValueError(f"{path} is not a CURVE certificate: {exc}") from None


# ------------------------------------------------------------------------------- exposure
def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if it is a ZeroMQ tcp:// or ipc:// address, else a ValueError saying why."""
    parts = urlsplit(endpoint)
    if parts.scheme == "ipc" and len(endpoint) > len("ipc://"):
        path = endpoint[len("ipc://"):]
        if len(path.encode()) > IPC_PATH_MAX:  # the kernel's sun_path, less its final NUL
            raise ValueError(f"endpoint ipc://{path[:40]}...: the path is {len(path.encode())} "
                             f"bytes, more than an ipc:// socket's {IPC_PATH_MAX}; choose a "
                             f"shorter one")
        return endpoint
    if parts.scheme != "tcp" or not parts.hostname or parts.port is None:
        raise ValueError(f"endpoint {endpoint!r} must look like tcp://HOST:PORT or ipc://PATH")
    return endpoint


def is_loopback(endpoint: str) -> bool:
    """True for ipc:// and tcp:// on a loopback address or ``localhost``."""
    parts = urlsplit(endpoint)
    if parts.scheme == "ipc":
        return True
    host = parts.hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(endpoint: str, security: Security | None, role: str) -> str | None:
    """ValueError if ``endpoint`` is beyond loopback with neither keys nor ``insecure``; the
    warning to print if it is beyond loopback with ``insecure`` only; else None.
    ``role`` is "bind" (the learner) or "connect" (a game)."""
    security = security or Security()
    if security.keys is not None or is_loopback(endpoint):
        return None
    if role == "bind":
        what, keys = f"binding {endpoint}", "--keys LEARNER.key_secret --allow-keys GAME_KEYS"
    else:
        what, keys = f"connecting to {endpoint}", "--keys GAME.key_secret --server-key LEARNER.key"
    if not security.insecure:
        raise ValueError(f"{what} (not a loopback address) needs CURVE keys: pass {keys} (make "
                         f"them with `python launch.py keys`), or --insecure to go without "
                         f"authentication or encryption")
    return (f"warning: {what} without CURVE keys (--insecure): anyone who can reach it can join "
            f"the run, send transitions and read the weights, unencrypted")


def check(endpoint: str, security: Security | None, role: str) -> None:
    """What the channel would refuse, without opening a socket: the exposure rule and unreadable
    or wrong key files (ValueError). For command lines, to fail before slow start-up work."""
    check_exposure(endpoint, security, role)
    keys = security.keys if security else None
    if isinstance(keys, ServerKeys):
        load_secret(keys.secret_file)
        load_allowed(keys.allowed)
    elif isinstance(keys, ClientKeys):
        load_secret(keys.secret_file)
        load_public(keys.server_public_file)


# ------------------------------------------------------------------------------- sockets
class _AllowList:
    """The ZAP authenticator's credentials provider: is a game's public key allowed?"""

    def __init__(self, allowed: frozenset[bytes]) -> None:
        self.allowed = allowed
        self.reported: set[bytes] = set()

    def callback(self, domain: str, key: bytes) -> bool:
        if key in self.allowed:
            return True
        if key not in self.reported:  # once per key: a refused game may retry many times
            self.reported.add(key)
            print(f"learner: refused a game whose public key {key.decode()} is not in "
                  f"--allow-keys", file=sys.stderr, flush=True)
        return False


def secure_server(sock: zmq.Socket, endpoint: str, security: Security | None):  # type: ignore[no-untyped-def]
    """Apply ``security`` to the learner's ROUTER before it binds ``endpoint``: the exposure rule,
    then with keys CURVE server options and a started ZAP authenticator on ``sock``'s context
    (which it must not share with another authenticator). Returns the authenticator, to be
    stopped after the socket is closed, or None without keys."""
    warning = check_exposure(endpoint, security, "bind")
    if warning:
        print(warning, file=sys.stderr, flush=True)
    keys = security.keys if security else None
    if keys is None:
        return None
    if not isinstance(keys, ServerKeys):
        raise TypeError(f"a learner takes ServerKeys, not {type(keys).__name__}")
    public, secret = load_secret(keys.secret_file)
    _warn_if_readable(keys.secret_file)
    allow = _AllowList(load_allowed(keys.allowed))
    from zmq.auth.thread import ThreadAuthenticator  # a thread and asyncio: only when needed

    auth = ThreadAuthenticator(sock.context)
    try:
        auth.start()
    except (zmq.ZMQError, RuntimeError) as exc:  # e.g. no descriptor left (ulimit -n)
        _abandon(auth)
        raise zmq.ZMQError(getattr(exc, "errno", None) or errno.EMFILE,
                           f"the CURVE authenticator could not start: {exc}") from None
    auth.configure_curve_callback(ZAP_DOMAIN, credentials_provider=allow)
    sock.curve_server = True
    sock.curve_publickey, sock.curve_secretkey = public, secret
    sock.zap_domain = ZAP_DOMAIN.encode()
    sock.setsockopt(zmq.ZAP_ENFORCE_DOMAIN, 1)  # no authenticator answering: nobody gets in
    return auth


def _abandon(auth) -> None:  # type: ignore[no-untyped-def]
    """Let go of an authenticator whose start failed half-way, so that neither now nor at
    garbage collection it prints a traceback (its pipe may be a closed socket)."""
    pipe, auth.pipe = auth.pipe, None
    if pipe is not None:
        try:
            pipe.close(linger=0)
        except zmq.ZMQError:
            pass
    try:
        super(type(auth), auth).stop()
    except (zmq.ZMQError, AttributeError):
        pass


def secure_client(sock: zmq.Socket, endpoint: str,
                  security: Security | None) -> ClientKeys | None:
    """Apply ``security`` to a game's DEALER before it connects to ``endpoint``: the exposure rule,
    then with keys CURVE client options. Returns the keys applied (None without), which the
    connection monitor (``protocol.monitor.HandshakeWatch``) needs to explain a refusal."""
    warning = check_exposure(endpoint, security, "connect")
    if warning:
        print(warning, file=sys.stderr, flush=True)
    keys = security.keys if security else None
    if keys is not None:
        if not isinstance(keys, ClientKeys):
            raise TypeError(f"a game takes ClientKeys, not {type(keys).__name__}")
        public, secret = load_secret(keys.secret_file)
        _warn_if_readable(keys.secret_file)
        sock.curve_serverkey = load_public(keys.server_public_file)
        sock.curve_publickey, sock.curve_secretkey = public, secret
    return keys
