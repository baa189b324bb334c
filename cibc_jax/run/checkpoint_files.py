"""A checkpoint's files: their sizes and CRC-32 sums, the check against them, what an interrupted
save leaves behind, and the free name a damaged checkpoint is kept under.

A save writes `iter_N.tmp` (orbax's arrays, then meta.json with every file's size and CRC-32,
all synced); where `iter_N` already exists (the same iteration again: a stop, then the run's
end) it renames `iter_N` to `iter_N.old`, then `iter_N.tmp` to `iter_N`, then removes
`iter_N.old`, syncing the directory after each step (`durable`). A kill or a power cut can fall
between any two of these steps. `recover_interrupted` resolves each iteration's folders to the
newest whole copy: a `.tmp` whose meta.json and file sums verify (its write had finished), else
`iter_N` if it verifies, else `.old` if it does (an `iter_N` that does not is kept as
`*.unreadable` beside it), else whichever is there. Only folders that no resume could use are
removed: a `.tmp` that does not verify, orbax's own temporaries, and copies that a newer whole
copy of the same iteration replaces.
"""
from __future__ import annotations

import json
import os
import re
import zlib

from cibc_jax.run import durable

PREFIX = "iter_"
META = "meta.json"
UNREADABLE = ".unreadable"
_FOLDER = re.compile(rf"^{PREFIX}(\d+)(\.tmp|\.old|\.tmp\.orbax-checkpoint-tmp.*|\.orbax-checkpoint-tmp.*)?$")


class DamagedFiles(ValueError):
    """A checkpoint's files do not match its meta.json (the message names the file)."""


def crc32(path: str, chunk: int = 1 << 24) -> int:
    """CRC-32 of a file's bytes (zlib's: about 3 GB/s on one core)."""
    value = 0
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                return value
            value = zlib.crc32(block, value)


def file_sums(path: str) -> dict:
    """Every file under a checkpoint but meta.json: relative path -> {"bytes", "crc32"}."""
    sums = {}
    for here, _, files in os.walk(path):
        for name in files:
            full = os.path.join(here, name)
            rel = os.path.relpath(full, path)
            if rel != META:
                sums[rel] = {"bytes": os.path.getsize(full), "crc32": crc32(full)}
    return sums


def read_meta(path: str) -> dict:
    """The checkpoint's meta.json as a dict (OSError or ValueError where it is not one)."""
    with open(os.path.join(path, META)) as f:
        meta = json.load(f)
    if not isinstance(meta, dict):
        raise ValueError("not a JSON object")
    return meta


def check_files(path: str, meta: dict) -> None:
    """Every file meta.json lists is there, at its size, with its CRC-32 (DamagedFiles naming the
    first that is not); sizes first, so that a truncated file is found without reading the rest.
    Checkpoints written before 2026-12-17 list no files and pass unchecked."""
    listed = meta.get("files", {})
    for rel, want in sorted(listed.items()):
        full = os.path.join(path, rel)
        if not os.path.isfile(full):
            raise DamagedFiles(f"{rel} is missing")
        actual = os.path.getsize(full)
        if actual != want["bytes"]:
            raise DamagedFiles(f"{rel} has {actual:,} bytes of {want['bytes']:,}")
    for rel, want in sorted(listed.items()):
        if crc32(os.path.join(path, rel)) != want["crc32"]:
            raise DamagedFiles(f"{rel} has changed since it was written (its CRC-32 differs)")


def verifies(path: str) -> bool:
    """Whether `path` is a finished save: a meta.json that lists files, and every file matching it."""
    try:
        meta = read_meta(path)
        if not meta.get("files"):
            return False
        check_files(path, meta)
        return True
    except (OSError, ValueError):
        return False


