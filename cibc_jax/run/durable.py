"""File-system steps that survive a power cut: data synced before it is published, and every rename,
creation or removal that publishes or removes something synced in its parent directory.

A rename or a new directory entry lives in its parent directory's data: until that directory is
synced a power cut can undo it (POSIX; ext4 and XFS commit such changes with the next journal
transaction, which may come seconds later). So a removal that relies on a rename (the previous
copy of a checkpoint, once the new one is published) must come after the parent is synced, or a
power cut can leave neither. `enabled=False` in each call skips the syncs (the benchmark of their
cost, experiments/bench_save.py).
"""
from __future__ import annotations

import os
import shutil


def fsync_path(path: str, enabled: bool = True) -> None:
    """Sync a file's data or a directory's entries to the disk."""
    if not enabled:
        return
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if os.path.isdir(path) else 0)
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_parent(path: str, enabled: bool = True) -> None:
    """Sync the directory that holds `path` (its entry: a rename, a creation, a removal)."""
    fsync_path(os.path.dirname(os.path.abspath(path)), enabled)


def fsync_tree(path: str, enabled: bool = True) -> None:
    """Sync every file under `path`, then every directory bottom-up, `path` itself last."""
    if not enabled:
        return
    for here, dirs, files in os.walk(path, topdown=False):
        for name in files:
            full = os.path.join(here, name)
            if not os.path.islink(full):
                fsync_path(full)
        fsync_path(here)


def replace(src: str, dst: str, enabled: bool = True) -> None:
    """`os.replace(src, dst)`, then the parent synced: once this returns, the rename holds."""
    os.replace(src, dst)
    fsync_parent(dst, enabled)


def make_dir(path: str, enabled: bool = True) -> None:
    """Create one directory (its parent must exist: a vanished parent is an error, not recreated)."""
    if not os.path.isdir(path):
        os.mkdir(path)
        fsync_parent(path, enabled)


def remove_tree(path: str, enabled: bool = True) -> None:
    """Remove a directory tree (what is gone stays gone); a missing one is nothing to do."""
    if os.path.lexists(path):
        shutil.rmtree(path, ignore_errors=True)
        fsync_parent(path, enabled)


def remove_file(path: str, enabled: bool = True) -> None:
    """Remove one file (a missing one is nothing to do), its directory's entry synced."""
    if os.path.lexists(path):
        os.remove(path)
        fsync_parent(path, enabled)


def write_atomic(path: str, text: str, enabled: bool = True) -> None:
    """Replace `path` with `text` whole or not at all, and durably."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        if enabled:
            os.fsync(f.fileno())
    replace(tmp, path, enabled)
