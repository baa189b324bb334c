"""Compiled programs kept for the life of the process, by everything that determines them.

`runner.train` builds its programs (the fresh carry's, the training chunk) from a config; a
second `train` in the same process with the same agent, task, layout and devices (a sweep, a
notebook, a resume after a fallback, the test suite) takes the compiled program from here
instead of tracing it again, which on a CPU costs ~10 s per program even when the persistent
compilation cache holds it. Keys that cannot be hashed (an agent object of one's own that is
not hashable) are simply not kept.
"""
from __future__ import annotations

import collections
from typing import Any, Callable, Hashable

import jax

KEEP = 4  # programs per kind: the newest few (a chunk of a GPU run holds its whole training program)
_kept: dict[str, collections.OrderedDict] = {}


def cached(kind: str, key: Hashable, build: Callable[[], Any]) -> Any:
    """`build()` the first time `key` is asked for under `kind`, the kept result afterwards."""
    try:
        hash(key)
    except TypeError:
        return build()
    store = _kept.setdefault(kind, collections.OrderedDict())
    if key in store:
        store.move_to_end(key)
        return store[key]
    value = store[key] = build()
    while len(store) > KEEP:
        store.popitem(last=False)
    return value


def env_key(cfg) -> tuple:
    """What determines a config's env (`envs.make(cfg.task, **cfg.env_kwargs())`), as a key."""
    return cfg.task, tuple(sorted(cfg.env_kwargs().items()))


def avals(tree: Any) -> tuple:
    """A pytree's structure and every leaf's shape, dtype and weak type: what a program is traced for."""
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves)


def clear() -> None:
    """Forget every kept program."""
    _kept.clear()
