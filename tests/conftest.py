"""Shared fixtures: compiled envs are cached per session because MJX compiles slowly on CPU."""
from __future__ import annotations

import functools
import os
import warnings

os.environ.setdefault("MUJOCO_GL", "osmesa")  # dm_control's reference renderer, headless
warnings.filterwarnings("ignore", message=".*DISPLAY.*")

import jax  # noqa: E402

# MJX compiles slowly on CPU; a persistent cache lets tests that jit the same program
# (and later CI runs on the same machine) reuse it.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("JAX_COMPILATION_CACHE_DIR",
                                 os.path.join(os.path.dirname(__file__), "..", ".jax_cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@functools.lru_cache(maxsize=None)
def cached_env(task: str, **overrides):
    """One Env per (task, overrides) for the whole session."""
    from cibc_jax import envs
    return envs.make(task, **overrides)
