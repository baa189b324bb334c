"""Checkpoints of the carry: orbax arrays by name, a meta.json, and a fallback past unreadable ones.

    DIR/iter_NNNNNNNNN/   orbax's files of the carry's arrays, by name, and meta.json: the config,
                          the iteration, the zero-size leaves, and every file's size and CRC-32

A checkpoint exists whole or not at all (written under `.tmp`, then renamed). On restore each
file's size and CRC-32 are checked against meta.json before orbax reads anything, so a
truncated, deleted or overwritten file is named exactly and no read is left pending (a failed
orbax read leaves TensorStore callbacks that print tracebacks into a closed event loop later).
What orbax still finds (damaged metadata; older checkpoints without sums) is cut to one line.
Either way the restore falls back to the checkpoint before it with one warning, and the
unreadable one is kept, renamed `*.unreadable`.
"""
from __future__ import annotations

import contextlib
import gc
import glob
import io
import json
import logging
import math
import os
import re
import shutil
import sys
import time
import warnings
import zlib
from typing import Any, Callable

import numpy as np

from cibc_jax.config import TrainConfig, differences

PREFIX = "iter_"
META = "meta.json"
REASON_CHARS = 200


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or does not match this run (the message names it)."""


class UnreadableCheckpoint(CheckpointError):
    """A checkpoint whose files cannot be read (truncated, missing, garbage): a fallback is tried."""

    def __init__(self, path: str, reason: str):
        super().__init__(f"checkpoint {path} is unreadable ({reason})")
        self.path, self.reason = path, reason


# ---------------------------------------------------------------------------------------- names

def named(tree: Any) -> tuple[dict, dict]:
    """A pytree as nested dicts keyed by field/key names (orbax stores names, not positions).

    Returns (arrays, empty): zero-size leaves (orbax cannot store them) go to `empty` as
    name -> (shape, dtype) so that a restore can check them too.
    """
    import jax

    arrays, empty = {}, {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        parts = [_key_name(p) for p in path]
        if _size(leaf) == 0:
            empty[_leaf_name(path)] = [list(np.shape(leaf)), str(np.dtype(leaf.dtype))]
            continue
        node = arrays
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = leaf
    return arrays, empty


def _size(leaf) -> int:
    """Element count of an array or a `jax.ShapeDtypeStruct` (templates may be either)."""
    return math.prod(np.shape(leaf))


def _key_name(entry) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def _leaf_name(path) -> str:
    """A leaf's checkpoint name: its pytree path's field/key names joined by '/'."""
    return "/".join(_key_name(p) for p in path)


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = v
    return out


# ---------------------------------------------------------------------------------------- errors

_SPEC = re.compile(r"See full TensorStore details:.*", re.S)
_DATABASE = re.compile(r' in OCDBT database at local file "[^"]*"')


def reason(err: BaseException, limit: int = REASON_CHARS) -> str:
    """One line of at most `limit` characters saying why a read failed: the innermost message of
    the error's chain (orbax wraps TensorStore's status in a message that prints a whole spec)."""
    chain, seen = [], set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        chain.append(err)
        err = err.__cause__ or err.__context__
    for candidate in reversed(chain):
        text = _DATABASE.sub("", _SPEC.sub("", str(candidate))).strip()
        if text:
            line = " ".join(text.split())
            return line if len(line) <= limit else line[:limit - 3] + "..."
    return type(chain[0]).__name__


@contextlib.contextmanager
def _contained():
    """orbax/TensorStore log every failure at length, and a failed restore can leave reads pending
    that report their own errors when collected (Python's 'Exception ignored in <coroutine ...>').
    Inside this block their logs and output go nowhere, and what a failure leaves behind is
    collected before the block ends, so the user sees our one line and nothing later."""
    loggers = [logging.getLogger(n) for n in ("absl", "orbax", "jax", "tensorstore", "asyncio")]
    levels = [lg.level for lg in loggers]
    hook = sys.unraisablehook
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    sys.unraisablehook = lambda unraisable: None
    try:
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()), \
                warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. orbax's note that a partial restore is partial
            try:
                yield
            finally:
                gc.collect()
    finally:
        sys.unraisablehook = hook
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _quiet_after_failed_save() -> None:
    """After a save failed, orbax's background writes can still report it when they are collected,
    even at interpreter exit (asyncio's "Task exception was never retrieved", 'Exception ignored'):
    from now on those reports of orbax's and TensorStore's go nowhere; the run ends with our line."""
    logging.getLogger("asyncio").setLevel(logging.CRITICAL + 1)
    previous = sys.unraisablehook

    def hook(unraisable):
        frames = []
        tb = getattr(unraisable.exc_value, "__traceback__", None)
        while tb is not None:
            frames.append(tb.tb_frame.f_code.co_filename)
            tb = tb.tb_next
        if any(k in f for f in frames for k in ("orbax", "tensorstore", "asyncio")) or \
                any(k in repr(unraisable.object) for k in ("orbax", "tensorstore", "coroutine")):
            return
        previous(unraisable)
    sys.unraisablehook = hook


# ---------------------------------------------------------------------------------------- listing

def listing(directory: str) -> list[tuple[int, str]]:
    """(iteration, path) of every complete checkpoint in `directory`, oldest first."""
    if not os.path.isdir(directory):
        return []
    out = []
    for name in os.listdir(directory):
        full = os.path.join(directory, name)
        if name.startswith(PREFIX) and name[len(PREFIX):].isdigit() and os.path.isdir(full):
            out.append((int(name[len(PREFIX):]), full))
    return sorted(out)


def _crc32(path: str, chunk: int = 1 << 24) -> int:
    """CRC-32 of a file's bytes (zlib's: about 3 GB/s on one core)."""
    value = 0
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                return value
            value = zlib.crc32(block, value)


def _file_sums(path: str) -> dict:
    """Every file under a checkpoint but meta.json: relative path -> {"bytes", "crc32"}."""
    sums = {}
    for here, _, files in os.walk(path):
        for name in files:
            full = os.path.join(here, name)
            rel = os.path.relpath(full, path)
            if rel != META:
                sums[rel] = {"bytes": os.path.getsize(full), "crc32": _crc32(full)}
    return sums


# ---------------------------------------------------------------------------------------- save

def unfinished(directory: str) -> list[str]:
    """Checkpoint folders a run left unfinished (killed, or out of space, while saving): ours
    (`iter_N.tmp`, `iter_N.old`) and orbax's own temporaries (`*.orbax-checkpoint-tmp*`)."""
    if not os.path.isdir(directory):
        return []
    return sorted(os.path.join(directory, n) for n in os.listdir(directory)
                  if n.startswith(PREFIX) and (".tmp" in n or n.endswith(".old")))


def remove_unfinished(directory: str) -> list[str]:
    """Remove `unfinished(directory)`; returns the names removed."""
    gone = unfinished(directory)
    for path in gone:
        shutil.rmtree(path, ignore_errors=True)
    return [os.path.basename(p) for p in gone]


def save(directory: str, tree: Any, iteration: int, meta: dict, keep: int) -> str:
    """Write `tree` (by name) as the checkpoint of `iteration`, atomically; keep the newest `keep`.

    A save that fails (a full disk, say) leaves no partial folder behind; a full disk or an
    unwritable place is a `diskfull.WriteError` (one line: what, where, how much room), and orbax's
    own reports of it (tracebacks of its threads, asyncio's) go nowhere."""
    import orbax.checkpoint as ocp

    from cibc_jax import diskfull

    arrays, empty = named(tree)
    needed = sum(_size(x) * np.dtype(x.dtype).itemsize for x in _flat(arrays).values())
    final = os.path.join(directory, f"{PREFIX}{iteration:09d}")
    tmp = final + ".tmp"
    with diskfull.writing("a checkpoint", directory, needed):   # says the room left once the debris is gone
        try:
            with _contained():
                os.makedirs(directory, exist_ok=True)
                for path in glob.glob(glob.escape(tmp) + "*"):
                    shutil.rmtree(path)
                with ocp.StandardCheckpointer() as ckpt:
                    ckpt.save(tmp, arrays)
                with open(os.path.join(tmp, META), "w") as f:
                    json.dump({**meta, "iteration": iteration, "empty_leaves": empty, "saved_at": time.time(),
                               "files": _file_sums(tmp)}, f, indent=1)
        except BaseException:
            for path in glob.glob(glob.escape(tmp) + "*"):   # ours and orbax's temporaries: nothing half-written stays
                shutil.rmtree(path, ignore_errors=True)
            _quiet_after_failed_save()
            raise
    old = None
    if os.path.exists(final):  # the same iteration again (a stop, then the end): the newer state wins
        old = f"{final}.old"
        os.replace(final, old)
    os.replace(tmp, final)  # a checkpoint exists whole or not at all
    if old:
        shutil.rmtree(old, ignore_errors=True)
    for _, stale in listing(directory)[:-keep]:
        shutil.rmtree(stale, ignore_errors=True)
    return final


# ---------------------------------------------------------------------------------------- restore

def restore(directory: str, template: Any, cfg: TrainConfig, warn: Callable[[str], None] = print,
            part: str | None = None, iteration: int | None = None, quarantine: bool = True,
            older: Callable[[dict], tuple[Any, TrainConfig] | None] | None = None):
    """(tree, iteration, config) of the newest readable checkpoint that matches `template` and `cfg`.

    A checkpoint that cannot be read (a data file truncated, missing or garbage; damaged
    metadata or meta.json) is skipped for the one before it with one warning line naming both,
    the file and the reason; with `quarantine` it is renamed `*.unreadable` (kept). A checkpoint
    that reads but does not match is an error, not skipped, unless `older(its config)` gives the
    (template, config) it was written with (a shorter run that `cfg` extends); the config
    returned is the one the tree was read with. `part` restores one field of the carry alone
    (`template` is that field; e.g. "agents": the replay buffers are not read). `iteration`
    takes that checkpoint only.
    """
    found = listing(directory)
    if not found:
        raise CheckpointError(f"no checkpoint in {directory}; nothing to resume")
    if iteration is not None:
        found = [(i, p) for i, p in found if i == iteration]
        if not found:
            raise CheckpointError(f"no checkpoint of iteration {iteration} in {directory}")
    skipped = []  # (path, reason) of the unreadable ones, newest first
    for position in range(len(found) - 1, -1, -1):
        it, path = found[position]
        try:
            meta = _read_meta(path)
            _check_files(path, meta)
            use_template, use_cfg = template, cfg
            if differences(meta.get("config", {}), cfg.to_dict()) and older is not None:
                earlier = older(meta.get("config", {}))
                if earlier is not None:
                    use_template, use_cfg = earlier
            wrapped = use_template if part is None else {part: use_template}
            metadata = _read_metadata(path)
            if part is not None:  # only the names under `part`, arrays and zero-size leaves alike
                metadata = {k: v for k, v in metadata.items() if k.split("/")[0] == part}
                meta = {**meta, "empty_leaves": {k: v for k, v in meta.get("empty_leaves", {}).items()
                                                 if k.split("/")[0] == part}}
            _check_matches(path, meta, metadata, wrapped, use_cfg)
            restored = _read_arrays(path, wrapped, partial=part is not None)
        except UnreadableCheckpoint as err:
            skipped.append((path, err.reason))
            if quarantine:
                os.replace(path, f"{path}.unreadable")
            continue
        if skipped:
            warn("warning: " + _skipped_line(skipped, quarantine) + f"; using {os.path.basename(path)} instead")
        return (restored if part is None else restored[part]), it, use_cfg
    raise CheckpointError(_skipped_line(skipped, quarantine) + "; no intact checkpoint is left to resume from")


def _skipped_line(skipped: list, quarantine: bool) -> str:
    """One line for the unreadable checkpoints: the newest's path and reason, how many more."""
    path, why = skipped[0]
    more = f" (and {len(skipped) - 1} older one(s))" if len(skipped) > 1 else ""
    kept = "; kept as *.unreadable" if quarantine else ""
    return f"checkpoint {path} is unreadable ({why}){more}{kept}"


def _read_meta(path: str) -> dict:
    file = os.path.join(path, META)
    try:
        with open(file) as f:
            meta = json.load(f)
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
        return meta
    except (OSError, ValueError) as err:
        raise UnreadableCheckpoint(path, f"{META}: {reason(err)}") from None


def _check_files(path: str, meta: dict) -> None:
    """Every file meta.json lists is there, at its size, with its CRC-32, before orbax reads any of
    it: a damaged file is named, and no read is left pending (checkpoints written before
    2026-12-17 list no files and go to orbax unchecked)."""
    listed = meta.get("files", {})
    for rel, want in sorted(listed.items()):
        full = os.path.join(path, rel)
        if not os.path.isfile(full):
            raise UnreadableCheckpoint(path, f"{rel} is missing")
        actual = os.path.getsize(full)
        if actual != want["bytes"]:
            raise UnreadableCheckpoint(path, f"{rel} has {actual:,} bytes of {want['bytes']:,}")
    for rel, want in sorted(listed.items()):
        if _crc32(os.path.join(path, rel)) != want["crc32"]:
            raise UnreadableCheckpoint(path, f"{rel} has changed since it was written (its CRC-32 differs)")


def _read_metadata(path: str) -> dict:
    import orbax.checkpoint as ocp

    try:
        with _contained(), ocp.StandardCheckpointer() as ckpt:
            found = ckpt.metadata(path)
            tree = getattr(getattr(found, "item_metadata", None), "tree", None)
            if tree is None:
                raise ValueError("orbax finds no array metadata in it (_METADATA or manifest.ocdbt damaged)")
        return _flat(dict(tree))
    except Exception as err:  # orbax raises many kinds; the user needs one line
        raise UnreadableCheckpoint(path, f"its metadata: {reason(err)}") from None


def _check_matches(path: str, meta: dict, metadata: dict, template: Any, cfg: TrainConfig) -> None:
    diff = differences(meta.get("config", {}), cfg.to_dict())
    if diff:
        raise CheckpointError(f"checkpoint {path} was written by another config: " + "; ".join(diff))
    arrays, empty = named(template)
    want = _flat(arrays)
    missing = sorted(set(want) - set(metadata))
    extra = sorted(set(metadata) - set(want))
    reshaped = [f"{name} {tuple(metadata[name].shape)}/{np.dtype(metadata[name].dtype)} != "
                f"{tuple(np.shape(leaf))}/{np.dtype(leaf.dtype)}"
                for name, leaf in want.items() if name in metadata
                and (tuple(metadata[name].shape) != tuple(np.shape(leaf))
                     or np.dtype(metadata[name].dtype) != np.dtype(leaf.dtype))]
    saved_empty = meta.get("empty_leaves", {})
    reshaped += [f"{name} {tuple(saved_empty[name][0])} != {tuple(spec[0])}" for name, spec in empty.items()
                 if name in saved_empty and list(saved_empty[name]) != list(spec)]
    missing += sorted(set(empty) - set(saved_empty))
    extra += sorted(set(saved_empty) - set(empty))
    problems = ([f"missing {', '.join(missing[:5])}"] if missing else []) + \
               ([f"unexpected {', '.join(extra[:5])}"] if extra else []) + \
               ([f"mismatched {', '.join(reshaped[:5])}"] if reshaped else [])
    if problems:
        raise CheckpointError(f"checkpoint {path} does not match this run: " + "; ".join(problems))


def _read_arrays(path: str, template: Any, partial: bool = False) -> Any:
    import jax
    import orbax.checkpoint as ocp

    arrays, _ = named(template)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, arrays)
    try:
        with _contained():
            if partial:
                with ocp.PyTreeCheckpointer() as ckpt:
                    restore_args = jax.tree.map(lambda a: ocp.ArrayRestoreArgs(restore_type=np.ndarray,
                                                                               dtype=a.dtype), abstract)
                    restored = ckpt.restore(path, args=ocp.args.PyTreeRestore(
                        item=abstract, restore_args=restore_args, partial_restore=True))
            else:
                with ocp.StandardCheckpointer() as ckpt:
                    restored = ckpt.restore(path, abstract)
    except Exception as err:
        raise UnreadableCheckpoint(path, reason(err)) from None
    restored = _flat(restored)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    values = []
    for key_path, leaf in leaves:
        values.append(np.zeros(np.shape(leaf), leaf.dtype) if _size(leaf) == 0
                      else restored[_leaf_name(key_path)])
    return jax.tree_util.tree_unflatten(treedef, values)