def leftovers(directory: str) -> dict[int, dict[str, str]]:
    """Per iteration, the folders of `directory` that are not plain `iter_N` alone: kind ("final",
    "tmp", "old", "orbax") -> path (orbax's may be several: "orbax:NAME")."""
    if not os.path.isdir(directory):
        return {}
    found: dict[int, dict[str, str]] = {}
    for name in sorted(os.listdir(directory)):
        m = _FOLDER.match(name)
        if not m or not os.path.isdir(os.path.join(directory, name)):
            continue
        suffix = m.group(2) or ""
        kind = {"": "final", ".tmp": "tmp", ".old": "old"}.get(suffix, f"orbax:{name}")
        found.setdefault(int(m.group(1)), {})[kind] = os.path.join(directory, name)
    return {it: kinds for it, kinds in found.items() if set(kinds) != {"final"}}


def free_name(path: str, suffix: str = UNREADABLE) -> str:
    """`path + suffix`, or `path + suffix + ".2"`, ".3", ...: the first that does not exist."""
    candidate, n = path + suffix, 1
    while os.path.lexists(candidate):
        n += 1
        candidate = f"{path}{suffix}.{n}"
    return candidate


def quarantine(path: str, durably: bool = True) -> str:
    """Keep a damaged checkpoint aside under a free `*.unreadable` name; returns that name."""
    kept = free_name(path)
    durable.replace(path, kept, durably)
    return kept


def unreadable(directory: str) -> list[tuple[int, str]]:
    """(iteration, path) of the checkpoints kept aside as unreadable, oldest first."""
    pattern = re.compile(rf"^{PREFIX}(\d+){re.escape(UNREADABLE)}(\.\d+)?$")
    if not os.path.isdir(directory):
        return []
    found = [(int(m.group(1)), os.path.join(directory, name)) for name in os.listdir(directory)
             if (m := pattern.match(name))]
    return sorted(found)


def recover_interrupted(directory: str, durably: bool = True) -> list[str]:
    """Resolve what interrupted saves left in `directory` (see the module docstring); returns one
    line per iteration that had leftovers, saying what was kept and what was removed."""
    lines = []
    for it, kinds in sorted(leftovers(directory).items()):
        final = os.path.join(directory, f"{PREFIX}{it:09d}")
        removed = [os.path.basename(p) for k, p in kinds.items() if k.startswith("orbax:")]
        for k, p in kinds.items():
            if k.startswith("orbax:"):
                durable.remove_tree(p, durably)
        tmp, old, has_final = kinds.get("tmp"), kinds.get("old"), "final" in kinds
        why_old = "replaced by a newer whole copy"
        if tmp and verifies(tmp):
            durable.fsync_tree(tmp, durably)   # a kill may have cut the save's own syncs short
            if has_final:
                durable.remove_tree(final, durably)
                removed.append(f"{os.path.basename(final)} (an older save of it)")
            durable.replace(tmp, final, durably)
            kept = f"its finished save (.tmp verified) as {os.path.basename(final)}"
        elif has_final and (not old or verifies(final)):
            kept = os.path.basename(final)
        elif old and (not has_final or verifies(old)):
            if has_final:   # damaged (e.g. its meta.json came back empty after a power cut): kept aside
                aside = quarantine(final, durably)
                removed.append(f"{os.path.basename(final)} (does not verify; kept as {os.path.basename(aside)})")
            durable.replace(old, final, durably)
            old = None
            kept = f"its previous save (.old) as {os.path.basename(final)}"
        elif has_final:   # neither verifies: the published one stays for the restore to judge
            kept = f"{os.path.basename(final)} (it does not verify)"
            why_old = "does not verify: partly removed"
        else:
            kept = None
        if tmp and os.path.exists(tmp):
            durable.remove_tree(tmp, durably)
            removed.append(f"{os.path.basename(tmp)} (unfinished)")
        if old and os.path.exists(old):
            durable.remove_tree(old, durably)
            removed.append(f"{os.path.basename(old)} ({why_old})")
        said = f"kept {kept}" if kept else "no whole copy"
        lines.append(f"iteration {it}: {said}" + (f"; removed {', '.join(removed)}" if removed else ""))
    return lines
