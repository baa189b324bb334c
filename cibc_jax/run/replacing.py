"""`--overwrite`: one run replaced by another, so that a kill at any step leaves one of them whole.

    RUN.overwritten/        the old run, renamed aside in one rename; its `.overwritten-by` marks it
    RUN/.replacing          the new run's mark while the old one waits aside
    RUN.new-PID-N/          the new run's folder, locked and marked, before it takes RUN's name
    RUN.discarded-PID-N/    a folder on its way out (renamed first, so a removal cut short is garbage by name)

`set_aside`: the new folder made under a temporary name, locked and marked; the old run marked;
the old run renamed aside (still under its lock); the new folder renamed to RUN. The new run's
first whole checkpoint removes the old one (`drop_aside`); a run that ends before it puts the old
one back (`put_back`). After a kill, `recover` finishes whichever applies: the new run stands once
one of its checkpoint folders verifies, else the old run comes back. Only folders that carry these
marks or names are renamed or removed, only under their locks, and each removal first renames the
folder to a `.discarded-` name, every step synced (`durable`). A name `RUN.overwritten` that this
code did not make (no mark, or a link) is never touched: recovery ignores it and `--overwrite`
refuses to start beside it.
"""
from __future__ import annotations

import json
import os
import re
import time

from cibc_jax.run import durable
from cibc_jax.run.dir_lock import LOCK, LockError, take_lock

ASIDE = ".overwritten"
OLD_MARK = ".overwritten-by"
NEW_MARK = ".replacing"


class ReplaceError(RuntimeError):
    """The replacement cannot go on as asked (the message says why and where each run is)."""


def real(path: str) -> str:
    """The directory `path` names (a symbolic link's target: that directory is the one replaced)."""
    return os.path.realpath(path).rstrip(os.sep) or os.sep


def aside_of(path: str) -> str:
    return real(path) + ASIDE


def _marked(folder: str, mark: str) -> bool:
    return os.path.isdir(folder) and not os.path.islink(folder) and os.path.isfile(os.path.join(folder, mark))


def genuine_aside(path: str) -> bool:
    """`RUN.overwritten` exists and is the run an --overwrite of RUN set aside."""
    return _marked(aside_of(path), OLD_MARK)


def check_replaceable(path: str) -> None:
    """Before anything is built: refuse a replacement that could not be made whole (the run directory
    holds the process's working directory, or is a mount point), or whose aside name is taken."""
    where = real(path)
    cwd = real(os.getcwd())
    if cwd == where or cwd.startswith(where + os.sep):
        raise ReplaceError(f"--overwrite cannot replace {path}: it holds the current directory; run from outside it")
    if os.path.ismount(where):
        raise ReplaceError(f"--overwrite cannot replace {path}: it is a mount point (the old run is renamed aside "
                           f"beside it); point --out at a folder inside it")
    aside = aside_of(path)
    if os.path.lexists(aside) and not genuine_aside(path):
        raise ReplaceError(f"{aside} exists and is not a run that --overwrite set aside; move it, then run again")
    parent = os.path.dirname(where)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ReplaceError(f"--overwrite cannot replace {path}: the run is renamed aside in {parent}, which is not "
                           f"writable")


def _unique(base: str, kind: str) -> str:
    return f"{base}.{kind}-{os.getpid()}-{time.monotonic_ns()}"


def _discard(folder: str, path: str) -> None:
    """Remove a folder for good: renamed to the run's `RUN.discarded-PID-N` name first (one synced
    rename: a removal cut short leaves a folder that `leftovers` knows by name), then removed."""
    if not os.path.lexists(folder):
        return
    gone = _unique(real(path), "discarded")
    durable.replace(folder, gone)
    durable.remove_tree(gone)


def _remove_mark(folder: str, mark: str) -> None:
    if os.path.lexists(os.path.join(folder, mark)):
        durable.remove_file(os.path.join(folder, mark))


def set_aside(path: str, old_lock):
    """The old run at `path` (locked by this process: `old_lock`) aside and a new folder, locked and
    marked, in its place; returns the new folder's lock. ReplaceError (nothing lost: the old run is
    whole, at `path` or aside) where another process makes `path` meanwhile."""
    where, aside = real(path), aside_of(path)
    new, new_lock = _unique(where, "new"), None
    try:
        durable.make_dir(new)
        new_lock = take_lock(os.path.join(new, LOCK), new)
        durable.write_atomic(os.path.join(new, NEW_MARK), json.dumps({"replacing": where, "pid": os.getpid()}) + "\n")
        durable.write_atomic(os.path.join(where, OLD_MARK), json.dumps({"by": os.getpid(), "aside": aside}) + "\n")
        durable.replace(where, aside)        # the old run aside, still under `old_lock`
    except (OSError, LockError) as err:     # nothing moved: the old run stays where it is
        _remove_mark(where, OLD_MARK)
        _discard(new, path)
        if new_lock is not None:
            new_lock.close()
        raise ReplaceError(f"cannot set the run in {path} aside ({getattr(err, 'strerror', None) or err}); "
                           f"it is as it was") from None
    try:
        durable.replace(new, where)          # fails where another process has made `path` meanwhile (not empty)
    except OSError as err:
        _discard(new, path)
        new_lock.close()
        raise ReplaceError(f"the new run's folder could not take the name {path} ({err.strerror}: another process "
                           f"may have made it meanwhile); the old run is kept, whole, in {aside}") from None
    return new_lock


