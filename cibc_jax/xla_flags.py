"""The XLA flags of GPU runs, in one place: the project's defaults and the candidates measured against them.

XLA reads `XLA_FLAGS` once, when JAX starts its first backend, so `apply_gpu_defaults` runs at the
start of the command-line entry points (train, evaluate), before anything touches a device.

`GPU_DEFAULTS` holds what won on the GPU against XLA's own defaults (docs/BENCHMARKS.md, "XLA
flags"): it is empty until a candidate beats the default on the same card in the same call;
`experiments/gpu_slot.sh`'s `flags` step measures every entry of `CANDIDATES`. A flag the user set
in `XLA_FLAGS` wins over ours; `CIBC_XLA_DEFAULTS=0` leaves `XLA_FLAGS` untouched.
"""
from __future__ import annotations

import os

# name -> flags. Command buffers (CUDA graphs) record a program's kernels once and replay them;
# '+' adds command types to XLA's default list.
CANDIDATES: dict[str, tuple[str, ...]] = {
    "default": (),
    "cmdbuf_while_conv": ("--xla_gpu_enable_command_buffer=+WHILE,+CONVOLUTION",),
    "graph_min_1": ("--xla_gpu_graph_min_graph_size=1",),
    "cmdbuf_unroll": ("--xla_gpu_enable_command_buffer=+WHILE,+CONVOLUTION",
                      "--xla_gpu_command_buffer_unroll_loops=true"),
}

GPU_DEFAULTS: tuple[str, ...] = CANDIDATES["default"]


def flag_name(flag: str) -> str:
    """'--xla_foo=1' -> 'xla_foo'."""
    return flag.lstrip("-").split("=", 1)[0]


def merged(current: str, flags: tuple[str, ...]) -> str:
    """`current` (an XLA_FLAGS value) with each of `flags` appended unless `current` sets that flag."""
    present = {flag_name(f) for f in current.split()}
    extra = [f for f in flags if flag_name(f) not in present]
    return " ".join(current.split() + extra)


def apply_gpu_defaults(environ=os.environ) -> str:
    """Add `GPU_DEFAULTS` to `environ["XLA_FLAGS"]` (flags already there win); returns the value.
    Nothing changes when `CIBC_XLA_DEFAULTS=0`. GPU flags are inert on the CPU backend."""
    if environ.get("CIBC_XLA_DEFAULTS", "1") == "0" or not GPU_DEFAULTS:
        return environ.get("XLA_FLAGS", "")
    environ["XLA_FLAGS"] = merged(environ.get("XLA_FLAGS", ""), GPU_DEFAULTS)
    return environ["XLA_FLAGS"]
