"""CURL's networks (Laskin et al. 2020; MishaLaskin/curl, `encoder.py` and `curl_sac.py`).

The pixel encoder is 4 3x3 convs (32 channels, strides 2,1,1,1, VALID, ReLU) on x / 255, then a
head Linear(feature_dim) -> LayerNorm with no tanh (`output_logits=True`). The critic owns convs
and head; the actor has its own head on the critic's convs (the reference ties the actor's conv
weights to the critic's) and an MLP trunk. Initialisation as the reference's `weight_init`:
orthogonal Linear weights, delta-orthogonal convs (only the centre tap, orthogonal with the ReLU
gain sqrt 2), zero biases; LayerNorm epsilon 1e-5 (PyTorch's).
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from cibc_jax.networks.activations import relu
from cibc_jax.networks.conv import make_conv

_LINEAR = dict(kernel_init=nn.initializers.orthogonal(1.0), bias_init=nn.initializers.zeros)


def delta_orthogonal(gain: float = math.sqrt(2.0)):
    """Zeros except the kernel's centre tap, an orthogonal (in, out) matrix times `gain`."""
    orthogonal = nn.initializers.orthogonal(gain)

    def init(key, shape, dtype=jnp.float32):
        kh, kw, cin, cout = shape
        kernel = jnp.zeros(shape, dtype)
        return kernel.at[kh // 2, kw // 2].set(orthogonal(key, (cin, cout), dtype))
    return init


class CURLConvs(nn.Module):
    """Images (..., H, W, C) -> flat conv features (..., 32 * h * w). uint8 pixels are x / 255;
    float inputs (transfer-net maps) are taken in those units."""
    num_filters: int = 32
    num_layers: int = 4
    dtype: jnp.dtype = jnp.float32
    conv_layout: str = "auto"   # networks.tensor_cores

    @nn.compact
    def __call__(self, x):
        batch_shape = x.shape[:-3]
        x = x.reshape((-1,) + x.shape[-3:])
        x = x.astype(self.dtype) / 255 if x.dtype == jnp.uint8 else x.astype(self.dtype)
        for i in range(self.num_layers):
            stride = 2 if i == 0 else 1
            x = relu(make_conv("xla", self.num_filters, (stride, stride), "VALID", self.dtype, name=f"conv{i}",
                                  kernel_init=delta_orthogonal(), bias_init=nn.initializers.zeros,
                                  layout=self.conv_layout)(x))
        return x.reshape(batch_shape + (-1,)).astype(jnp.float32)


class CURLHead(nn.Module):
    """Flat conv features -> Linear(feature_dim) -> LayerNorm (CURL's `output_logits=True`: no tanh)."""
    feature_dim: int = 50
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, h):
        z = nn.Dense(self.feature_dim, dtype=self.dtype, name="fc", **_LINEAR)(h.astype(self.dtype))
        return nn.LayerNorm(epsilon=1e-5, name="ln")(z.astype(jnp.float32))


class CURLEncoder(nn.Module):
    """The critic's encoder: convs then head, images -> (..., feature_dim)."""
    num_filters: int = 32
    num_layers: int = 4
    feature_dim: int = 50
    dtype: jnp.dtype = jnp.float32
    conv_layout: str = "auto"   # networks.tensor_cores

    def setup(self):
        self.convs = CURLConvs(self.num_filters, self.num_layers, self.dtype, self.conv_layout)
        self.head = CURLHead(self.feature_dim, self.dtype)

    def __call__(self, x):
        return self.head(self.convs(x))

    def conv_features(self, x):
        return self.convs(x)


class CURLActor(nn.Module):
    """Conv features -> (mean, log_std): its own head, then Linear-ReLU-Linear-ReLU-Linear(2A); log_std
    squashed into [log_std_min, log_std_max] by tanh (SAC-AE / CURL)."""
    action_size: int
    feature_dim: int = 50
    hidden_dim: int = 1024
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, h):
        z = CURLHead(self.feature_dim, self.dtype, name="head")(h)
        x = relu(nn.Dense(self.hidden_dim, dtype=self.dtype, name="trunk0", **_LINEAR)(z.astype(self.dtype)))
        x = relu(nn.Dense(self.hidden_dim, dtype=self.dtype, name="trunk1", **_LINEAR)(x))
        out = nn.Dense(2 * self.action_size, dtype=self.dtype, name="trunk2", **_LINEAR)(x).astype(jnp.float32)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (jnp.tanh(log_std) + 1)
        return mean, log_std


class CURLQ(nn.Module):
    """Twin Q(features, action) -> (q1, q2): Linear-ReLU-Linear-ReLU-Linear(1) each."""
    hidden_dim: int = 1024
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, z, action):
        x = jnp.concatenate([z, action.astype(z.dtype)], -1).astype(self.dtype)
        out = []
        for name in ("q1", "q2"):
            y = relu(nn.Dense(self.hidden_dim, dtype=self.dtype, name=f"{name}_0", **_LINEAR)(x))
            y = relu(nn.Dense(self.hidden_dim, dtype=self.dtype, name=f"{name}_1", **_LINEAR)(y))
            # The last layer in float32: a bf16 Q would sit on a grid of 1/8 near 25.
            out.append(nn.Dense(1, dtype=jnp.float32, name=f"{name}_2", **_LINEAR)(y.astype(jnp.float32))[..., 0])
        return tuple(out)


def center_crop(images: jax.Array, size: int) -> jax.Array:
    """The reference's `center_crop_image`: the central size x size window of (..., H, W, C)."""
    h, w = images.shape[-3], images.shape[-2]
    top, left = (h - size) // 2, (w - size) // 2
    return images[..., top:top + size, left:left + size, :]


def random_crop(key: jax.Array, images: jax.Array, size: int) -> jax.Array:
    """The reference's `random_crop`: an independent size x size window of each image (B, H, W, C),
    its top-left offsets drawn as the reference draws them, `randint(0, h - size)`: 0..h-size-1
    (0..15 at 100 -> 84), so the last row and column of offsets never come up."""
    b, h, w, c = images.shape
    offsets = jax.random.randint(key, (b, 2), 0, jnp.maximum(1, jnp.array([h - size, w - size])))
    return jax.vmap(lambda img, off: jax.lax.dynamic_slice(img, (off[0], off[1], 0), (size, size, c)))(images, offsets)
