"""G_f, the feature extractor: the SAC-AE / CURL pixel encoder."""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp


class Encoder(nn.Module):
    """Images in [0, 1] (..., H, W, C) -> features (..., feature_dim).

    4 conv layers 3x3 with 32 channels, strides 2,1,1,1, VALID padding, ReLU; then
    flatten, Dense(feature_dim), LayerNorm, tanh. Convs and the Dense run in `dtype`
    (bf16 for mixed precision); parameters, LayerNorm and the output are float32.
    """
    num_filters: int = 32
    num_layers: int = 4
    feature_dim: int = 50
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        batch_shape = x.shape[:-3]
        x = x.reshape((-1,) + x.shape[-3:]).astype(self.dtype)
        for i in range(self.num_layers):
            x = nn.Conv(self.num_filters, (3, 3), strides=(2, 2) if i == 0 else (1, 1), padding="VALID",
                        dtype=self.dtype, name=f"conv{i}")(x)
            x = nn.relu(x)
        x = x.reshape((x.shape[0], -1))
        x = nn.Dense(self.feature_dim, dtype=self.dtype, name="fc")(x).astype(jnp.float32)
        x = nn.LayerNorm(name="ln")(x)
        return jnp.tanh(x).reshape(batch_shape + (self.feature_dim,))
