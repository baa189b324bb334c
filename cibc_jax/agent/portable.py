"""CIBC for an encoder of your own: two functions to call from your agent's update step.

    cibc = portable.make(features, feature_dim=50)            # features(params, images) -> (B, D)
    aux = portable.init(cibc, key, encoder_params, obs_shape)
    aux, encoder_params, metrics = portable.step(cibc, aux, encoder_params, obs, key)

`features` is your G_f: images (B, H, W, C) to features (B, D), for uint8 pixels and for float
images in [0, 1] (the transfer networks' outputs, which are images of the observation's shape).
`step` runs CIBC's share of one update in Algorithm 1's order: every `transfer_every` calls the
transfer networks' InfoNCE steps, then every `encoder_adv_every` calls the encoder's adversarial
step on L_total (eqs. 13-15), which returns your encoder's parameters moved by CIBC's own Adam.
Call it before your critic and actor steps; nothing else in your agent changes. `aux` is a
`CIBCState` whose `base` is None (your encoder's parameters stay yours).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from cibc_jax.agent.cibc import CIBC, CIBCState
from cibc_jax.agent.sac_losses import to_unit
from cibc_jax.config import CIBCConfig


@dataclasses.dataclass(frozen=True)
class EncoderOnly:
    """A base agent reduced to what CIBC reads of one: G_f. Its "state" is the encoder's parameters."""

    apply: Callable[[Any, jax.Array], jax.Array]
    feature_dim: int
    compute_dtype: Any = jnp.float32

    def features(self, encoder_params, images, action_size: int = 1):
        return self.apply(encoder_params, images)

    def encoder_params(self, state):
        return state

    def with_encoder_params(self, state, params):
        return params

    def encoder_view(self, obs, key):
        return obs


def make(features: Callable[[Any, jax.Array], jax.Array], feature_dim: int, config: CIBCConfig = CIBCConfig(),
         compute_dtype=jnp.float32) -> CIBC:
    """CIBC over the encoder `features(params, images)`; pass the same function object each time
    (it keys the compiled parts)."""
    return CIBC(EncoderOnly(features, int(feature_dim), compute_dtype), config)


def init(cibc: CIBC, key: jax.Array, encoder_params, obs_shape) -> CIBCState:
    """The transfer networks, W_s, W_c and CIBC's optimiser states for observations of `obs_shape`."""
    if len(tuple(obs_shape)) != 3:
        raise ValueError(f"obs_shape must be (height, width, channels), got {tuple(obs_shape)}")
    return cibc.init_around(key, encoder_params, obs_shape).replace(base=None)


def step(cibc: CIBC, aux: CIBCState, encoder_params, obs: jax.Array, key: jax.Array):
    """CIBC's share of one update on a batch of observations `obs` (B, H, W, C) uint8 (or floats in
    [0, 1]): (aux, encoder_params, metrics). `metrics["counts"]` is 1 for the parts that ran."""
    images = (lambda: to_unit(obs)) if obs.dtype == jnp.uint8 else obs   # made inside the steps' branches
    k_adversary, k_style, k_content = jax.random.split(key, 3)
    s, metrics = cibc.cibc_update(aux.replace(base=encoder_params), images, k_adversary, k_style, k_content)
    return s.replace(base=None), s.base, metrics
