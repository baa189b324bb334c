"""The run directory: the one owner of its layout (config, metric rows, checkpoints, artefacts, lock).

    RUN/config.json            the TrainConfig, written once before the first chunk
    RUN/metrics.jsonl          one JSON row per line: {"kind": "train" | "eval", "iteration", "frames", ...}
    RUN/metrics.dropped.jsonl  rows taken out of metrics.jsonl on a resume (logged after the checkpoint it resumed)
    RUN/checkpoints/iter_NNNNNNNNN/   orbax arrays of the carry, by name, and meta.json
    RUN/curve.png, eval.gif, transfer.png
    RUN/.lock                  held (flock) by the process that trains in RUN

Nothing here is deleted or overwritten silently: rows dropped on a resume move to
metrics.dropped.jsonl (`rows`), an unreadable checkpoint is renamed `*.unreadable` and kept,
and only the newest `keep` checkpoints are pruned to (each holds the replay buffers;
`checkpoints`). This module holds the directory, its lock and its config.
"""
from __future__ import annotations

import json
import os
from typing import Any, Iterable

from cibc_jax import checkpoints as ck
from cibc_jax import diskfull
from cibc_jax import rows as metric_rows
from cibc_jax.checkpoints import CheckpointError, UnreadableCheckpoint, named  # noqa: F401 (re-exported)
from cibc_jax.config import ConfigError, TrainConfig, differences
from cibc_jax.rows import DROPPED, EVAL_RETURN, METRICS, SHIFTED_RETURN, eval_curve, eval_keys, read_rows  # noqa: F401 (re-exported)

CONFIG, CHECKPOINTS, LOCK = "config.json", "checkpoints", ".lock"
CURVE, VIDEO, TRANSFER = "curve.png", "eval.gif", "transfer.png"


class RunDirError(RuntimeError):
    """The run directory cannot be used as asked (the message says why and what to do)."""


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
        with diskfull.writing(CONFIG, self.path):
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

    # ------------------------------------------------------------------ metric rows (`rows`)
    def append_rows(self, rows: Iterable[dict]) -> None:
        with diskfull.writing(f"the metric rows ({METRICS})", self.path):
            metric_rows.append(self.path, rows)

    def read_rows(self, kind: str | None = None) -> list[dict]:
        return read_rows(self.path, kind)

    def drop_rows_after(self, iteration: int) -> int:
        """Move rows logged after `iteration` to metrics.dropped.jsonl; returns how many moved."""
        with diskfull.writing(f"the metric rows ({METRICS}, {DROPPED})", self.path):
            return metric_rows.drop_after(self.path, iteration)

    # ------------------------------------------------------------------ checkpoints (`checkpoints`)
    def checkpoints(self) -> list[tuple[int, str]]:
        """(iteration, path) of every complete checkpoint, oldest first."""
        return ck.listing(self.checkpoint_dir)

    def recover_interrupted_checkpoints(self) -> list[str]:
        """Resolve the folders of saves that did not end (a kill, a full disk) to each iteration's
        newest whole copy (`checkpoints.recover_interrupted`); one line per iteration touched."""
        return ck.recover_interrupted(self.checkpoint_dir)

    def save(self, tree: Any, iteration: int, meta: dict, keep: int) -> str:
        """Write `tree` as the checkpoint of `iteration`, atomically; keep the newest `keep`."""
        return ck.save(self.checkpoint_dir, tree, iteration, meta, keep)

    def restore(self, template: Any, cfg: TrainConfig, warn=print, part: str | None = None,
                iteration: int | None = None, quarantine: bool = True) -> tuple[Any, int]:
        """(tree, iteration) of the newest readable checkpoint that matches (`checkpoints.restore`)."""
        tree, it, _ = ck.restore(self.checkpoint_dir, template, cfg, warn, part, iteration, quarantine)
        return tree, it

    def restore_extending(self, template: Any, cfg: TrainConfig, older, warn=print):
        """(tree, iteration, config read with): as `restore`, accepting checkpoints of the shorter
        run `cfg` extends (`older(config dict) -> (template, config) | None`)."""
        return ck.restore(self.checkpoint_dir, template, cfg, warn, older=older)

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _write_atomic(path: str, text: str) -> None:
        metric_rows.write_atomic(path, text)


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
