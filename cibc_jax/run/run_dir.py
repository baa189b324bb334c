"""The run directory: the one owner of its layout (config, metric rows, checkpoints, artefacts, lock).

    RUN/config.json            the TrainConfig, written once before the first chunk
    RUN/metrics.jsonl          one JSON row per line: {"kind": "train" | "eval", "iteration", "frames", ...}
    RUN/metrics.dropped.jsonl  rows taken out of metrics.jsonl on a resume (logged after the checkpoint it resumed)
    RUN/checkpoints/iter_NNNNNNNNN/   orbax arrays of the carry, by name, and meta.json
    RUN/curve.png, eval.gif, transfer.png
    RUN/.lock                  held (flock) by the process that trains in RUN
    RUN.overwritten/           the run that `--overwrite` replaces, until the new run's first checkpoint

Nothing here is deleted or overwritten silently: rows dropped on a resume move to
metrics.dropped.jsonl (`rows`), an unreadable checkpoint is renamed `*.unreadable` and kept,
and only the newest `keep` checkpoints are pruned to (each holds the replay buffers;
`checkpoints`). `--overwrite` replaces only a run of this project (a config.json that reads as a
TrainConfig): the old run is renamed aside in one rename, and removed once the new run has a
whole checkpoint; a kill before that leaves the old run, which the next start puts back
(`recover`). This module holds the directory, its lock, its config and that replacement.
"""
from __future__ import annotations

import json
import os
from typing import Any, Iterable

from cibc_jax.run import checkpoint_files
from cibc_jax.run import checkpoints as ck
from cibc_jax.run import diskfull, replacing
from cibc_jax.run.dir_lock import LOCK, LockError, take_lock
from cibc_jax.run import rows as metric_rows
from cibc_jax.run.checkpoints import CheckpointError, UnreadableCheckpoint, named  # noqa: F401 (re-exported)
from cibc_jax.config import ConfigError, TrainConfig, differences
from cibc_jax.run.rows import DROPPED, EVAL_RETURN, METRICS, SHIFTED_RETURN, eval_curve, eval_keys, read_rows  # noqa: F401 (re-exported)

CONFIG, CHECKPOINTS = "config.json", "checkpoints"
CURVE, VIDEO, TRANSFER = "curve.png", "eval.gif", "transfer.png"
ASIDE = replacing.ASIDE   # RUN + this: the run an --overwrite replaces, until the new one's first checkpoint


class RunDirError(RuntimeError):
    """The run directory cannot be used as asked (the message says why and what to do)."""


