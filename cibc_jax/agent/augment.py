"""DrQ's random shift: replicate-pad by `pad` pixels, then crop back at a random offset."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def random_shift(key: jax.Array, images: jnp.ndarray, pad: int = 4) -> jnp.ndarray:
    """Independently shifted copies of a batch of images (B, H, W, C), same dtype."""
    b, h, w, _ = images.shape
    padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(key, (b, 2), 0, 2 * pad + 1)

    def crop(img, off):
        return jax.lax.dynamic_slice(img, (off[0], off[1], 0), (h, w, img.shape[-1]))

    return jax.vmap(crop)(padded, offsets)
