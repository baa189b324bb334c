"""A run directory's lock: an exclusive `flock` on `RUN/.lock`, holding the holder's pid.

The lock is on the file that the path names when it is taken: a holder that finds, once it has the
lock, that the path no longer names its file (removed or replaced by another holder meanwhile)
lets go and is refused, so a lock file removed by its holder (a refused start taking away what it
made, a replacement discarding a folder) can never be held by two processes at once.
"""
from __future__ import annotations

import fcntl
import os

LOCK = ".lock"


class LockError(RuntimeError):
    """Another process holds the lock, or the directory is gone (the message says which)."""


def take_lock(path: str, directory: str):
    """An exclusive lock on the lock file `path` of `directory` (created where missing), holding this
    pid; the open file is the lock (close it to let go). LockError where another process holds it."""
    try:
        f = open(path, "a+")
    except FileNotFoundError:
        raise LockError(f"run directory {directory} is gone (deleted, moved or unmounted)") from None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        owner = f.read().strip() or "?"
        f.close()
        raise LockError(f"run directory {directory} is in use by another process (pid {owner}); "
                        "wait for it or use another --out") from None
    try:
        same = os.path.samestat(os.fstat(f.fileno()), os.stat(path))
    except OSError:
        same = False
    if not same:   # the file was removed or replaced while this process took it: someone else holds the place
        f.close()
        raise LockError(f"run directory {directory} is in use by another process (its lock changed hands); "
                        "wait for it or use another --out")
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return f
