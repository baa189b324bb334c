"""A convolution that stays one plain convolution per seed when seeds are vmapped.

`jax.vmap` of `lax.conv_general_dilated` over per-seed weights turns the conv into one grouped
convolution (`feature_group_count` = seeds) and its weight gradient into a `batch_group_count`
convolution, which GPU libraries run slowly. `SeedwiseConv` has `nn.Conv`'s parameters and
computes the same function; under `vmap` with batched weights its forward and both gradients
run as one ordinary convolution per seed inside the batched program, so every other op of a
seed-batched update (dense layers, LayerNorm, Adam, the losses) still runs once for all seeds.

`Conv` is `nn.Conv` with its gradients written as convolutions in the canonical NHWC/HWIO
layout, for the CPU backend: inside a while loop (the training chunk, `lax.map` over seeds)
XLA:CPU runs the gradient convolutions JAX emits (input-gradient kernels laid out `01oi`, weight
gradients `f01b_i01o->01bf`) 10-30x slower than the same convolutions in canonical form (measured
2026-12-18, 2 cores: a 3x3x32x32 conv's gradients at B=32, 15x15 under `lax.map` over 2 seeds
198 ms -> 14 ms; B=128, 41x41: 18.7 s -> 0.6 s). Its values are `nn.Conv`'s (float rounding).
`make_conv("xla", ...)` gives it; on other backends its gradients are JAX's own (cuDNN's layouts).

Every conv here takes a `layout` (`networks.tensor_cores`): the same function with its operands
padded or rearranged into the channel counts that tensor cores take.
"""
from __future__ import annotations

import functools
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from cibc_jax.networks.tensor_cores import conv_in_layout, explicit_pads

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


def _plain(strides: tuple, padding) -> Callable:
    """`conv(x, kernel)`: `lax.conv_general_dilated` in NHWC / HWIO."""
    return lambda x, kernel: jax.lax.conv_general_dilated(x, kernel, strides, padding, dimension_numbers=DIMENSIONS)


@functools.lru_cache(maxsize=None)
def seedwise_conv(strides: tuple, padding: str) -> Callable:
    """`conv(x, kernel)`: `lax.conv_general_dilated` (NHWC, HWIO) whose forward and gradients stay
    plain convolutions per seed under `vmap` (see the module docstring)."""
    plain = _plain(strides, padding)

    def cotangents(x, kernel, g):
        return jax.vjp(plain, x, kernel)[1](g)

    forward, backward = _per_seed(plain), _per_seed(cotangents)

    @jax.custom_vjp
    def conv(x, kernel):
        return forward(x, kernel)

    conv.defvjp(lambda x, kernel: (forward(x, kernel), (x, kernel)),
                lambda res, g: backward(*res, g))
    return conv


@functools.lru_cache(maxsize=None)
def canonical_grad_conv(strides: tuple, padding) -> Callable:
    """`conv(x, kernel)`: `lax.conv_general_dilated` (NHWC, HWIO) whose gradients are convolutions
    in that same canonical layout (see the module docstring):

    - input: the output cotangent dilated by the stride and padded by (k - 1 - low, the rest),
      against the kernel flipped in space with its in/out channels swapped;
    - kernel: the padded input with channels as batch and batch as features, against the output
      cotangent as a window (dilated by the stride) with batch as its in-features.
    """
    plain = _plain(strides, padding)

    def backward(res, g):
        x, kernel = res
        kh, kw = kernel.shape[:2]
        pads = explicit_pads(x.shape, kernel.shape, strides, padding)
        flipped = jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2)
        grad_pads = []
        for d, k in enumerate((kh, kw)):
            before = k - 1 - pads[d][0]
            grad_pads.append((before, x.shape[1 + d] + k - 1 - ((g.shape[1 + d] - 1) * strides[d] + 1) - before))
        dx = jax.lax.conv_general_dilated(g, flipped.astype(g.dtype), (1, 1), grad_pads, lhs_dilation=strides,
                                          dimension_numbers=DIMENSIONS)
        padded = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
        dk = jax.lax.conv_general_dilated(padded.transpose(3, 1, 2, 0), g.transpose(1, 2, 0, 3).astype(x.dtype),
                                          (1, 1), "VALID", rhs_dilation=strides, dimension_numbers=DIMENSIONS)
        return dx.astype(x.dtype), dk[:, :kh, :kw, :].transpose(1, 2, 0, 3).astype(kernel.dtype)

    @jax.custom_vjp
    def conv(x, kernel):
        return plain(x, kernel)

    conv.defvjp(lambda x, kernel: (plain(x, kernel), (x, kernel)), backward)
    return conv


class Conv(nn.Module):
    """`nn.Conv(features, kernel_size, strides, padding, dtype, kernel_init, bias_init)`: the same
    parameters (`kernel` (kh, kw, in, out), `bias` (out,)) and function, computed in `layout`'s form
    (`tensor_cores.conv_in_layout`); on the CPU backend its gradients in canonical layout
    (`canonical_grad_conv`). Named like `nn.Conv`, so that unnamed instances get `nn.Conv`'s
    names (Conv_0, ...)."""
    features: int
    kernel_size: Sequence[int] = (3, 3)
    strides: Sequence[int] = (1, 1)
    padding: str = "VALID"
    dtype: jnp.dtype = jnp.float32
    kernel_init: Callable = nn.initializers.lecun_normal()
    bias_init: Callable = nn.initializers.zeros
    layout: str = "plain"   # tensor_cores.LAYOUTS

    @nn.compact
    def __call__(self, x):
        kh, kw = self.kernel_size
        kernel = self.param("kernel", self.kernel_init, (kh, kw, x.shape[-1], self.features))
        bias = self.param("bias", self.bias_init, (self.features,))
        y = conv_in_layout(self.conv, x.astype(self.dtype), kernel.astype(self.dtype), tuple(self.strides),
                           self.padding, self.layout)
        return y + bias.astype(self.dtype)

    @staticmethod
    def conv(strides: tuple, padding) -> Callable:
        """`conv(x, kernel)` of these strides and padding: canonical gradients on the CPU backend."""
        return canonical_grad_conv(strides, padding) if jax.default_backend() == "cpu" else _plain(strides, padding)


class SeedwiseConv(Conv):
    """`nn.Conv(features, kernel_size, strides, padding, dtype)` with the same parameters and the
    same function; only its batching differs (`seedwise_conv`)."""

    @staticmethod
    def conv(strides: tuple, padding) -> Callable:
        return seedwise_conv(strides, padding)


def make_conv(impl: str, features: int, strides=(1, 1), padding: str = "VALID", dtype=jnp.float32,
              name: str | None = None, layout: str = "auto", **init) -> nn.Module:
    """The 3x3 conv module an `impl` names, in `layout`'s form (`tensor_cores`): 'xla' (`Conv`:
    XLA's convolution, with canonical gradients on the CPU backend, whose own gradient convolutions
    are slow inside loops) or 'seedwise' (`SeedwiseConv`). `init`: `kernel_init` / `bias_init`."""
    module = SeedwiseConv if impl == "seedwise" else Conv
    return module(features, (3, 3), strides=tuple(strides), padding=padding, dtype=dtype, name=name,
                  layout=layout, **init)
