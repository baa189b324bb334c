"""The file-system life of a run directory, killed (SIGKILL) at one step: the helper of
tests/run/test_crash_windows.py. Its functions run in processes forked from a forkserver that has
imported orbax and jax once (`children()`), so each case costs a fork and its writes, not an import.

Every step that changes the directory goes through `cibc_jax.run.durable` (renames, new folders,
removals, atomic writes), the metric rows' synced appends, or orbax's write of a checkpoint's
arrays and our meta.json after it. `Steps` numbers those calls in order; a case names the call to
kill at and how:
  before   the call does not happen
  midway   a removal has taken one file, a meta.json is half written, orbax's arrays are written
           but nothing after them
The runs' trees are the tiny run's carry by checkpoint name (`np.savez` of `checkpoints.named`).
"""
from __future__ import annotations

import json
import multiprocessing
import os
import signal
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def children():
    """A multiprocessing context whose processes fork from a server with orbax and jax imported."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["crash_run", "cibc_jax.run.run_dir", "cibc_jax.run.checkpoints", "orbax.checkpoint", "jax"])
    return ctx


def run_child(ctx, fn, *args) -> int:
    """Run `fn(*args)` in a forked child; its exit code (-9: killed at its step)."""
    if HERE not in sys.path:
        sys.path.insert(0, HERE)
    proc = ctx.Process(target=fn, args=args)
    proc.start()
    proc.join(300)
    if proc.is_alive():
        proc.kill()
        raise TimeoutError(f"{fn.__name__}{args} did not end in 300 s")
    return proc.exitcode


def load_tree(path: str, shift: float) -> dict:
    """The nested dict of a saved tree (names 'a/b/c'), its float arrays shifted by `shift`."""
    flat = np.load(path)
    tree = {}
    for name in flat.files:
        value = flat[name]
        if value.dtype.kind == "f" and value.size:
            value = value + np.asarray(shift, value.dtype)
        node = tree
        parts = name.split("/")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return tree


class Steps:
    """Numbers each directory-changing call; kills the process at call `kill` ('before' or 'midway').
    With `trace`, writes the calls' names there instead (a run that is not killed)."""

    def __init__(self, kill: int | None = None, mode: str = "before", trace: str | None = None):
        self.kill, self.mode, self.trace, self.names = kill, mode, trace, []

    def install(self) -> None:
        from cibc_jax.run import checkpoint_files, durable, rows
        real = {name: getattr(durable, name) for name in ("replace", "make_dir", "remove_tree", "remove_file",
                                                          "write_atomic")}
        real_append, real_sums, real_dump = rows._append_synced, checkpoint_files.file_sums, json.dump

        def wrap(name):
            def call(path, *args, **kwargs):
                self.step(f"{name} {os.path.basename(str(path).rstrip(os.sep))}", path)
                return real[name](path, *args, **kwargs)
            return call
        for name in real:
            setattr(durable, name, wrap(name))

        def append(path, text):
            self.step(f"append {os.path.basename(path)}", path)
            return real_append(path, text)
        rows._append_synced = append

        def sums(path):   # orbax has written the checkpoint's arrays (and its own metadata)
            self.step(f"arrays written {os.path.basename(path)}", path, midway_only=True)
            return real_sums(path)
        checkpoint_files.file_sums = sums

        def dump(obj, f, **kwargs):
            if getattr(f, "name", "").endswith(checkpoint_files.META):
                self.step(f"meta.json of {os.path.basename(os.path.dirname(f.name))}", f)
            return real_dump(obj, f, **kwargs)
        json.dump = dump

    def step(self, name: str, target, midway_only: bool = False) -> None:
        index = len(self.names)
        self.names.append(name)
        if self.trace:
            with open(self.trace, "w") as f:
                json.dump(self.names, f)
            return
        if index != self.kill:
            return
        if self.mode == "midway" or midway_only:
            if name.startswith("remove_tree") and os.path.isdir(str(target)):
                files = sorted(os.path.join(h, n) for h, _, fs in os.walk(str(target)) for n in fs)
                if files:
                    os.remove(files[0])   # part of it gone
            elif name.startswith("meta.json"):
                target.write("{\"iteration\": ")   # half a meta.json, synced
                target.flush()
                os.fsync(target.fileno())
        sys.stdout.flush()
        os.kill(os.getpid(), signal.SIGKILL)


def _steps(kill, mode, trace) -> Steps:
    steps = Steps(kill, mode, trace)
    steps.install()
    return steps


def save(run_path: str, tree_npz: str, shift: float, iteration: int, config: dict, keep: int,
         kill=None, mode="before", trace=None) -> None:
    """A checkpoint save of the run's tree (shifted by `shift`) as `iteration`."""
    from cibc_jax.run import run_dir as rd
    _steps(kill, mode, trace)
    rd.RunDir(run_path).save(load_tree(tree_npz, shift), iteration, {"config": config, "shift": shift}, keep)


def recover(run_path: str, kill=None, mode="before", trace=None) -> None:
    """The start of any later run in the directory: the lock, then recovery (driver._train_under_lock)."""
    from cibc_jax.run import run_dir as rd
    _steps(kill, mode, trace)
    run = rd.RunDir(run_path)
    run.lock()
    run.recover()
    run.unlock()


def overwrite(run_path: str, tree_npz: str, shift: float, config: dict, rows: list, iteration: int, keep: int,
              kill=None, mode="before", trace=None) -> None:
    """`train --out RUN --overwrite` as runner.train does it to the directory, up to the new run's
    first checkpoint: the lock and recovery, the old run set aside, the new config, the new rows,
    the first checkpoint (which removes the old run)."""
    from cibc_jax.run import run_dir as rd
    from cibc_jax.config import TrainConfig
    _steps(kill, mode, trace)
    run = rd.RunDir(run_path)
    run.lock()
    run.recover()
    run.set_aside()
    run.write_config(TrainConfig.from_dict(config))
    run.drop_rows_after(-1)
    run.append_rows(rows)
    run.save(load_tree(tree_npz, shift), iteration, {"config": config, "shift": shift}, keep)
    run.unlock()
