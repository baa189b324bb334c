"""ReLU whose derivative reads its output, not its input.

`relu(x) = max(x, 0)` with the tangent `where(y != 0 and y == y, t, 0)` for `y = relu(x)`: the same
function and the same gradient as `jax.nn.relu` (whose tangent is `where(x > 0, t, 0)`; y >= 0 or NaN,
so `y != 0 and y == y` holds exactly where `x > 0`), but the backward pass keeps a mask of the output,
so the pre-activation (a conv's or a matmul's result) has the ReLU as its only use. XLA's GPU backend
fuses a cuDNN convolution with its bias and ReLU only where the convolution's result has one use;
with `jax.nn.relu` the backward pass is a second use and every conv's ReLU stays a separate kernel.
The mask is not `y > 0`: XLA's algebraic simplifier rewrites `max(a, 0) > 0` into `a > 0`, which
reads the pre-activation again (tests/agent/test_update_waste.py checks the compiled program).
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
    return y, jax.lax.select((y != 0) & (y == y), t, jnp.zeros_like(t))