def _only_ours(folder: str) -> bool:
    """A folder this code made for a new run and nothing else came into (at most its lock and mark)."""
    if not os.path.isdir(folder) or os.path.islink(folder):
        return False
    entries = set(os.listdir(folder))
    return entries <= {LOCK, NEW_MARK} or NEW_MARK in entries


def put_back(path: str, new_lock, aside_lock):
    """The new run at `path` has no whole checkpoint: it goes, and the old run comes back from aside;
    returns the lock now held on `path` (the old run's). `new_lock` may be None where `path` is
    missing; `aside_lock` is taken here where None."""
    where, aside = real(path), aside_of(path)
    if not genuine_aside(path):   # nothing to put back: the run folder is not touched
        raise ReplaceError(f"there is no run set aside in {aside} to put back; {path} is left as it is")
    if aside_lock is None:
        aside_lock = take_lock(os.path.join(aside, LOCK), aside)
    if os.path.lexists(where):
        if not _only_ours(where) or (new_lock is not None and not _holds(new_lock, os.path.join(where, LOCK))):
            aside_lock.close()
            raise ReplaceError(f"{aside} holds the run an interrupted --overwrite set aside, and {path} holds "
                               f"something else; move one of them away")
        gone = _unique(where, "discarded")
        durable.replace(where, gone)         # the new run out of the way, under `new_lock`
    else:
        gone = None
    try:
        durable.replace(aside, where)
    except OSError as err:
        aside_lock.close()
        raise ReplaceError(f"the run set aside could not be put back in {path} ({err.strerror}); it is kept, whole, "
                           f"in {aside}") from None
    finally:
        if gone:
            durable.remove_tree(gone)
        if new_lock is not None:
            new_lock.close()
    _remove_mark(where, OLD_MARK)
    return aside_lock


def _holds(lock, path: str) -> bool:
    """Whether the open lock file `lock` is the file `path` names."""
    try:
        return os.path.samestat(os.fstat(lock.fileno()), os.stat(path))
    except OSError:
        return False


def drop_aside(path: str, aside_lock, synced: str | None = None) -> None:
    """The new run at `path` has a whole checkpoint (`synced`: a folder of it to sync first, where the
    save that wrote it may not have): the old run goes for good."""
    aside = aside_of(path)
    if synced:
        durable.fsync_tree(synced)
        durable.fsync_parent(synced)
    if aside_lock is None:
        aside_lock = take_lock(os.path.join(aside, LOCK), aside)
    try:
        _discard(aside, path)
    finally:
        aside_lock.close()
    _remove_mark(real(path), NEW_MARK)


def leftovers(path: str) -> list[str]:
    """Folders beside `path` that interrupted replacements left and that no run needs: `.discarded-`
    ones, and `.new-` ones holding nothing but their lock and mark whose lock is free. Removed here;
    returns their names."""
    where = real(path)
    parent, base = os.path.dirname(where), os.path.basename(where)
    pattern = re.compile(rf"^{re.escape(base)}\.(discarded|new)-\d+-\d+$")
    removed = []
    for name in sorted(os.listdir(parent)) if os.path.isdir(parent) else []:
        m = pattern.match(name)
        folder = os.path.join(parent, name)
        if not m or os.path.islink(folder):
            continue
        if m.group(1) == "new":
            if not (os.path.isdir(folder) and set(os.listdir(folder)) <= {LOCK, NEW_MARK, NEW_MARK + ".tmp"}):
                continue
            try:
                lock = take_lock(os.path.join(folder, LOCK), folder)
            except LockError:   # a replacement in progress in another process
                continue
            durable.remove_tree(folder)
            lock.close()
        else:
            durable.remove_tree(folder)
        removed.append(name)
    return removed


def stale_marks(path: str) -> None:
    """Marks left in `path` where no replacement is pending (a kill between a mark and a rename)."""
    if not genuine_aside(path) and os.path.isdir(path):
        _remove_mark(real(path), OLD_MARK)
        _remove_mark(real(path), NEW_MARK)
