"""The timing harness every experiments/bench_*.py shares: warm-up, median of repeats, JSON out.

Device work is asynchronous: every timed call ends in `jax.block_until_ready`. The first
call (compilation included) is reported apart from the steady median.
"""
from __future__ import annotations

import json
import os
import time


def device_label() -> str:
    import jax
    d = jax.devices()[0]
    return f"{d.platform} {d.device_kind}"


def time_call(fn, *args, repeats: int = 3, donate: bool = False):
    """(median seconds of `repeats` calls, seconds of the first call, last output).

    With `donate`, each call takes the previous call's output as its only argument
    (for functions that donate and return their carry)."""
    import jax
    import numpy as np

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(out) if donate else fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), first, out


def cost(fn, *args) -> dict:
    """XLA's cost analysis of `fn(*args)` as compiled for this machine: FLOPs and bytes accessed.

    Loops (scan, while) are counted once, not per trip, so analyse single steps."""
    import jax
    compiled = jax.jit(fn).lower(*args).compile()
    analysis = compiled.cost_analysis()
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0] if analysis else {}
    return {"flops": float(analysis.get("flops", 0.0)), "bytes": float(analysis.get("bytes accessed", 0.0))}


def captured_constant_bytes(fn, *args) -> int:
    """Bytes of the arrays `jax.jit(fn)` would capture as constants when traced with `args`.

    Arrays that a jitted function closes over become constants of the compiled program: they
    are copied into it and slow lowering down (JAX warns past JAX_CAPTURED_CONSTANTS_WARN_BYTES).
    Benchmarks and the training program pass their data as arguments; tests check this."""
    import jax
    import jax.extend.core
    import numpy as np

    def walk(jaxpr, seen):
        total = 0
        for const in jaxpr.consts:
            if id(const) not in seen:
                seen.add(id(const))
                total += int(np.asarray(const).nbytes) if hasattr(const, "shape") else 0
        for eqn in jaxpr.jaxpr.eqns:
            for param in eqn.params.values():
                for sub in (param if isinstance(param, (tuple, list)) else (param,)):
                    if isinstance(sub, jax.extend.core.ClosedJaxpr):
                        total += walk(sub, seen)
        return total

    return walk(jax.jit(fn).trace(*args).jaxpr, set())


def save(path: str, payload: dict) -> None:
    import jax
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        json.dump({"device": device_label(), "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"),
                   **payload}, f, indent=1)
