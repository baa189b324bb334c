"""Ctrl-C and SIGTERM during training: the first asks to stop after the chunk in flight, the second stops now.

The host waits for a chunk by polling (`wait`), not by blocking inside XLA, so a signal
is acknowledged at once even while a chunk runs.
"""
from __future__ import annotations

import signal
import sys
import time

import jax


class StopNow(KeyboardInterrupt):
    """A second signal: leave at once (the newest checkpoint stays the place to resume from)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopRequests:
    """Context manager: installs the handlers and remembers the first signal."""

    MESSAGE = "stopping after this chunk; press Ctrl-C again to stop at once"

    def __init__(self, message: str | None = MESSAGE):
        self.signum: int | None = None
        self.message = message
        self._old = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str | None:
        return signal.Signals(self.signum).name if self.signum else None

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise StopNow(signum)
        self.signum = signum
        if self.message:   # None: the caller says the one line itself
            print(f"\n{signal.Signals(signum).name}: {self.message}", file=sys.stderr, flush=True)

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: signals stay with the caller
                pass
        return self

    def __exit__(self, *exc):
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        return False


def wait(tree, poll_seconds: float = 0.05, on_poll=None):
    """Block until every array in `tree` is computed, returning to Python every `poll_seconds`
    so that signal handlers run (a plain block would defer them to the chunk's end).
    `on_poll(seconds)`, if given, is called at each return with the seconds waited so far."""
    leaves = [x for x in jax.tree.leaves(tree) if hasattr(x, "is_ready")]
    start = time.perf_counter()
    while not all(x.is_ready() for x in leaves):
        time.sleep(poll_seconds)
        if on_poll is not None:
            on_poll(time.perf_counter() - start)
    return tree


def ignore_signals():
    """For a process about to leave by `os._exit`: further SIGINT/SIGTERM are dropped, so an impatient
    second Ctrl-C cannot turn the last line into a KeyboardInterrupt traceback and XLA's teardown abort."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, signal.SIG_IGN)
        except ValueError:  # not the main thread
            pass


def exit_code(signum: int | None) -> int:
    """The shell convention: 128 + signal number (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + int(signum) if signum else 0


class Abandoned(Exception):
    """A stop was asked for while `in_thread` waited: the work is left to its (daemon) thread."""


def in_thread(fn, *args, poll_seconds: float = 0.05, stop: "StopRequests | None" = None):
    """`fn(*args)` in a worker thread while this (main) thread keeps answering signals.

    For the long blocking calls before the first chunk (building the carry, compiling): nothing has
    run yet, so a stop asked of `stop` (the first signal) raises `Abandoned` here within
    `poll_seconds`, and a second signal `StopNow`; the worker is a daemon and dies with the process.
    """
    import threading

    box = {}

    def work():
        try:
            box["value"] = fn(*args)
        except BaseException as err:  # re-raised in the caller's thread
            box["error"] = err

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    while thread.is_alive():
        thread.join(poll_seconds)
        if stop is not None and stop.requested and thread.is_alive():
            raise Abandoned(stop.name)
    if "error" in box:
        raise box["error"]
    return box["value"]
