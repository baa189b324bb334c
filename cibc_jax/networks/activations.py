"""ReLU whose derivative reads its output, not its input.

`relu(x) = max(x, 0)` with the tangent `where(relu(x) > 0, t, 0)`: the same function and the same
gradient as `jax.nn.relu` (whose tangent is `where(x > 0, t, 0)`; `relu(x) > 0` exactly where
`x > 0`, NaN included), but the backward pass keeps a mask of the output, so the pre-activation
(a conv's or a matmul's result) has the ReLU as its only use. XLA's GPU backend fuses a cuDNN
convolution with its bias and ReLU only where the convolution's result has one use; with
`jax.nn.relu` the backward pass is a second use and every conv's ReLU stays a separate kernel.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


@jax.custom_jvp
def relu(x: jax.Array) -> jax.Array:
    return jnp.maximum(x, 0)


@relu.defjvp
def _relu_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    y = relu(x)
    return y, jax.lax.select(y > 0, t, jnp.zeros_like(t))
