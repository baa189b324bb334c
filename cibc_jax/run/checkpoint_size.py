"""What one checkpoint of a run takes on disk, estimated from the run's fresh carry before anything is written.

orbax compresses every array (zstd), so a checkpoint is far smaller than the carry: the unfilled
part of a replay buffer is zeros and costs nothing, rendered frames compress several times, and
trained float32 weights and optimiser moments about 0.8. The estimate takes each leaf's bytes,
the replay buffers' at the share of their capacity the run fills by its end, times the ratio that
zlib (level 1, a stand-in for orbax's zstd) gets on samples of the same kind of data in the fresh
carry: its reset frames for pixels, its initial weights for floats. Integers count whole.
"""
from __future__ import annotations

import zlib

import jax
import numpy as np

OVERHEAD = 64 * 1024        # orbax's metadata and manifests and our meta.json, per checkpoint
SAMPLE_BYTES = 1 << 20      # sampled per leaf for a ratio
SAMPLE_TOTAL = 8 << 20      # at most this much in all per kind


def compressed_ratio(arrays: list[np.ndarray]) -> float:
    """zlib level 1's compressed / raw bytes over samples of `arrays` (1.0 for none)."""
    raw = packed = 0
    for a in arrays:
        block = np.ascontiguousarray(a).reshape(-1).view(np.uint8)[:SAMPLE_BYTES].tobytes()
        if not block:
            continue
        raw += len(block)
        packed += len(zlib.compress(block, 1))
        if raw >= SAMPLE_TOTAL:
            break
    return packed / raw if raw else 1.0


def filled_share(capacity_per_env: int, transitions_per_env: int) -> float:
    """The share of a replay buffer's slots that hold transitions once `transitions_per_env` were inserted."""
    return min(1.0, transitions_per_env / max(capacity_per_env, 1))


def _nbytes(leaf) -> int:
    return int(np.prod(np.shape(leaf))) * np.dtype(leaf.dtype).itemsize


def estimate(carry, transitions_per_env: int) -> int:
    """Bytes of one checkpoint of `carry` (a fresh `loop.Carry`) once each env has inserted
    `transitions_per_env` transitions (the most any of the run's checkpoints holds)."""
    buffers = carry.buffers
    share = filled_share(buffers.frames.shape[-4], transitions_per_env)
    # Samples: the reset frames (pixels the run will store) and the initial float weights.
    pixel_ratio = compressed_ratio([np.asarray(buffers.starts[..., 0, :, :, :])])
    floats = [np.asarray(x) for x in jax.tree.leaves(carry.agents)
              if np.issubdtype(x.dtype, np.floating) and x.size and np.any(np.asarray(x))]
    float_ratio = compressed_ratio(floats)

    def ratio(leaf) -> float:
        if leaf.dtype == np.uint8:
            return pixel_ratio
        return float_ratio if np.issubdtype(leaf.dtype, np.floating) else 1.0

    total = 0.0
    replay = set(map(id, jax.tree.leaves(buffers)))
    for leaf in jax.tree.leaves(carry):
        filled = share if id(leaf) in replay and leaf is not buffers.starts and np.ndim(leaf) >= 3 else 1.0
        total += _nbytes(leaf) * filled * ratio(leaf)
    return int(total) + OVERHEAD
