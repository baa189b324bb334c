"""The run directory: the one owner of its layout (config, metric rows, checkpoints, artefacts, lock).

    RUN/config.json            the TrainConfig, written once before the first chunk
    RUN/metrics.jsonl          one JSON row per line: {"kind": "train" | "eval", "iteration", "frames", ...}
    RUN/metrics.dropped.jsonl  rows taken out of metrics.jsonl on a resume (logged after the checkpoint it resumed)
    RUN/checkpoints/iter_NNNNNNNNN/   orbax arrays of the carry, by name, and meta.json
    RUN/curve.png, eval.gif, transfer.png
    RUN/.lock                  held (flock) by the process that trains in RUN

Nothing here is deleted or overwritten silently: rows dropped on a resume move to
metrics.dropped.jsonl, an unreadable checkpoint is renamed `*.unreadable` and kept, and
only the newest `keep` checkpoints are pruned to (each holds the replay buffers).
"""
from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import shutil
import time
import warnings
from typing import Any, Iterable

import numpy as np

from cibc_jax.config import ConfigError, TrainConfig, differences

CONFIG, METRICS, DROPPED, CHECKPOINTS, LOCK = "config.json", "metrics.jsonl", "metrics.dropped.jsonl", "checkpoints", ".lock"
CURVE, VIDEO, TRANSFER = "curve.png", "eval.gif", "transfer.png"
_PREFIX = "iter_"


