"""DrQ-v2's networks (Yarats et al. 2021, facebookresearch/drqv2): its encoder, and actor and critic
that each start with their own trunk (Linear -> LayerNorm -> tanh) on the encoder's output.

Initialisation as the reference's `utils.weight_init`: orthogonal weights (convs with the ReLU gain
sqrt 2), zero biases; LayerNorm epsilon 1e-5 (PyTorch's).
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax.numpy as jnp

from cibc_jax.networks.activations import relu
from cibc_jax.networks.conv import make_conv

_LINEAR = dict(kernel_init=nn.initializers.orthogonal(1.0), bias_init=nn.initializers.zeros)
_CONV = dict(kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)), bias_init=nn.initializers.zeros)


class DrQEncoder(nn.Module):
    """Images (..., H, W, C) -> flat conv features (..., 32 * h * w): x / 255 - 0.5, then a 3x3
    stride-2 conv and three 3x3 stride-1 convs, 32 channels, VALID, ReLU after each.
    Float inputs (transfer-net maps) are taken in pixel / 255 units: only the 0.5 is removed."""
    num_filters: int = 32
    dtype: jnp.dtype = jnp.float32
    conv_layout: str = "auto"   # networks.tensor_cores

    @nn.compact
    def __call__(self, x):
        batch_shape = x.shape[:-3]
        x = x.reshape((-1,) + x.shape[-3:])
        x = (x.astype(self.dtype) / 255 if x.dtype == jnp.uint8 else x.astype(self.dtype)) - 0.5
        for i, stride in enumerate((2, 1, 1, 1)):
            x = relu(make_conv("xla", self.num_filters, (stride, stride), "VALID", self.dtype, name=f"conv{i}",
                                  layout=self.conv_layout, **_CONV)(x))
        return x.reshape(batch_shape + (-1,)).astype(jnp.float32)


class Trunk(nn.Module):
    """Linear(feature_dim) -> LayerNorm -> tanh."""
    feature_dim: int = 50
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, h):
        h = nn.Dense(self.feature_dim, dtype=self.dtype, name="linear", **_LINEAR)(h.astype(self.dtype))
        return jnp.tanh(nn.LayerNorm(epsilon=1e-5, name="ln")(h.astype(jnp.float32)))


class MLP3(nn.Module):
    """Linear -> ReLU -> Linear -> ReLU -> Linear (the reference's policy and Q heads); the last
    Linear in `out_dtype` (float32 for Q heads: a bf16 Q would sit on a grid of 1/8 near 25)."""
    hidden_dim: int
    out_dim: int
    dtype: jnp.dtype = jnp.float32
    out_dtype: jnp.dtype | None = None   # None: `dtype`

    @nn.compact
    def __call__(self, x):
        x = relu(nn.Dense(self.hidden_dim, dtype=self.dtype, name="linear0", **_LINEAR)(x.astype(self.dtype)))
        x = relu(nn.Dense(self.hidden_dim, dtype=self.dtype, name="linear1", **_LINEAR)(x))
        out_dtype = self.out_dtype or self.dtype
        return nn.Dense(self.out_dim, dtype=out_dtype, name="linear2", **_LINEAR)(x.astype(out_dtype)).astype(
            jnp.float32)


class DrQActor(nn.Module):
    """Conv features -> the mean action tanh(mu) (the std comes from the schedule)."""
    action_size: int
    feature_dim: int = 50
    hidden_dim: int = 1024
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, h):
        z = Trunk(self.feature_dim, self.dtype, name="trunk")(h)
        return jnp.tanh(MLP3(self.hidden_dim, self.action_size, self.dtype, name="policy")(z))


class DrQCritic(nn.Module):
    """(conv features, action) -> (q1, q2), each (...,); `features` is the trunk's output alone."""
    feature_dim: int = 50
    hidden_dim: int = 1024
    dtype: jnp.dtype = jnp.float32

    def setup(self):
        self.trunk = Trunk(self.feature_dim, self.dtype)
        self.q1 = MLP3(self.hidden_dim, 1, self.dtype, jnp.float32)
        self.q2 = MLP3(self.hidden_dim, 1, self.dtype, jnp.float32)

    def __call__(self, h, action):
        z = self.trunk(h)
        x = jnp.concatenate([z, action.astype(z.dtype)], -1)
        return self.q1(x)[..., 0], self.q2(x)[..., 0]

    def features(self, h):
        return self.trunk(h)
