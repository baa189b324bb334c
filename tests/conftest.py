"""Shared fixtures: compiled envs are cached per session because MJX compiles slowly on CPU."""
from __future__ import annotations

import functools
import os
import sys
import warnings

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # the helpers (tiny.py, paths.py, ...) for every folder

os.environ.setdefault("MUJOCO_GL", "osmesa")  # dm_control's reference renderer, headless
warnings.filterwarnings("ignore", message=".*DISPLAY.*")

# The tests compile far more than they run: XLA:CPU's LLVM at -O0 compiles the agents' programs in
# 55-60% of the time (the MJX env tests barely change; docs/BENCHMARKS.md, "Test lanes"). Only the
# machine code changes (the optimised HLO text is the same, so every compiled-program test reads what
# it read before), and with it the rounding of floats, which the tiny run's 33 updates amplify to
# percents: the one test of pinned numbers runs its program at XLA's default level in a process of
# its own (tests/golden/make_golden.py --first-row). CIBC_TEST_XLA_DEFAULT=1 keeps XLA's default.
TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0",)


def default_xla_flags() -> str:
    """XLA_FLAGS without the tests' own flags: what a process at XLA's default level is given."""
    return " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f not in TEST_XLA_FLAGS)


if os.environ.get("CIBC_TEST_XLA_DEFAULT") != "1":
    # Importing cibc_jax imports jax but starts no backend; XLA reads XLA_FLAGS when the first one starts.
    from cibc_jax.xla_flags import merged  # noqa: E402
    os.environ["XLA_FLAGS"] = merged(os.environ.get("XLA_FLAGS", ""), TEST_XLA_FLAGS)
    try:   # a backend started already would ignore the flag while the cache key names it
        from jax._src import xla_bridge as _bridge  # noqa: E402
        assert not getattr(_bridge, "_backends", {}), "a JAX backend started before tests/conftest.py set XLA_FLAGS"
    except ImportError:
        pass

import jax  # noqa: E402

# MJX compiles slowly on CPU; a persistent cache lets tests that jit the same program
# (and later CI runs on the same machine) reuse it. Set in the environment, so that every process a
# test starts (the CLI, the damage matrix, the pinned row's run) shares it; JAX reads it from there.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@functools.lru_cache(maxsize=None)
def cached_env(task: str, **overrides):
    """One Env per (task, overrides) for the whole session."""
    from cibc_jax import envs
    return envs.make(task, **overrides)


# The test files that take longest, longest first (cold, 2 CPU cores, 2026-12-15: test_runner
# ~10 min, the others 2-8 min; 2026-12-17: test_checkpoints' damage matrix ~6.5 min). `make test`
# hands whole files to its two workers in collection order (--dist loadfile --no-loadscope-reorder);
# by default xdist orders them by their number of tests, which started test_runner (11 tests) last,
# on one worker, while the other sat idle.
# 2026-12-25: the real-SLURM sweep (test_sweep.py, 646 s on 2 busy cores), the crash windows (~300 forked
# cases), the tmpfs disk faults and the probe added; each file that trains its own tiny run goes early.
LONGEST_FIRST = ("test_runner.py", "test_sweep.py", "test_checkpoints.py", "test_crash_windows.py", "test_parity.py",
                 "test_diskfull.py", "test_agent.py", "test_env.py", "test_probe.py", "test_colors.py",
                 "test_captured_constants.py", "test_curl.py", "test_drqv2.py", "test_train.py", "test_seeds.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its order
