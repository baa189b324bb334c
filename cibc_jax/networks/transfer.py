"""G_fs and G_fc, the transfer networks (our reading; see docs/DESIGN.md)."""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from cibc_jax.networks.activations import relu
from cibc_jax.networks.conv import make_conv


class TransferNet(nn.Module):
    """Image (..., H, W, C) -> feature map of the same shape.

    A small SAME-padded conv net (ReLU between layers, linear last layer), so that the
    RL encoder G_f can consume its output as it consumes an observation.
    """
    channels: int = 32
    num_layers: int = 3
    dtype: jnp.dtype = jnp.float32
    conv: str = "xla"  # or "seedwise": one plain conv per seed under vmap (networks.conv)
    conv_layout: str = "auto"   # networks.tensor_cores: 9-channel operands padded to 16

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        out_channels = x.shape[-1]
        batch_shape = x.shape[:-3]
        y = x.reshape((-1,) + x.shape[-3:]).astype(self.dtype)
        for i in range(self.num_layers - 1):
            y = relu(make_conv(self.conv, self.channels, (1, 1), "SAME", self.dtype, name=f"conv{i}",
                                   layout=self.conv_layout)(y))
        y = make_conv(self.conv, out_channels, (1, 1), "SAME", self.dtype, name=f"conv{self.num_layers - 1}",
                      layout=self.conv_layout)(y)
        return y.astype(jnp.float32).reshape(batch_shape + y.shape[-3:])