class RunDirError(RuntimeError):
    """The run directory cannot be used as asked (the message says why and what to do)."""


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or does not match this run (the message names it)."""


class UnreadableCheckpoint(CheckpointError):
    """A checkpoint whose files cannot be read (truncated, missing, garbage): a fallback is tried."""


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


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0][:300]}" if text else type(err).__name__


@contextlib.contextmanager
def _quiet_orbax():
    """orbax/TensorStore log every failure at length; the user gets our one line instead."""
    loggers = [logging.getLogger(n) for n in ("absl", "orbax", "jax", "tensorstore")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


class RunDir:
    """A run directory at `path` (see the module docstring)."""

    def __init__(self, path: str):
        self.path = path
        self._lock_file = None

    def file(self, name: str) -> str:
        return os.path.join(self.path, name)

    @property
    def checkpoint_dir(self) -> str:
        return os.path.abspath(self.file(CHECKPOINTS))

    # ------------------------------------------------------------------ state of the directory
    def exists(self) -> bool:
        return os.path.exists(self.path)

    def started(self) -> bool:
        """A run has written a checkpoint here (a directory with only a config.json has not)."""
        return bool(self.checkpoints())

    def check_usable(self) -> None:
        """Refuse a path that is a file or cannot be written, before anything is written."""
        if os.path.exists(self.path) and not os.path.isdir(self.path):
            raise RunDirError(f"run directory {self.path} is a file; choose another --out")
        parent = self.path if os.path.isdir(self.path) else os.path.dirname(os.path.abspath(self.path))
        while not os.path.exists(parent):
            parent = os.path.dirname(parent)
        if not os.access(parent, os.W_OK | os.X_OK):
            raise RunDirError(f"run directory {self.path} cannot be created or written ({parent} is not writable)")

    def create(self) -> None:
        try:
            os.makedirs(self.path, exist_ok=True)
        except OSError as err:
            raise RunDirError(f"run directory {self.path} cannot be created: {err.strerror}") from None

    def lock(self) -> None:
        """Hold an exclusive lock for this process's lifetime; a second trainer is refused."""
        import fcntl

        self.create()
        f = open(self.file(LOCK), "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            owner = f.read().strip() or "?"
            f.close()
            raise RunDirError(f"run directory {self.path} is in use by another process (pid {owner}); "
                              "wait for it or use another --out") from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        self._lock_file = f

    def unlock(self) -> None:
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    # ------------------------------------------------------------------ config
    def write_config(self, cfg: TrainConfig) -> None:
        self._write_atomic(self.file(CONFIG), json.dumps(cfg.to_dict(), indent=1) + "\n")

    def read_config(self) -> TrainConfig:
        raw = read_config_json(self.path)
        try:
            return TrainConfig.from_dict(raw)
        except (ConfigError, TypeError) as err:
            raise RunDirError(f"{self.file(CONFIG)}: {err}") from None

    def check_config(self, cfg: TrainConfig) -> None:
        """`cfg` must be the config this run was started with."""
        diff = differences(self.read_config(), cfg)
        if diff:
            raise ConfigError(f"the config differs from {self.file(CONFIG)}: " + "; ".join(diff))

    # ------------------------------------------------------------------ metric rows
    def append_rows(self, rows: Iterable[dict]) -> None:
        text = "".join(json.dumps(row, allow_nan=False) + "\n" for row in rows)
        if text:
            with open(self.file(METRICS), "a") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())

    def read_rows(self, kind: str | None = None) -> list[dict]:
        return read_rows(self.path, kind)

    def drop_rows_after(self, iteration: int) -> int:
        """Move rows logged after `iteration` to metrics.dropped.jsonl; returns how many moved."""
        path = self.file(METRICS)
        if not os.path.isfile(path):
            return 0
        with open(path) as f:
            lines = [line for line in f if line.strip()]
        keep, drop = [], []
        for line in lines:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line cut short by a kill mid-write
                drop.append(line if line.endswith("\n") else line + "\n")
                continue
            (drop if row.get("logged_at", row.get("iteration", 0)) > iteration else keep).append(line)
        if drop:
            with open(self.file(DROPPED), "a") as f:
                f.writelines(drop)
            self._write_atomic(path, "".join(keep))
        return len(drop)

    # ------------------------------------------------------------------ checkpoints
    def checkpoints(self) -> list[tuple[int, str]]:
        """(iteration, path) of every complete checkpoint, oldest first."""
        if not os.path.isdir(self.checkpoint_dir):
            return []
        out = []
        for name in os.listdir(self.checkpoint_dir):
            full = os.path.join(self.checkpoint_dir, name)
            if name.startswith(_PREFIX) and name[len(_PREFIX):].isdigit() and os.path.isdir(full):
                out.append((int(name[len(_PREFIX):]), full))
        return sorted(out)

    def save(self, tree: Any, iteration: int, meta: dict, keep: int) -> str:
        """Write `tree` (by name) as the checkpoint of `iteration`, atomically; keep the newest `keep`."""
        import orbax.checkpoint as ocp

        arrays, empty = named(tree)
        os.makedirs(self.checkpoint_dir, exist_ok=True)
        final = os.path.join(self.checkpoint_dir, f"{_PREFIX}{iteration:09d}")
        tmp = final + ".tmp"
        if os.path.exists(tmp):
            shutil.rmtree(tmp)
        with ocp.StandardCheckpointer() as ckpt:
            ckpt.save(tmp, arrays)
        with open(os.path.join(tmp, "meta.json"), "w") as f:
            json.dump({**meta, "iteration": iteration, "empty_leaves": empty, "saved_at": time.time()}, f, indent=1)
        old = None
        if os.path.exists(final):  # the same iteration again (a stop, then the end): the newer state wins
            old = f"{final}.old"
            os.replace(final, old)
        os.replace(tmp, final)  # a checkpoint exists whole or not at all
        if old:
            shutil.rmtree(old, ignore_errors=True)
        for _, old in self.checkpoints()[:-keep]:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def restore(self, template: Any, cfg: TrainConfig, warn=print, part: str | None = None,
                iteration: int | None = None, quarantine: bool = True) -> tuple[Any, int]:
        """The newest readable checkpoint that matches `template` and `cfg`, and its iteration.

        A checkpoint that cannot be read (a data file truncated, missing or garbage; a bad
        `meta.json`) is skipped for the one before it, with a warning naming both; with
        `quarantine` it is renamed `*.unreadable` (kept). A checkpoint that reads but does not
        match (missing, extra or reshaped leaves; another config) is an error, not skipped.
        `part` restores one field of the carry alone (`template` is that field; e.g. "agents":
        the replay buffers are not read). `iteration` takes that checkpoint only.
        """
        found = self.checkpoints()
        if not found:
            raise CheckpointError(f"no checkpoint in {self.checkpoint_dir}; nothing to resume")
        if iteration is not None:
            found = [(i, p) for i, p in found if i == iteration]
            if not found:
                raise CheckpointError(f"no checkpoint of iteration {iteration} in {self.checkpoint_dir}")
        wrapped = template if part is None else {part: template}
        for position in range(len(found) - 1, -1, -1):
            it, path = found[position]
            try:
                meta = self._read_meta(path)
                metadata = self._read_metadata(path)
                if part is not None:  # only the names under `part`, arrays and zero-size leaves alike
                    metadata = {k: v for k, v in metadata.items() if k.split("/")[0] == part}
                    meta = {**meta, "empty_leaves": {k: v for k, v in meta.get("empty_leaves", {}).items()
                                                     if k.split("/")[0] == part}}
                self._check_matches(path, meta, metadata, wrapped, cfg)
                restored = self._read_arrays(path, wrapped, partial=part is not None)
            except UnreadableCheckpoint as err:
                previous = found[position - 1][1] if position else None
                moved = f"{path}.unreadable"
                if quarantine:
                    os.replace(path, moved)
                kept = f" (moved to {moved})" if quarantine else ""
                if previous is None:
                    raise CheckpointError(f"{err}; no intact checkpoint to fall back to{kept}") from None
                warn(f"warning: {err}; using {previous} instead{kept}")
                continue
            return (restored if part is None else restored[part]), it
        raise AssertionError("unreachable")

    def _read_meta(self, path: str) -> dict:
        file = os.path.join(path, "meta.json")
        try:
            with open(file) as f:
                return json.load(f)
        except (OSError, json.JSONDecodeError) as err:
            raise UnreadableCheckpoint(f"checkpoint {path} is unreadable ({file}: {_one_line(err)})") from None

    def _read_metadata(self, path: str) -> dict:
        import orbax.checkpoint as ocp

        try:
            with _quiet_orbax(), ocp.StandardCheckpointer() as ckpt:
                tree = ckpt.metadata(path).item_metadata.tree
            return _flat(dict(tree))
        except Exception as err:  # orbax raises many kinds; the user needs one line
            raise UnreadableCheckpoint(f"checkpoint {path} is unreadable ({_one_line(err)})") from None

    def _check_matches(self, path: str, meta: dict, metadata: dict, template: Any, cfg: TrainConfig) -> None:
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

    def _read_arrays(self, path: str, template: Any, partial: bool = False) -> Any:
        import jax
        import orbax.checkpoint as ocp

        arrays, _ = named(template)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, arrays)
        try:
            with _quiet_orbax(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # orbax warns that a partial restore is partial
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
            raise UnreadableCheckpoint(f"checkpoint {path} is unreadable ({_one_line(err)})") from None
        restored = _flat(restored)
        leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
        values = []
        for key_path, leaf in leaves:
            values.append(np.zeros(np.shape(leaf), leaf.dtype) if _size(leaf) == 0
                          else restored[_leaf_name(key_path)])
        return jax.tree_util.tree_unflatten(treedef, values)

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _write_atomic(path: str, text: str) -> None:
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)


