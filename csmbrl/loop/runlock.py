"""One run at a time per run folder: an OS-level lock file holding the owner's pid and host.

Lock
----
``RUN_DIR/.lock`` is locked with ``fcntl.flock`` (exclusive, non-blocking) for the whole run and
holds ``{"pid", "host", "started"}`` of the owner. A second run on the folder fails at once with
:class:`RunLockedError` naming that owner.

Stale locks
-----------
The kernel drops a flock when its process dies, so the lock of a killed run (SIGKILL, power
loss of a local disk) is stale by construction: the next run takes it over, logging the dead
owner, and no pid guessing is needed.

Release
-------
The file is removed on release; an acquirer that locked a file which was removed or replaced
meanwhile retries on the new one, so two runs can never both hold the folder.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
import time
from pathlib import Path
from typing import Any

__all__ = ["LOCK_FILE", "RunLock", "RunLockedError"]

logger = logging.getLogger(__name__)

LOCK_FILE = ".lock"


class RunLockedError(OSError):
    """The run folder is owned by another running process."""


def _owner_text(info: dict[str, Any]) -> str:
    if not info:
        return "another process (owner not yet written)"
    return (f"pid {info.get('pid', '?')} on host {info.get('host', '?')} "
            f"(since {info.get('started', '?')})")


class RunLock:
    """Exclusive lock of a run folder; a context manager (acquire on enter, release on exit)."""

    def __init__(self, run_dir: str | os.PathLike[str]) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self._fd: int | None = None

    @staticmethod
    def _read(fd: int) -> dict[str, Any]:
        try:
            data = os.pread(fd, 4096, 0)
            info = json.loads(data.decode()) if data.strip() else {}
            return info if isinstance(info, dict) else {}
        except (OSError, ValueError):
            return {}

    def acquire(self) -> RunLock:
        """Take the folder or raise :class:`RunLockedError` naming the owner (never waits)."""
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this RunLock")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                info = self._read(fd)
                os.close(fd)
                if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                raise RunLockedError(
                    f"run folder {self.run_dir} is in use by {_owner_text(info)}; wait for that "
                    "run to end or stop it, or choose another --out") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # released (removed) between our open and our lock: try again
                os.close(fd)
                continue
            break
        old = self._read(fd)
        if old:
            logger.warning("run folder %s: taking over the stale lock of %s, which no longer "
                           "runs", self.run_dir, _owner_text(old))
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Remove the lock file and drop the lock (no-op when not held)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.unlink(self.path)  # while still locked: a waiting acquirer then retries
        except FileNotFoundError:
            pass
        finally:
            os.close(fd)

    @property
    def held(self) -> bool:
        """True while this object holds the lock."""
        return self._fd is not None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
