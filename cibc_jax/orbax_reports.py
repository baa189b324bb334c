"""orbax's and TensorStore's own reports of a failed save or read, kept off the terminal by filters
that drop those reports alone.

A failed checkpoint write or read is said in one line by its caller (`diskfull`, `checkpoints`).
orbax and TensorStore also report it themselves, at length and sometimes later: absl log lines,
tracebacks of their worker threads, asyncio's "Task exception was never retrieved" of their
background writes, and "Exception ignored in <coroutine ...>" when those are collected (even at
interpreter exit), and TensorStore's callbacks into an event loop that orbax has closed, which
its threads print through `sys.excepthook` (asyncio's `call_soon_threadsafe`: "RuntimeError: Event
loop is closed", from a thread that is not the main one). `contained()` drops these during a checkpoint operation, and `after_failure()`
keeps dropping them for the rest of the process once one has failed. Every filter drops only a
report whose traceback or text comes from orbax or TensorStore; any other thread's exception,
asyncio error, unraisable error or output goes where it always goes. Nothing swaps
`sys.stdout`/`sys.stderr` or changes the asyncio logger's level.
"""
from __future__ import annotations

import contextlib
import gc
import logging
import sys
import threading
import warnings

SOURCES = ("orbax", "tensorstore")
# Their own loggers (orbax logs through absl's); raised to CRITICAL inside `contained()`.
OWN_LOGGERS = ("absl", "orbax", "tensorstore")


def _frames(exc: BaseException | None) -> list[str]:
    files, seen = [], set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        tb = exc.__traceback__
        while tb is not None:
            files.append(tb.tb_frame.f_code.co_filename)
            tb = tb.tb_next
        exc = exc.__cause__ or exc.__context__
    return files


def from_sources(exc: BaseException | None = None, *texts) -> bool:
    """Whether an exception's traceback runs through orbax or TensorStore, or a text names them."""
    return any(s in f for f in _frames(exc) for s in SOURCES) or any(
        s in str(t).lower() for t in texts for s in SOURCES)


def closed_loop_callback(exc: BaseException | None) -> bool:
    """TensorStore's callback into orbax's closed event loop: 'Event loop is closed' raised by
    asyncio's call_soon_threadsafe in a thread other than the main one."""
    return (isinstance(exc, RuntimeError) and "Event loop is closed" in str(exc)
            and threading.current_thread() is not threading.main_thread()
            and any(f.endswith(("asyncio/base_events.py", "asyncio\\base_events.py")) for f in _frames(exc)))


class _AsyncioFilter(logging.Filter):
    """asyncio's records of orbax's or TensorStore's tasks (never retrieved, or failed callbacks)."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not from_sources(exc, record.getMessage(), getattr(record, "msg", ""))


_FILTER = _AsyncioFilter()
_installed = {"count": 0, "forever": False, "hooks": None}
_lock = threading.Lock()


def _install() -> None:
    with _lock:
        _installed["count"] += 1
        if _installed["hooks"] is not None:
            return
        previous_unraisable, previous_thread, previous_except = sys.unraisablehook, threading.excepthook, sys.excepthook

        def unraisable(report):
            if from_sources(report.exc_value, repr(report.object)) or closed_loop_callback(report.exc_value):
                return
            previous_unraisable(report)

        def thread_exception(args):
            if from_sources(args.exc_value) or closed_loop_callback(args.exc_value):
                return
            previous_thread(args)

        def except_hook(kind, value, tb):   # what C++ threads print with PyErr_Print
            if from_sources(value) or closed_loop_callback(value):
                return
            previous_except(kind, value, tb)
        sys.unraisablehook, threading.excepthook, sys.excepthook = unraisable, thread_exception, except_hook
        logging.getLogger("asyncio").addFilter(_FILTER)
        _installed["hooks"] = (unraisable, thread_exception, except_hook, previous_unraisable, previous_thread,
                               previous_except)


def _uninstall() -> None:
    with _lock:
        _installed["count"] -= 1
        hooks = _installed["hooks"]
        if _installed["count"] > 0 or _installed["forever"] or hooks is None:
            return
        unraisable, thread_exception, except_hook, previous_unraisable, previous_thread, previous_except = hooks
        # Put back what was there, unless someone replaced our hook meanwhile (then theirs stays).
        if sys.unraisablehook is unraisable:
            sys.unraisablehook = previous_unraisable
        if threading.excepthook is thread_exception:
            threading.excepthook = previous_thread
        if sys.excepthook is except_hook:
            sys.excepthook = previous_except
        logging.getLogger("asyncio").removeFilter(_FILTER)
        _installed["hooks"] = None


@contextlib.contextmanager
def contained():
    """During a checkpoint operation: orbax's and TensorStore's loggers at CRITICAL, their reports
    filtered (see the module docstring) and their warnings ignored; what a failure leaves pending is
    collected before the block ends, so its reports come while the filters hold."""
    loggers = [logging.getLogger(n) for n in OWN_LOGGERS]
    levels = [lg.level for lg in loggers]
    _install()
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        with warnings.catch_warnings():
            for source in SOURCES:
                warnings.filterwarnings("ignore", module=rf"{source}(\..*)?$")
            try:
                yield
            finally:
                gc.collect()
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)
        _uninstall()


def after_failure() -> None:
    """A save or read has failed: orbax's later reports of it (at collection, at exit) are dropped
    for the rest of the process; everything else still reaches stderr."""
    _install()
    with _lock:
        _installed["forever"] = True
