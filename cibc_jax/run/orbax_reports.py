"""orbax's and TensorStore's own reports of a failed save or read, kept off the terminal for the
length of the checkpoint operation, by filters that drop those reports alone.

A failed checkpoint write or read is said in one line by its caller (`diskfull`, `checkpoints`).
orbax and TensorStore also report it themselves, at length: absl log records from orbax's files,
tracebacks of their worker threads, asyncio's "Task exception was never retrieved" of their
background writes, and TensorStore's callbacks into an event loop that orbax has closed, which its
C++ threads print through `sys.excepthook` ("RuntimeError: Event loop is closed" from asyncio's
`call_soon_threadsafe`). `contained()` drops these while the operation runs. Nothing outlives it:

- its hooks (`sys.excepthook`, `threading.excepthook`, `sys.unraisablehook`) and its filters
  (on the absl, orbax, tensorstore and asyncio loggers) are removed when the block ends, each
  dropping only a report whose traceback or source file is orbax's or TensorStore's;
- no logger level, warning filter, stream or asyncio setting is changed;
- a failure inside the block leaves orbax's tasks behind, which could report after it: finished
  ones whose exception nobody retrieved (asyncio says "never retrieved" when it collects them,
  which may be long after, when the failure's traceback that holds them is dropped) have it
  retrieved, and TensorStore operations still in flight, whose completions would call into
  orbax's closed event loops, find those loops (orbax's private, closed ones alone) dropping such
  late calls (`_settle_abandoned`); so nothing reports later and no process-wide hook is needed.
"""
from __future__ import annotations

import asyncio
import contextlib
import functools
import gc
import logging
import os
import sys
import threading

SOURCES = ("orbax", "tensorstore")
# orbax logs through absl's logger; the others are theirs and asyncio's (their tasks' reports).
FILTERED_LOGGERS = ("absl", "orbax", "tensorstore", "asyncio")


@functools.lru_cache(maxsize=1)
def source_dirs() -> tuple[str, ...]:
    """The folders of the installed orbax and TensorStore packages (a report is theirs when its
    code lives there; a user's `orbax_stuff/train.py` is not)."""
    import importlib.util
    dirs = []
    for name in SOURCES:
        spec = importlib.util.find_spec(name)
        for place in list(getattr(spec, "submodule_search_locations", None) or []) if spec else []:
            dirs.append(os.path.realpath(place) + os.sep)
    return tuple(dirs)


def _theirs(filename: str) -> bool:
    return bool(filename) and os.path.realpath(filename).startswith(source_dirs())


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
    """Whether an exception's traceback runs through orbax's or TensorStore's code, or a text names a
    file of theirs (asyncio's reports of their tasks print the coroutine's file)."""
    return any(_theirs(f) for f in _frames(exc)) or any(d.rstrip(os.sep) in str(t) for t in texts for d in source_dirs())


def closed_loop_callback(exc: BaseException | None) -> bool:
    """TensorStore's callback into orbax's closed event loop: 'Event loop is closed' raised by
    asyncio's call_soon_threadsafe in a thread other than the main one."""
    return (isinstance(exc, RuntimeError) and "Event loop is closed" in str(exc)
            and threading.current_thread() is not threading.main_thread()
            and any(f.endswith(("asyncio/base_events.py", "asyncio\\base_events.py")) for f in _frames(exc)))


class _OwnRecords(logging.Filter):
    """Drops a log record that orbax or TensorStore made (its source file, or the exception it
    carries, is theirs); every other record of the same logger passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if _theirs(record.pathname) or from_sources(exc):
            return False
        if record.name == "asyncio":   # asyncio's reports of their tasks name them in the text
            return not from_sources(None, record.getMessage(), getattr(record, "msg", ""))
        return True


_FILTER = _OwnRecords()
_state = {"count": 0, "hooks": None}
_lock = threading.Lock()


def _install() -> None:
    with _lock:
        _state["count"] += 1
        if _state["hooks"] is not None:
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
        for name in FILTERED_LOGGERS:
            logging.getLogger(name).addFilter(_FILTER)
        _state["hooks"] = (unraisable, thread_exception, except_hook, previous_unraisable, previous_thread,
                           previous_except)


def _uninstall() -> None:
    with _lock:
        _state["count"] -= 1
        hooks = _state["hooks"]
        if _state["count"] > 0 or hooks is None:
            return
        unraisable, thread_exception, except_hook, previous_unraisable, previous_thread, previous_except = hooks
        # Put back what was there, unless someone replaced our hook meanwhile (then theirs stays).
        if sys.unraisablehook is unraisable:
            sys.unraisablehook = previous_unraisable
        if threading.excepthook is thread_exception:
            threading.excepthook = previous_thread
        if sys.excepthook is except_hook:
            sys.excepthook = previous_except
        for name in FILTERED_LOGGERS:
            logging.getLogger(name).removeFilter(_FILTER)
        _state["hooks"] = None


def installed() -> bool:
    """Whether `contained()`'s hooks and filters are in place now (tests: never after the block)."""
    return _state["hooks"] is not None


def _drop_call(*args, **kwargs) -> None:
    return None


def _orbax_task(task) -> bool:
    coro = task.get_coro()
    code = getattr(coro, "cr_code", None) or getattr(coro, "gi_code", None)
    return code is not None and _theirs(code.co_filename)


def _settle_abandoned() -> int:
    """What a failed orbax operation left behind, made silent: each finished task of orbax's code
    whose exception nobody retrieved (its gather stopped at the first failure) has it retrieved, so
    that collecting the task later says nothing; each of orbax's closed event loops that one of its
    tasks still waits on (TensorStore operations in flight) is made to drop the calls those
    operations make when they complete (`call_soon_threadsafe`, and `call_exception_handler` for
    their tasks' reports when collected). Only orbax's tasks and the closed loops holding them are
    touched; returns how many loops. Never raises (the failure that led here is what the caller
    must see)."""
    loops = set()
    try:
        for obj in gc.get_objects():
            try:
                if not isinstance(obj, asyncio.Task) or not _orbax_task(obj):
                    continue
                if obj.done():
                    if not obj.cancelled():
                        obj.exception()   # marks it retrieved
                elif obj.get_loop().is_closed():
                    loops.add(obj.get_loop())
            except Exception:   # a task of a loop in another state; nothing to settle
                continue
        for loop in loops:
            loop.call_soon_threadsafe = _drop_call
            loop.call_exception_handler = _drop_call
        return len(loops)
    except Exception:
        return 0


@contextlib.contextmanager
def contained():
    """During a checkpoint operation: orbax's and TensorStore's reports dropped (see the module
    docstring); after a failure inside, what it left in flight cannot report later."""
    _install()
    try:
        yield
    except BaseException:
        _settle_abandoned()
        gc.collect()   # their collected tasks report now, while the filters hold
        raise
    finally:
        _uninstall()
