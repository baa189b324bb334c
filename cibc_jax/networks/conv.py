"""A convolution that stays one plain convolution per seed when seeds are vmapped.

`jax.vmap` of `lax.conv_general_dilated` over per-seed weights turns the conv into one grouped
convolution (`feature_group_count` = seeds) and its weight gradient into a `batch_group_count`
convolution, which GPU libraries run slowly. `SeedwiseConv` has `nn.Conv`'s parameters and
computes the same function; under `vmap` with batched weights its forward and both gradients
run as one ordinary convolution per seed inside the batched program, so every other op of a
seed-batched update (dense layers, LayerNorm, Adam, the losses) still runs once for all seeds.
"""
from __future__ import annotations

import functools
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

DIMENSIONS = ("NHWC", "HWIO", "NHWC")


def _per_seed(fn: Callable) -> Callable:
    """`fn` with a vmap rule that runs it once per batched index (no grouped convs)."""
    f = custom_vmap(fn)

    @f.def_vmap
    def rule(axis_size, in_batched, *args):
        if not any(in_batched):
            out = f(*args)
            return out, jax.tree.map(lambda _: False, out)
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)]
        outs = [f(*[a[i] for a in args]) for i in range(axis_size)]
        out = jax.tree.map(lambda *o: jnp.stack(o), *outs)
        return out, jax.tree.map(lambda _: True, out)
    return f


@functools.lru_cache(maxsize=None)
def seedwise_conv(strides: tuple, padding: str) -> Callable:
    """`conv(x, kernel)`: `lax.conv_general_dilated` (NHWC, HWIO) whose forward and gradients stay
    plain convolutions per seed under `vmap` (see the module docstring)."""

    def plain(x, kernel):
        return jax.lax.conv_general_dilated(x, kernel, strides, padding, dimension_numbers=DIMENSIONS)

    def cotangents(x, kernel, g):
        return jax.vjp(plain, x, kernel)[1](g)

    forward, backward = _per_seed(plain), _per_seed(cotangents)

    @jax.custom_vjp
    def conv(x, kernel):
        return forward(x, kernel)

    conv.defvjp(lambda x, kernel: (forward(x, kernel), (x, kernel)),
                lambda res, g: backward(*res, g))
    return conv


class SeedwiseConv(nn.Module):
    """`nn.Conv(features, kernel_size, strides, padding, dtype)` with the same parameters
    (`kernel` (kh, kw, in, out), `bias` (out,)) and the same function; only its batching differs."""
    features: int
    kernel_size: Sequence[int] = (3, 3)
    strides: Sequence[int] = (1, 1)
    padding: str = "VALID"
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        kh, kw = self.kernel_size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (kh, kw, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        conv = seedwise_conv(tuple(self.strides), self.padding)
        y = conv(x.astype(self.dtype), kernel.astype(self.dtype))
        return y + bias.astype(self.dtype)


def make_conv(impl: str, features: int, strides=(1, 1), padding: str = "VALID", dtype=jnp.float32,
              name: str | None = None) -> nn.Module:
    """The conv module an `impl` names: 'xla' (`nn.Conv`) or 'seedwise' (`SeedwiseConv`)."""
    if impl == "seedwise":
        return SeedwiseConv(features, (3, 3), tuple(strides), padding, dtype, name=name)
    return nn.Conv(features, (3, 3), strides=tuple(strides), padding=padding, dtype=dtype, name=name)