class RunDir:
    """A run directory at `path` (see the module docstring)."""

    writes = True   # a process of a run that writes here (`follower.FollowerView`: one that only reads)

    def __init__(self, path: str):
        self.path = path
        self._lock_file = None
        self._aside_lock = None   # the replaced run's lock, held while it waits aside
        self._made = {"dirs": [], "lock": False}   # what `lock` made (a refused start takes it away: `give_up`)
        self._identity = None     # (device, inode) of the directory this process locked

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
        """Hold an exclusive lock for this process's lifetime (`dir_lock`); a second trainer is
        refused. Makes the directory (and its parents) where missing: `give_up` takes them away."""
        made, p = [], os.path.abspath(self.path)
        while not os.path.lexists(p):
            made.append(p)
            p = os.path.dirname(p)
        self.create()
        self._made = {"dirs": made, "lock": not os.path.lexists(self.file(LOCK))}
        try:
            self._lock_file = take_lock(self.file(LOCK), self.path)
        except LockError as err:
            self._made = {"dirs": [], "lock": False}
            raise RunDirError(str(err)) from None
        self._identity = _identity(self.path)

    def unlock(self) -> None:
        for name in ("_lock_file", "_aside_lock"):
            f = getattr(self, name)
            if f is not None:
                f.close()
                setattr(self, name, None)

    def give_up(self) -> None:
        """A start refused under its lock: what this start made goes again (the lock file, the
        folders), removed while still held; nothing else is touched."""
        if self._lock_file is not None and (self._made["lock"] or self._made["dirs"]):
            try:
                os.remove(self.file(LOCK))
            except OSError:
                pass
            for folder in self._made["dirs"]:   # deepest first; a folder something else came into stays
                try:
                    os.rmdir(folder)
                except OSError:
                    break
        self._made = {"dirs": [], "lock": False}
        self.unlock()

    def check_still_there(self, what: str) -> None:
        """The directory is the one this process locked (not deleted, moved, or replaced by the empty
        mount point an unmount leaves); else a WriteError line."""
        if self._identity is not None and _identity(self.path) != self._identity:
            raise diskfull.WriteError(diskfull.gone_message(what, self.path), what=what, directory=self.path,
                                      full=False, gone=True)

    # ------------------------------------------------------------------ what the directory holds
    def is_ours(self) -> bool:
        """The directory holds a run of this project: a config.json that reads as a TrainConfig and
        names at least its task, agent, frames and seeds."""
        try:
            raw = read_config_json(self.path)
            self.read_config()
        except Exception:   # anything a damaged or foreign config.json raises: not ours
            return False
        return isinstance(raw, dict) and {"task", "agent", "frames", "seeds"} <= set(raw)

    def foreign(self) -> list[str]:
        """The entries of an existing directory that holds no run of ours, nor a new run's folder
        (empty where it does, or holds nothing but a lock file)."""
        if not os.path.isdir(self.path) or self.is_ours() or os.path.isfile(self.file(replacing.NEW_MARK)):
            return []
        return sorted(e for e in os.listdir(self.path) if e != LOCK)

    def check_not_foreign(self, overwrite: bool) -> None:
        """Refuse a folder that holds files but no run of this project (a typo: `--out runs`, `--out .`),
        before anything in it is touched; for --overwrite, also a replacement that could not be made
        whole (`replacing.check_replaceable`)."""
        entries = self.foreign()
        if entries:
            shown = ", ".join(entries[:3]) + (f" and {len(entries) - 3} more" if len(entries) > 3 else "")
            verb = "--overwrite would remove them" if overwrite else "a run would be written among them"
            raise RunDirError(f"{self.path} holds files that are not a cibc_jax run (no {CONFIG} of this project: "
                              f"{shown}); {verb}; choose another --out")
        if overwrite and self.is_ours():
            try:
                replacing.check_replaceable(self.path)
            except replacing.ReplaceError as err:
                raise RunDirError(str(err)) from None

    # ------------------------------------------------------------------ --overwrite (`replacing`)
    @property
    def aside(self) -> str:
        return replacing.aside_of(self.path)

    def _whole_checkpoint(self) -> str | None:
        """A checkpoint folder of this run that verifies (a published one, or a finished save that the
        recovery of interrupted saves would publish), else None."""
        directory = self.checkpoint_dir
        if not os.path.isdir(directory):
            return None
        prefix = checkpoint_files.PREFIX
        for name in sorted(os.listdir(directory), reverse=True):
            if name.startswith(prefix) and name[len(prefix):].removesuffix(".tmp").removesuffix(".old").isdigit():
                if checkpoint_files.verifies(os.path.join(directory, name)):
                    return os.path.join(directory, name)
        return None

    def has_whole_checkpoint(self) -> bool:
        return self._whole_checkpoint() is not None

    def replacement_pending(self) -> bool:
        return replacing.genuine_aside(self.path)

    def holds_aside(self) -> bool:
        """This process set the old run aside and still holds it (the new run has no checkpoint yet)."""
        return self._aside_lock is not None

    def _replacing(self, step, *args):
        try:
            return step(self.path, *args)
        except (replacing.ReplaceError, LockError) as err:
            raise RunDirError(str(err)) from None
        except OSError as err:
            raise RunDirError(f"--overwrite of {self.path}: {err.strerror or err}; the run set aside, if any, is "
                              f"kept in {self.aside}") from None

    def set_aside(self) -> None:
        """The old run (locked by this process) aside in one rename and a fresh directory, locked, in its
        place; the old run goes for good at the new run's first whole checkpoint (`save`)."""
        new_lock = self._replacing(replacing.set_aside, self._lock_file)
        self._aside_lock, self._lock_file = self._lock_file, new_lock
        self._made = {"dirs": [], "lock": False}
        self._identity = _identity(self.path)

    def put_back(self) -> None:
        """The replacement ended before the new run's first checkpoint: the new directory goes and the
        old run comes back, whole, under its lock. Never where the new run has a whole checkpoint."""
        if self._whole_checkpoint() is not None:
            raise RunDirError(f"{self.path} has a whole checkpoint of its new run: it stands, and is not put back")
        held = self._replacing(replacing.put_back, self._lock_file, self._aside_lock)
        self._lock_file, self._aside_lock = held, None
        self._made = {"dirs": [], "lock": False}
        self._identity = _identity(self.path)

    def drop_aside(self, synced: str | None = None) -> None:
        """The new run has a whole checkpoint: the run it replaced goes (its lock with it). From the
        first step on the new run stands: an error or a stop part-way never puts the old one back."""
        lock, self._aside_lock = self._aside_lock, None
        self._replacing(replacing.drop_aside, lock, synced)

    def recover(self) -> list[str]:
        """Under the lock, before anything reads the run: an interrupted --overwrite resolved to the
        old run or the new one (the new one once it has a whole checkpoint), what it left beside the
        run, then what interrupted saves left (`recover_interrupted_checkpoints`). One line each."""
        lines = []
        if self.replacement_pending():
            whole = self._whole_checkpoint()
            if whole:
                self.drop_aside(synced=whole)
                lines.append(f"an --overwrite of {self.path} was interrupted after the new run's first checkpoint: "
                             f"removed the run it replaced ({os.path.basename(self.aside)})")
            else:
                self.put_back()
                lines.append(f"an --overwrite of {self.path} was interrupted before the new run's first checkpoint: "
                             f"the run it was to replace is back in {self.path}")
        replacing.stale_marks(self.path)
        removed = replacing.leftovers(self.path)
        if removed:
            lines.append(f"removed what interrupted --overwrite steps left beside {self.path}: {', '.join(removed)}")
        saves = self.recover_interrupted_checkpoints()
        if saves:
            lines.append("checkpoint saves that did not end (a kill or a full disk): " + "; ".join(saves))
        return lines

    def recover_when_idle(self) -> list[str]:
        """`recover` for a reader (evaluate, the probe): where no process trains here and the directory
        can be written; nothing where one does (it recovered when it started) or where it cannot."""
        if not (self.is_ours() or self.replacement_pending()):
            return []
        try:
            self.lock()
        except (RunDirError, OSError):
            return []
        try:
            return self.recover()
        except (RunDirError, OSError):
            return []
        finally:
            self.give_up() if self._made["lock"] else self.unlock()

    def config_after_recovery(self) -> TrainConfig:
        """The config this directory's run will have once `recover` has run (read, nothing changed)."""
        if self.replacement_pending() and self._whole_checkpoint() is None:
            return RunDir(self.aside).read_config()
        return self.read_config()

    # ------------------------------------------------------------------ config
    def write_config(self, cfg: TrainConfig) -> None:
        self.check_still_there(CONFIG)
        with diskfull.writing(CONFIG, self.path):
            self._write_atomic(self.file(CONFIG), json.dumps(cfg.to_dict(), indent=1) + "\n")

    def read_config(self) -> TrainConfig:
        raw = read_config_json(self.path)
        try:
            return TrainConfig.from_dict(raw)
        except (ConfigError, TypeError, ValueError, AttributeError) as err:
            raise RunDirError(f"{self.file(CONFIG)}: {err}") from None

    def check_config(self, cfg: TrainConfig) -> None:
        """`cfg` must be the config this run was started with."""
        diff = differences(self.read_config(), cfg)
        if diff:
            raise ConfigError(f"the config differs from {self.file(CONFIG)}: " + "; ".join(diff))

    # ------------------------------------------------------------------ metric rows (`rows`)
    def append_rows(self, rows: Iterable[dict]) -> None:
        self.check_still_there(f"the metric rows ({METRICS})")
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
        """Write `tree` as the checkpoint of `iteration`, atomically and durably; keep the newest `keep`.
        The first whole checkpoint of a run that replaces another (--overwrite) removes the old one."""
        self.check_still_there("a checkpoint")
        path = ck.save(self.checkpoint_dir, tree, iteration, meta, keep, root=self.path)
        if self.holds_aside():
            self.drop_aside()
        return path

    def final_checkpoint(self, iteration: int) -> str | None:
        """The checkpoint of `iteration` where it exists and verifies (sizes and CRC-32), else None."""
        for it, path in self.checkpoints():
            if it == iteration and checkpoint_files.verifies(path):
                return path
        return None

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


def _identity(path: str):
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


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
    except UnicodeDecodeError:
        raise RunDirError(f"{path} is not text (not a config.json of this project)") from None
