"""Several processes, one run (JAX's distributed runtime): starting it, who writes, what all agree on,
and a dead process's bounded stop.

Every process runs the same `train(cfg, out)`. The compiled chunk is one program over every process's
devices (seeds split along the 'seed' mesh, `program.seeds`), so each process steps only its own
seeds and nothing crosses devices inside a chunk. The host side is the same code in each, under
three rules:

- **process 0 alone touches the run directory** (the lock, recovery, the config, rows, TensorBoard,
  the curve, the artefacts and the checkpoints); the others wait until it has prepared the directory
  (`Gate`), then read it and write nothing (`follower.FollowerView`);
- **what a process decides from its own clock or signals is agreed** (`agree`): a chunk's length is
  process 0's, and a stop asked of any process stops them all after the same chunk;
- **reads of the carry gather every seed to every process** (`program.seeds.to_host`), so every
  process takes the same branches; a checkpoint is the gathered carry, written by process 0 with the
  single-process protocol (atomic, durable), its outcome shared (`writer_first`).

A process that dies: each collective of the others (the agreement after every chunk, the gathers)
fails at once on the closed connection, and they stop with one `error:` line (`PeerLost`, exit 1)
without the runtime's own teardown, which would abort with a stack trace. A process that hangs
instead is declared dead by the coordination service after `HEARTBEAT_SECONDS`.
"""
from __future__ import annotations

import contextlib
import os
from typing import Any, Callable

import numpy as np

from cibc_jax.config import ConfigError

HEARTBEAT_SECONDS = 100   # JAX's default: a process silent this long is dead to the others
SHUTDOWN_SECONDS = 60     # how long a process that ends waits for the others at the runtime's shutdown
MESSAGE_BYTES = 1024      # the longest error line shared from process 0


class PeerLost(RuntimeError):
    """Another process of the run is gone (its collectives fail); this one stops."""


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               auto: bool = False) -> None:
    """Join a run of several processes: `coordinator` HOST:PORT (process 0 serves there), the number of
    processes and this one's index; or `auto` (--distributed), JAX's own detection (SLURM, Open MPI). Before any JAX
    backend starts. ConfigError (one line) for flags that do not go together or a runtime that does not start."""
    given = [coordinator is not None, num_processes is not None, process_id is not None]
    if auto and any(given):
        raise ConfigError("--distributed takes the processes from the cluster; drop --coordinator, "
                          "--num-processes and --process-id")
    if not auto and not any(given):
        return
    if not auto and not all(given):
        raise ConfigError("several processes need all of --coordinator HOST:PORT, --num-processes N and --process-id I")
    if not auto:
        if ":" not in coordinator or not coordinator.rsplit(":", 1)[1].isdigit():
            raise ConfigError(f"--coordinator must be HOST:PORT, got {coordinator!r}")
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise ConfigError(f"--process-id must be in 0..{num_processes - 1} for --num-processes {num_processes}, "
                              f"got {process_id}")
    import jax
    if _backend_started():
        raise ConfigError("a JAX backend started before the distributed runtime; initialize it first")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")   # CPU devices gather over TCP (GPUs: NCCL)
    try:
        if auto:
            jax.distributed.initialize(heartbeat_timeout_seconds=HEARTBEAT_SECONDS,
                                       shutdown_timeout_seconds=SHUTDOWN_SECONDS)
        else:
            jax.distributed.initialize(coordinator, num_processes, process_id,
                                       heartbeat_timeout_seconds=HEARTBEAT_SECONDS,
                                       shutdown_timeout_seconds=SHUTDOWN_SECONDS)
    except (RuntimeError, ValueError) as err:
        raise ConfigError(f"the distributed runtime did not start ({_first_line(err)[:300]})") from None


def _first_line(err: BaseException) -> str:
    """An error's first line, or its type's name where it says nothing."""
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
        return bool(getattr(xla_bridge, "_backends", {}))
    except ImportError:
        return False


def count() -> int:
    import jax
    return jax.process_count()


def index() -> int:
    import jax
    return jax.process_index()


def several() -> bool:
    return count() > 1


def is_writer() -> bool:
    """Whether this process writes the run directory (process 0; the only one of a one-process run)."""
    return index() == 0


def _collective(fn: Callable[[], Any]) -> Any:
    """A collective, a failure of which means a peer is gone."""
    try:
        return fn()
    except Exception as err:   # gloo/coordination errors come as ValueError/RuntimeError/XlaRuntimeError
        raise PeerLost(f"another process of this run stopped answering ({_first_line(err)[:200]})") from None


