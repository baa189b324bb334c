"""Disk and file-system faults: a full disk, a place that cannot be written, or one that has gone,
said in one line.

Every write of a run (checkpoints, metrics rows, TensorBoard events, the curve and the videos,
evaluate's record) goes through `writing(what, directory)`: an OSError of a full disk (ENOSPC,
EDQUOT) or of an unwritable place (EROFS, EACCES, EPERM; a file where a directory should be),
also one that orbax or TensorStore wraps in its own message, becomes a `WriteError` whose
message says what was being written where and how much room there is; so does any failure
while `directory` no longer exists (deleted, moved or unmounted under the run: `gone`). The CLI
adds the checkpoint to resume from.
"""
from __future__ import annotations

import contextlib
import errno
import os
import shutil

NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
UNWRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EISDIR)
# What TensorStore (under orbax) says where Python would raise OSError(ENOSPC): its status text.
_NO_SPACE_TEXT = ("No space left on device", "Disk quota exceeded")
_READ_ONLY_TEXT = ("Read-only file system",)


class WriteError(RuntimeError):
    """A write failed for want of space or permission. `full` says which; the message is one line."""

    def __init__(self, message: str, *, what: str, directory: str, full: bool, needed: int | None = None,
                 gone: bool = False):
        super().__init__(message)
        self.what, self.directory, self.full, self.needed, self.gone = what, directory, full, needed, gone


def fault_of(err: BaseException) -> int | None:
    """The errno of a full disk or an unwritable place somewhere in `err`'s chain, else None."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in NO_SPACE + UNWRITABLE:
            return err.errno
        text = str(err)
        if any(t in text for t in _NO_SPACE_TEXT):
            return errno.ENOSPC
        if any(t in text for t in _READ_ONLY_TEXT):
            return errno.EROFS
        err = err.__cause__ or err.__context__
    return None


GONE = (errno.ENOENT, errno.ESTALE, errno.ENODEV)
_GONE_TEXT = ("No such file or directory", "NOT_FOUND")


def missing_path(err: BaseException, under: str) -> bool:
    """Whether `err`'s chain says a path under `under` is missing (deleted, or a stale or unmounted file
    system): an OSError of that kind naming such a path (or none), or orbax's text naming one."""
    seen, under = set(), os.path.abspath(under)
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in GONE:
            named = err.filename
            if named is None or os.path.abspath(str(named)).startswith(under):
                return True
        elif any(t in str(err) for t in _GONE_TEXT) and under in str(err):
            return True
        err = err.__cause__ or err.__context__
    return False


def existing(path: str) -> str:
    """`path`, or its nearest ancestor that exists (where a new directory would be made)."""
    path = os.path.abspath(path)
    while not os.path.exists(path) and os.path.dirname(path) != path:
        path = os.path.dirname(path)
    return path


def free_bytes(path: str) -> int:
    """Bytes free to an unprivileged writer on the file system that holds (or would hold) `path`."""
    return shutil.disk_usage(existing(path)).free


def human(n: float) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} bytes"


def gone_message(what: str, directory: str) -> str:
    return f"cannot write {what} in {directory}: the directory is gone (deleted, moved or unmounted)"


def message(what: str, directory: str, code: int, needed: int | None = None) -> str:
    if code in NO_SPACE:
        room = f"{human(free_bytes(directory))} free"
        return (f"disk full writing {what} in {directory} ("
                + (f"needs about {human(needed)}, " if needed else "") + f"{room})")
    return f"cannot write {what} in {directory}: {os.strerror(code)}"


@contextlib.contextmanager
def writing(what: str, directory: str, needed: int | None = None, root: str | None = None):
    """Faults of a full disk or an unwritable place inside the block become one `WriteError`; so does a
    missing path under `root` (default: `directory`; a run's folder, `directory` being inside it)
    where `root` itself is gone."""
    try:
        yield
    except WriteError:
        raise
    except Exception as err:
        code = fault_of(err)
        if code is None:
            place = root or directory
            if not os.path.isdir(place) and missing_path(err, place):
                raise WriteError(gone_message(what, place), what=what, directory=directory, full=False,
                                 needed=needed, gone=True) from None
            raise
        raise WriteError(message(what, directory, code, needed), what=what, directory=directory,
                         full=code in NO_SPACE, needed=needed) from None