def read_rows(run_dir: str, kind: str | None = None) -> list[dict]:
    """The metric rows of a run directory (of one `kind`, 'train' or 'eval', if given)."""
    path = os.path.join(run_dir, METRICS)
    if not os.path.isfile(path):
        return []
    rows = []
    with open(path) as f:
        for line in f:
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a line cut short by a kill mid-write (dropped on resume)
    return [r for r in rows if kind is None or r.get("kind") == kind]


def eval_curve(run_dir: str) -> tuple[np.ndarray, np.ndarray]:
    """(frames (T,), eval returns (T, seeds)) of a run directory, ordered by frames."""
    rows = sorted(read_rows(run_dir, "eval"), key=lambda r: r["frames"])
    if not rows:
        return np.zeros(0), np.zeros((0, 0))
    returns = np.array([[np.nan if v is None else v for v in r["eval_return"]] for r in rows], float)
    return np.array([r["frames"] for r in rows]), returns


def read_config_json(run_dir: str) -> dict:
    """config.json of a run directory as a plain dict (tools that only read runs)."""
    path = os.path.join(run_dir, CONFIG)
    if not os.path.isfile(path):
        raise RunDirError(f"{run_dir} has no {CONFIG}; is it a run directory?")
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as err:
        raise RunDirError(f"{path} is not valid JSON (line {err.lineno}): {err.msg}") from None