def agree(length: int, stop: bool) -> tuple[int, bool]:
    """(process 0's chunk length, whether any process was asked to stop): the same in every process."""
    if not several():
        return length, stop
    from jax.experimental import multihost_utils
    mine = np.asarray([length, int(bool(stop))], np.int64)
    every = np.asarray(_collective(lambda: multihost_utils.process_allgather(mine)))
    return int(every[0, 0]), bool(every[:, 1].any())


class Elsewhere(RuntimeError):
    """What process 0 raised, raised in the others: its one line, and the exit code its CLI gives."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


def exit_code_of(err: BaseException) -> int:
    """The CLI's exit code for an error of process 0: 2 for bad input or a place that cannot be
    written (the config, the run directory, a checkpoint, a full disk), 1 for anything else."""
    from cibc_jax.run import checkpoints, diskfull, run_dir
    return 2 if isinstance(err, (ConfigError, run_dir.RunDirError, checkpoints.CheckpointError,
                                 diskfull.WriteError)) else 1


WAIT_MS = 24 * 3600 * 1000   # how long a process waits for process 0 (a build, a restore, a save): a day


def _client():
    from jax._src import distributed
    return distributed.global_state.client


_gates = [0]   # every process makes its gates in the same order: the n-th gate has the same key in each


def _next_key() -> str:
    _gates[0] += 1
    return f"cibc_jax/gate/{_gates[0]}"


def _publish(key: str, code: int, message: str) -> None:
    """Process 0 says how a stretch went (0: well; else the CLI's exit code and its line), through the
    coordination service's key-value store: no device collective, so no collective timeout however
    long the others waited (gloo's context, made by the first collective, waits 30 s at most)."""
    _collective(lambda: _client().key_value_set(key, f"{int(code)}\n{message[:MESSAGE_BYTES]}"))


def _hear(key: str) -> tuple[int, str]:
    value = _collective(lambda: _client().blocking_key_value_get(key, WAIT_MS))
    code, _, message = str(value).partition("\n")
    return int(code), message


def config_token(cfg) -> str:
    """A short digest of a run's config: the gate's note, which every process must match."""
    import hashlib
    import json
    return hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True, default=str).encode()).hexdigest()[:16]


def meet(name: str) -> None:
    """Every process waits here for all the others (the coordination service's barrier, no device
    collective): before the first collective after stretches whose length differs between processes
    (process 0 prepares the directory first, each compiles for itself), so that gloo's context, which
    the first collective makes, finds every process there. One process: nothing."""
    if several():
        _collective(lambda: _client().wait_at_barrier(f"cibc_jax/{name}", WAIT_MS))


class Gate:
    """Process 0 goes through a stretch of the run first (preparing the run directory); the others wait
    at `wait` until it `open`s the gate, or `fail`s with an error, which they then raise (`Elsewhere`).
    One process, or a gate already passed: every call does nothing."""

    def __init__(self, note: str = ""):
        self.passed = not several()
        self.key = None if self.passed else _next_key()
        self.note = note   # what process 0 says when the gate opens; the others must have the same

    def wait(self) -> None:
        if self.passed or is_writer():
            return
        self.passed = True
        code, message = _hear(self.key)
        if code:
            raise Elsewhere(message, code)
        if message != self.note:
            raise ConfigError(f"process {index()} was given another config than process 0 (every process of "
                              f"a run takes the same flags)")

    def open(self) -> None:
        if not self.passed and is_writer():
            self.passed = True
            _publish(self.key, 0, self.note)

    def fail(self, err: BaseException) -> None:
        if not self.passed and is_writer():
            self.passed = True
            line = _first_line(err)
            if exit_code_of(err) == 1 and not isinstance(err, (KeyboardInterrupt, SystemExit)):
                line = f"process 0 failed: {type(err).__name__}: {line}"
            _publish(self.key, exit_code_of(err), line or "process 0 stopped")


@contextlib.contextmanager
def writer_first():
    """`with writer_first(): ...` — process 0 runs the block (e.g. a checkpoint's save), then every process
    learns how it went; the others skip nothing (their block writes nothing) and raise `Elsewhere` with
    process 0's line where it failed. One process: the block alone."""
    gate = Gate()
    if is_writer():
        try:
            yield
        except BaseException as err:
            gate.fail(err)
            raise
        gate.open()
    else:
        yield
        gate.wait()


def leave_now(line: str, code: int) -> None:
    """Say `line` and exit with `code` at once: a peer is gone, and the distributed runtime's own
    teardown would wait on it and then abort with a stack trace."""
    import sys
    print(line, file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(code)
