"""G_f, the feature extractor: the SAC-AE / CURL pixel encoder."""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from cibc_jax.networks.activations import relu
from cibc_jax.networks.conv import make_conv


class PatchConv(nn.Module):
    """A VALID conv written as patch extraction + one matmul, with `nn.Conv`'s parameters
    (`kernel` (kh, kw, in, out), `bias` (out,)), so the two are interchangeable.

    Why: under `vmap` over seeds, `nn.Conv` with per-seed weights becomes one grouped
    convolution; here the patch extraction has no weights (seeds fold into its batch) and
    the matmul becomes a batched matmul.
    """
    features: int
    kernel_size: tuple = (3, 3)
    strides: tuple = (1, 1)
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        kh, kw = self.kernel_size
        channels = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (kh, kw, channels, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        patches = jax.lax.conv_general_dilated_patches(
            x.astype(self.dtype), (kh, kw), self.strides, "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        # Patch features are ordered (channel, row, column); match the kernel to that order.
        matrix = jnp.transpose(kernel, (2, 0, 1, 3)).reshape(channels * kh * kw, self.features)
        return patches @ matrix.astype(self.dtype) + bias.astype(self.dtype)


def _convs(x: jnp.ndarray, num_filters: int, num_layers: int, dtype, conv: str, layout: str) -> jnp.ndarray:
    """G_f's conv layers (named conv0..), inside the calling module: images (..., H, W, C) ->
    flat ReLU features (..., h * w * num_filters) in `dtype`; `layout` as `tensor_cores` names them."""
    batch_shape = x.shape[:-3]
    x = x.reshape((-1,) + x.shape[-3:])
    x = x.astype(dtype) / 255 if x.dtype == jnp.uint8 else x.astype(dtype)
    for i in range(num_layers):
        strides = (2, 2) if i == 0 else (1, 1)
        if conv == "patches":
            x = PatchConv(num_filters, (3, 3), strides, dtype=dtype, name=f"conv{i}")(x)
        else:
            x = make_conv(conv, num_filters, strides, "VALID", dtype, name=f"conv{i}", layout=layout)(x)
        x = relu(x)
    return x.reshape(batch_shape + (-1,))


def _head(h: jnp.ndarray, feature_dim: int, dtype) -> jnp.ndarray:
    """The head on flat conv features (named fc, ln), inside the calling module:
    Dense(feature_dim) in `dtype`, then LayerNorm and tanh in float32 (SAC-AE's encoder output)."""
    x = nn.Dense(feature_dim, dtype=dtype, name="fc")(h.astype(dtype)).astype(jnp.float32)
    return jnp.tanh(nn.LayerNorm(name="ln")(x))


class Encoder(nn.Module):
    """Images (..., H, W, C) -> features (..., feature_dim).

    uint8 pixels are scaled to [0, 1] (x / 255) in `dtype`, so that the conversion is one
    pass straight to the compute dtype; other inputs (the transfer networks' float maps)
    are taken as they are. 4 conv layers 3x3 with 32 channels, strides 2,1,1,1, VALID
    padding, ReLU; then flatten, Dense(feature_dim), LayerNorm, tanh (SAC-AE's output; CURL's
    drops the tanh). Convs and the Dense run in `dtype` (bf16 for mixed precision); parameters,
    LayerNorm and the output are float32.
    `conv="patches"` computes the same convs as patches + matmul (`PatchConv`); `conv="seedwise"`
    as one plain conv per seed when seeds are vmapped (`networks.conv.SeedwiseConv`).
    `conv_layout` (`networks.tensor_cores`): the convs' operands in tensor-core shapes, same function.
    Its parameters are `conv0..` (what `EncoderConvs` reads) and `fc`, `ln` (`EncoderHead`'s).
    """
    num_filters: int = 32
    num_layers: int = 4
    feature_dim: int = 50
    dtype: jnp.dtype = jnp.float32
    conv: str = "xla"
    conv_layout: str = "auto"

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        return _head(_convs(x, self.num_filters, self.num_layers, self.dtype, self.conv, self.conv_layout),
                     self.feature_dim, self.dtype)


class EncoderConvs(nn.Module):
    """`Encoder`'s conv layers alone: images -> flat conv features (..., h * w * num_filters);
    its parameters are the `conv*` entries of an `Encoder`'s."""
    num_filters: int = 32
    num_layers: int = 4
    dtype: jnp.dtype = jnp.float32
    conv: str = "xla"
    conv_layout: str = "auto"

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        return _convs(x, self.num_filters, self.num_layers, self.dtype, self.conv, self.conv_layout)


class EncoderHead(nn.Module):
    """`Encoder`'s head alone: flat conv features -> Dense, LayerNorm, tanh (parameters `fc`, `ln`).
    SAC's actor has one of its own on the critic's convs (SAC-AE / CURL)."""
    feature_dim: int = 50
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, h: jnp.ndarray) -> jnp.ndarray:
        return _head(h, self.feature_dim, self.dtype)


def conv_params(encoder_params: dict) -> dict:
    """The `conv*` entries of an `Encoder`'s parameters (what `EncoderConvs` applies)."""
    return {k: v for k, v in encoder_params.items() if k.startswith("conv")}
