"""protocol/security.py's pure rules, case by case: what an endpoint may look like, what counts as
loopback, and what binding or connecting beyond loopback needs (no sockets)."""

from __future__ import annotations

import pytest

from protocol.security import (
    ClientKeys, Security, ServerKeys, check_endpoint, check_exposure, is_loopback,
)


@pytest.mark.parametrize("endpoint", [
    "tcp://127.0.0.1:5555", "tcp://localhost:1", "tcp://[::1]:5555", "tcp://0.0.0.0:5555",
    "tcp://*:5555", "tcp://learner.lan:5555", "ipc:///tmp/trl.sock", "ipc://x",
])
def test_well_formed_endpoints_pass_unchanged(endpoint: str) -> None:
    assert check_endpoint(endpoint) == endpoint


@pytest.mark.parametrize("endpoint", [
    "127.0.0.1:5555", "tcp://127.0.0.1", "tcp://:5555", "udp://127.0.0.1:5555", "ipc://",
    "inproc://x", "",
])
def test_malformed_endpoints_say_what_they_should_look_like(endpoint: str) -> None:
    with pytest.raises(ValueError, match="must look like tcp://HOST:PORT or ipc://PATH"):
        check_endpoint(endpoint)


@pytest.mark.parametrize("endpoint, loopback", [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.8.9.10:5555", True), ("tcp://[::1]:5555", True),
    ("tcp://localhost:5555", True), ("ipc:///tmp/trl.sock", True),
    ("tcp://0.0.0.0:5555", False), ("tcp://*:5555", False), ("tcp://192.168.1.5:5555", False),
    ("tcp://[::]:5555", False), ("tcp://learner.lan:5555", False),
    ("tcp://localhost.evil.example:5555", False),
])
def test_loopback_is_this_machine_only(endpoint: str, loopback: bool) -> None:
    assert is_loopback(endpoint) is loopback


SERVER = ServerKeys(secret_file="l.key_secret", allowed=("games",))  # type: ignore[arg-type]
CLIENT = ClientKeys(secret_file="g.key_secret", server_public_file="l.key")  # type: ignore[arg-type]


@pytest.mark.parametrize("endpoint, security, role, outcome", [
    ("tcp://127.0.0.1:5555", None, "bind", None),
    ("tcp://127.0.0.1:5555", Security(), "connect", None),
    ("tcp://0.0.0.0:5555", Security(SERVER), "bind", None),
    ("tcp://10.0.0.2:5555", Security(CLIENT), "connect", None),
    ("tcp://0.0.0.0:5555", None, "bind", "binding tcp://0.0.0.0:5555 (not a loopback address) "
     "needs CURVE keys: pass --keys LEARNER.key_secret --allow-keys GAME_KEYS"),
    ("tcp://10.0.0.2:5555", Security(), "connect", "connecting to tcp://10.0.0.2:5555 (not a "
     "loopback address) needs CURVE keys: pass --keys GAME.key_secret --server-key LEARNER.key"),
    ("tcp://*:5555", Security(insecure=True), "bind", "warning: binding tcp://*:5555 without "
     "CURVE keys (--insecure)"),
    ("tcp://10.0.0.2:5555", Security(insecure=True), "connect", "warning: connecting to "
     "tcp://10.0.0.2:5555 without CURVE keys (--insecure)"),
])
def test_exposure_beyond_loopback_needs_keys_or_insecure(endpoint: str, security: Security | None,
                                                         role: str, outcome: str | None) -> None:
    if outcome is None:
        assert check_exposure(endpoint, security, role) is None
    elif outcome.startswith("warning"):
        assert check_exposure(endpoint, security, role).startswith(outcome)  # type: ignore[union-attr]
    else:
        with pytest.raises(ValueError) as info:
            check_exposure(endpoint, security, role)
        assert str(info.value).startswith(outcome)
