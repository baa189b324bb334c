"""Checkpoints of the carry: orbax arrays by name, a meta.json, and a fallback past unreadable ones.

    DIR/iter_NNNNNNNNN/   orbax's files of the carry's arrays, by name, and meta.json: the config,
                          the iteration, the zero-size leaves, and every file's size and CRC-32

A checkpoint exists whole or not at all (written under `.tmp`, synced, then renamed, the directory
synced after each rename and removal: `durable`); where a kill or a power cut falls between the
steps of a save, the next start keeps the newest whole copy (`checkpoint_files.recover_interrupted`).
On restore each
file's size and CRC-32 are checked against meta.json before orbax reads anything, so a
truncated, deleted or overwritten file is named exactly and no read is left pending (a failed
orbax read leaves TensorStore callbacks that print tracebacks into a closed event loop later).
What orbax still finds (damaged metadata; older checkpoints without sums) is cut to one line.
Either way the restore falls back to the checkpoint before it with one warning, and the
unreadable one is kept, renamed `*.unreadable` (`*.unreadable.2`, ... where that name is taken);
a later save prunes it once it is older than every checkpoint kept.
"""
from __future__ import annotations

import glob
import json
import math
import os
import re
import shutil
import time
from typing import Any, Callable

import numpy as np

from cibc_jax.run import checkpoint_files, durable, orbax_reports
from cibc_jax.config import TrainConfig, differences

PREFIX = checkpoint_files.PREFIX
META = checkpoint_files.META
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


# ---------------------------------------------------------------------------------------- save

def recover_interrupted(directory: str, durably: bool = True) -> list[str]:
    """What interrupted saves left, resolved to the newest whole copy of each iteration (one line per
    iteration; `checkpoint_files.recover_interrupted`)."""
    return checkpoint_files.recover_interrupted(directory, durably)


def _alone():
    """orbax's multiprocessing options for a save or read that this process makes by itself. In a run
    of several processes one process writes each checkpoint (from the gathered carry) and each reads
    for itself (`run.processes`); orbax's default (every process takes part, with barriers across
    all of them) would wait forever for processes that are not saving. One process: its default."""
    import jax
    import orbax.checkpoint as ocp
    me = jax.process_index() if jax.distributed.is_initialized() else 0
    return ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})


def standard_checkpointer():
    """orbax's StandardCheckpointer for this process alone (`_alone`)."""
    import orbax.checkpoint as ocp
    return ocp.StandardCheckpointer(multiprocessing_options=_alone())


def save(directory: str, tree: Any, iteration: int, meta: dict, keep: int, durably: bool = True,
         root: str | None = None) -> str:
    """Write `tree` (by name) as the checkpoint of `iteration`, atomically and durably; keep the newest
    `keep` (and the `*.unreadable` ones no older than the oldest kept).

    Every file and folder of the checkpoint is synced before it is published by a rename, and the
    directory after each rename and removal, so a power cut keeps the newest published copy
    (`durable`; `durably=False` skips the syncs, for their benchmark). A save that fails leaves no
    partial folder behind; a full disk or an unwritable place is a `diskfull.WriteError` (one line:
    what, where, how much room), and orbax's own reports of it (tracebacks of its threads,
    asyncio's) are dropped (`orbax_reports`); any other error, and Ctrl-C, propagate unchanged. `root`:
    the run directory `directory` belongs to (whose vanishing is a WriteError too)."""
    import orbax.checkpoint as ocp

    from cibc_jax.run import diskfull

    arrays, empty = named(tree)
    needed = sum(_size(x) * np.dtype(x.dtype).itemsize for x in _flat(arrays).values())
    final = os.path.join(directory, f"{PREFIX}{iteration:09d}")
    tmp = final + ".tmp"
    with diskfull.writing("a checkpoint", directory, needed, root=root):   # says the room left once the debris is gone
        try:
            with orbax_reports.contained():
                durable.make_dir(directory, durably)   # not makedirs: a vanished run directory is an error
                for path in glob.glob(glob.escape(tmp) + "*"):
                    shutil.rmtree(path)
                with standard_checkpointer() as ckpt:
                    ckpt.save(tmp, arrays)
                with open(os.path.join(tmp, META), "w") as f:
                    json.dump({**meta, "iteration": iteration, "empty_leaves": empty, "saved_at": time.time(),
                               "files": checkpoint_files.file_sums(tmp)}, f, indent=1)
                durable.fsync_tree(tmp, durably)   # the arrays, orbax's metadata, meta.json and their folders
        except BaseException:
            for path in glob.glob(glob.escape(tmp) + "*"):   # ours and orbax's temporaries: nothing half-written stays
                shutil.rmtree(path, ignore_errors=True)
            raise
        old = None
        if os.path.exists(final):  # the same iteration again (a stop, then the end): the newer state wins
            old = f"{final}.old"
            durable.replace(final, old, durably)
        # A kill between the renames leaves .old and .tmp: recover_interrupted resolves them. The new
        # copy's rename is synced before anything it replaces is removed.
        durable.replace(tmp, final, durably)
        if old:
            durable.remove_tree(old, durably)
        kept = listing(directory)[-keep:]
        for _, stale in listing(directory)[:-keep]:
            durable.remove_tree(stale, durably)
        for it, aside in checkpoint_files.unreadable(directory):
            if it < kept[0][0]:
                durable.remove_tree(aside, durably)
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
                checkpoint_files.quarantine(path)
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
    try:
        return checkpoint_files.read_meta(path)
    except json.JSONDecodeError as err:   # its own message: the chain's innermost is json's StopIteration
        empty = os.path.isfile(os.path.join(path, META)) and os.path.getsize(os.path.join(path, META)) == 0
        raise UnreadableCheckpoint(path, f"{META} is empty" if empty else f"{META} is not JSON: {err.msg} "
                                   f"(line {err.lineno})") from None
    except (OSError, ValueError) as err:
        raise UnreadableCheckpoint(path, f"{META}: {reason(err)}") from None


def _check_files(path: str, meta: dict) -> None:
    """Every file meta.json lists is there, at its size, with its CRC-32, before orbax reads any of
    it: a damaged file is named, and no read is left pending."""
    try:
        checkpoint_files.check_files(path, meta)
    except checkpoint_files.DamagedFiles as err:
        raise UnreadableCheckpoint(path, str(err)) from None


def _read_metadata(path: str) -> dict:
    import orbax.checkpoint as ocp

    try:
        with orbax_reports.contained(), standard_checkpointer() as ckpt:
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
        with orbax_reports.contained():
            if partial:
                alone = _alone()
                with ocp.Checkpointer(ocp.PyTreeCheckpointHandler(multiprocessing_options=alone),
                                      multiprocessing_options=alone) as ckpt:
                    restore_args = jax.tree.map(lambda a: ocp.ArrayRestoreArgs(restore_type=np.ndarray,
                                                                               dtype=a.dtype), abstract)
                    restored = ckpt.restore(path, args=ocp.args.PyTreeRestore(
                        item=abstract, restore_args=restore_args, partial_restore=True))
            else:
                with standard_checkpointer() as ckpt:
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
