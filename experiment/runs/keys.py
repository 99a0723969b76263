"""The run's own CURVE keys: so that only a run's own processes join it, on loopback too (any
local user can reach 127.0.0.1).

``train`` makes them (:func:`run_keys`) and hands each child its options; a hand-started
``launch.py learner`` makes the same in its run directory once it holds the directory's lock
(:func:`own_keys`); a hand-started ``launch.py game`` finds game-INDEX's pair there
(:func:`game_keys`), waiting a stated time for a learner that is starting. Layout:
``RUN_DIR/keys/`` (mode 0700) holds ``learner.key``, ``learner.key_secret`` and
``game-I.key``/``game-I.key_secret`` (secrets 0600), and ``games/`` the public halves the learner
allows.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

KEYS_DIR = "keys"


def run_keys(run_dir: Path, games: int) -> tuple[list[str], list[list[str]]]:
    """The run's own CURVE keys, so that only its own processes join it, on loopback too (any
    local user can reach 127.0.0.1): made once in ``RUN_DIR/keys`` (mode 0700, secrets 0600) and
    kept for a resume. Returns the learner's options and each game's (``--keys``,
    ``--allow-keys`` / ``--server-key``). A process without a game's secret key cannot complete
    the CURVE handshake, so it can neither send the learner a message nor take a game's id."""
    import shutil

    from protocol.security import write_key_pair

    keys, allowed = run_dir / KEYS_DIR, run_dir / KEYS_DIR / "games"
    keys.mkdir(mode=0o700, exist_ok=True)
    os.chmod(keys, 0o700)
    allowed.mkdir(exist_ok=True)
    games_args = []
    for name in ("learner", *(f"game-{i}" for i in range(games))):
        if not (keys / f"{name}.key_secret").is_file() or not (keys / f"{name}.key").is_file():
            write_key_pair(keys, name, force=True)
        if name != "learner":
            shutil.copyfile(keys / f"{name}.key", allowed / f"{name}.key")  # the public half
            games_args.append(["--keys", str(keys / f"{name}.key_secret"), "--server-key",
                               str(keys / "learner.key")])
    return ["--keys", str(keys / "learner.key_secret"), "--allow-keys", str(allowed)], games_args


# [s] a game waits this long for a starting learner to write the run's keys (as long as for its
# Welcome, game.client.HANDSHAKE_WAIT: a loaded machine can take minutes to start a learner)
KEYS_WAIT = 300.0


def game_keys(run_dir: Path, index: int, wait: float = KEYS_WAIT) -> Any:
    """The ClientKeys of game ``index`` in ``run_dir``'s own keys (``RUN_DIR/keys``, made by the
    learner): waits up to ``wait`` seconds for a learner that is starting to write them, then
    ValueError saying what is missing."""
    from protocol.security import ClientKeys

    keys = run_dir / KEYS_DIR
    secret, public = keys / f"game-{index}.key_secret", keys / "learner.key"
    deadline = time.monotonic() + wait
    while not (secret.is_file() and public.is_file()):
        if time.monotonic() >= deadline:
            have = sorted(p.name for p in keys.glob("game-*.key_secret")) if keys.is_dir() else []
            raise ValueError(
                f"no key for game-{index} in {keys} after {wait:g} s ("
                + (f"it holds {', '.join(have)}: is --index right?" if have else
                   "start the learner with --run-dir " + str(run_dir) + " first")
                + "), or give --keys/--server-key, or --no-authentication")
        time.sleep(0.1)
    return ClientKeys(secret, public)


def own_keys(run_dir: Path, resume: bool, games: int) -> tuple[Any, Any]:
    """(the run directory's lock, the learner's Security) for a learner with the run's own keys:
    refused where no learner may start, before anything is written; then locked; then the keys
    made in ``RUN_DIR/keys`` (kept if there) as ``train`` makes them (:func:`run_keys`)."""
    from learner.lock import RunLock
    from learner.state import refuse_start
    from protocol.security import Security, ServerKeys

    refuse_start(run_dir, resume)
    lock = RunLock.take(run_dir)
    try:
        refuse_start(run_dir, resume)  # again, now that no other process can start here
        learner_keys, _ = run_keys(run_dir, games)
    except BaseException:
        lock.release()
        raise
    return lock, Security(ServerKeys(Path(learner_keys[1]), (Path(learner_keys[3]),)))
