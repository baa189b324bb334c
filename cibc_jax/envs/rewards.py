"""`tolerance`: dm_control's shaped-reward primitive, ported to jax.numpy.

Every DMC task reward is built from `tolerance`; the port must agree with
`dm_control.utils.rewards.tolerance` for every sigmoid (tests/test_rewards.py).
"""
from __future__ import annotations

import math

import jax.numpy as jnp

SIGMOIDS = ("gaussian", "hyperbolic", "long_tail", "reciprocal", "cosine", "linear",
            "quadratic", "tanh_squared")
_DEFAULT_VALUE_AT_MARGIN = 0.1


def _check_value_at_1(value_at_1: float, sigmoid: str) -> None:
    if sigmoid not in SIGMOIDS:
        raise ValueError(f"unknown sigmoid {sigmoid!r}; expected one of {SIGMOIDS}")
    if sigmoid in ("cosine", "linear", "quadratic"):
        if not 0 <= value_at_1 < 1:
            raise ValueError(f"value_at_margin must be in [0, 1) for {sigmoid!r}, got {value_at_1}")
    elif not 0 < value_at_1 < 1:
        raise ValueError(f"value_at_margin must be in (0, 1) for {sigmoid!r}, got {value_at_1}")


def sigmoid_falloff(x: jnp.ndarray, value_at_1: float, sigmoid: str) -> jnp.ndarray:
    """A sigmoid that is 1 at x == 0 and `value_at_1` at |x| == 1.

    The scale of each curve is a Python float computed from `value_at_1`, so it is a
    compile-time constant; only `x` is traced.
    """
    _check_value_at_1(value_at_1, sigmoid)
    x = jnp.asarray(x)
    if sigmoid == "gaussian":
        scale = math.sqrt(-2 * math.log(value_at_1))
        return jnp.exp(-0.5 * (x * scale) ** 2)
    if sigmoid == "hyperbolic":
        scale = math.acosh(1 / value_at_1)
        return 1 / jnp.cosh(x * scale)
    if sigmoid == "long_tail":
        scale = math.sqrt(1 / value_at_1 - 1)
        return 1 / ((x * scale) ** 2 + 1)
    if sigmoid == "reciprocal":
        scale = 1 / value_at_1 - 1
        return 1 / (jnp.abs(x) * scale + 1)
    if sigmoid == "cosine":
        scaled = x * (math.acos(2 * value_at_1 - 1) / math.pi)
        return jnp.where(jnp.abs(scaled) < 1, (1 + jnp.cos(math.pi * scaled)) / 2, 0.0)
    if sigmoid == "linear":
        scaled = x * (1 - value_at_1)
        return jnp.where(jnp.abs(scaled) < 1, 1 - scaled, 0.0)
    if sigmoid == "quadratic":
        scaled = x * math.sqrt(1 - value_at_1)
        return jnp.where(jnp.abs(scaled) < 1, 1 - scaled**2, 0.0)
    # tanh_squared
    scale = math.atanh(math.sqrt(1 - value_at_1))
    return 1 - jnp.tanh(x * scale) ** 2


def tolerance(x: jnp.ndarray, bounds: tuple[float, float] = (0.0, 0.0), margin: float = 0.0,
              sigmoid: str = "gaussian",
              value_at_margin: float = _DEFAULT_VALUE_AT_MARGIN) -> jnp.ndarray:
    """1 where `x` lies inside `bounds` (inclusive), a sigmoid falloff outside.

    Args:
      x: values to score (any shape).
      bounds: `(lower, upper)`; either may be infinite, and they may be equal.
      margin: distance from the nearest bound at which the output equals
        `value_at_margin`. With `margin == 0` the output is a 0/1 indicator.
      sigmoid: shape of the falloff, one of `SIGMOIDS`.
      value_at_margin: output at distance `margin` from the bounds (ignored when
        `margin == 0`).

    Returns:
      An array like `x` with values in [0, 1] (float32 unless `x` is float64).

    Raises:
      ValueError: for `lower > upper`, a negative margin, an unknown sigmoid or a
        `value_at_margin` outside the sigmoid's range.
    """
    lower, upper = bounds
    if lower > upper:
        raise ValueError(f"lower bound {lower} is above upper bound {upper}")
    if margin < 0:
        raise ValueError(f"margin must be non-negative, got {margin}")
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    in_bounds = (lower <= x) & (x <= upper)
    if margin == 0:
        _check_value_at_1(0.5, sigmoid)  # still reject an unknown sigmoid name
        return jnp.where(in_bounds, 1.0, 0.0).astype(x.dtype)
    distance = jnp.where(x < lower, lower - x, x - upper) / margin
    # Inside the bounds `distance` is <= 0 and unused; clamp so no sigmoid sees inf.
    distance = jnp.where(in_bounds, 0.0, distance)
    return jnp.where(in_bounds, 1.0, sigmoid_falloff(distance, value_at_margin, sigmoid)).astype(x.dtype)
