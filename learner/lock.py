"""One process per run directory: an exclusive lock on ``RUN_DIR/run.lock``.

``launch.py train`` and a hand-started ``launch.py learner`` take the lock before they change
anything in their run directory; a second process on the same directory gets
:class:`RunLocked`, whose message is the one line it prints, and changes nothing. The lock is
``fcntl.flock`` on an open file: the kernel releases it when the process ends, however it ends,
so a learner killed with SIGKILL leaves no stale lock and ``--resume`` goes on at once.

``train`` hands its lock to its child learner: the child inherits the open file (``pass_fds``)
and is told its number in ``TRL_RUN_LOCK_FD``. A flock belongs to the open file, not to the
process, so the child holds the same lock as its parent and no third process can take it while
either lives. The file holds the pid of the process that took it, for the refusal's message.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_FILE = "run.lock"  # in the run directory (protocol.checkpoint.RUN_ENTRIES)
LOCK_FD_ENV = "TRL_RUN_LOCK_FD"  # an inherited descriptor that already holds the lock


class RunLocked(RuntimeError):
    """Another process holds the run directory's lock; the message says which and that nothing
    was changed."""


class RunLock:
    """The lock of one run directory, held from :meth:`take` until :meth:`release` (or until
    the process ends)."""

    def __init__(self, path: Path, fd: int, made_dir: bool = False) -> None:
        self.path, self.fd = path, fd
        self.made_dir = made_dir  # the run directory did not exist before this lock

    @classmethod
    def take(cls, run_dir: Path) -> RunLock:
        """Lock ``run_dir`` (made if missing); RunLocked if another process holds it."""
        run_dir = Path(run_dir)
        path = run_dir / LOCK_FILE
        inherited = _inherited(path)
        if inherited is not None:
            return cls(path, inherited)
        made_dir = not run_dir.exists()
        run_dir.mkdir(parents=True, exist_ok=True)
        if path.is_symlink():
            raise RunLocked(f"{path} is a symbolic link: a run directory's files must be its own;"
                            " remove it; nothing was changed")
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_pid(fd)
            os.close(fd)
            raise RunLocked(f"run directory {run_dir} is in use by another process"
                            f"{f' (pid {holder})' if holder else ''}: one learner or train per "
                            "run directory; nothing was changed") from None
        except OSError:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return cls(path, fd, made_dir)

    def release(self) -> None:
        """Let go of the lock (closing the file releases it; idempotent)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def child_env(self) -> dict[str, str]:
        """What a child started with ``pass_fds=(lock.fd,)`` needs to hold this lock too."""
        return {LOCK_FD_ENV: str(self.fd)}


def _read_pid(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return ""
    return text if text.isdigit() else ""


def _inherited(path: Path) -> int | None:
    """The inherited descriptor of ``LOCK_FD_ENV`` if it is this very lock file (then it already
    holds the lock: a flock belongs to the open file), else None."""
    value = os.environ.get(LOCK_FD_ENV, "")
    if not value.isdigit():
        return None
    fd = int(value)
    try:
        mine, theirs = os.fstat(fd), os.stat(path, follow_symlinks=False)
    except OSError:
        return None
    if (mine.st_dev, mine.st_ino) != (theirs.st_dev, theirs.st_ino):
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # ours already: succeeds at once
    except OSError:
        return None
    os.environ.pop(LOCK_FD_ENV, None)  # taken once: a server made later in-process locks anew
    return fd
