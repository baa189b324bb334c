"""SAC heads: a tanh-squashed Gaussian actor with its own encoder head, and twin Q critics.

Under bf16 (`dtype`) each Q head's last layer still runs in float32: a bf16 output has 8 bits of
mantissa, so Q near 25 would land on a grid of 1/8 and near 100 on one of 0.5, and the Bellman
targets with it.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from cibc_jax.networks.activations import relu
from cibc_jax.networks.encoder import EncoderHead


class MLP(nn.Module):
    """Dense-ReLU hidden layers in `dtype`, then the output layer in `out_dtype` (float32 output)."""
    hidden_dim: int
    hidden_layers: int
    out_dim: int
    dtype: jnp.dtype = jnp.float32
    out_dtype: jnp.dtype | None = None   # None: `dtype`

    @nn.compact
    def __call__(self, x):
        x = x.astype(self.dtype)
        for i in range(self.hidden_layers):
            x = relu(nn.Dense(self.hidden_dim, dtype=self.dtype, name=f"hidden{i}")(x))
        out_dtype = self.out_dtype or self.dtype
        return nn.Dense(self.out_dim, dtype=out_dtype, name="out")(x.astype(out_dtype)).astype(jnp.float32)


class Critic(nn.Module):
    """Twin Q(features, action) -> (q1, q2), each (...,); the last layers in float32."""
    hidden_dim: int = 1024
    hidden_layers: int = 2
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, features, action):
        x = jnp.concatenate([features, action.astype(features.dtype)], -1)
        q1 = MLP(self.hidden_dim, self.hidden_layers, 1, self.dtype, jnp.float32, name="q1")(x)[..., 0]
        q2 = MLP(self.hidden_dim, self.hidden_layers, 1, self.dtype, jnp.float32, name="q2")(x)[..., 0]
        return q1, q2


class Actor(nn.Module):
    """Gaussian policy: flat conv features of the critic's convs -> its own head (`EncoderHead`:
    Dense, LayerNorm, tanh, as SAC-AE's and CURL's actors have on tied convs) -> MLP -> (mean,
    log_std), log_std squashed into [min, max] (SAC-AE)."""
    action_size: int
    hidden_dim: int = 1024
    hidden_layers: int = 2
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    dtype: jnp.dtype = jnp.float32
    feature_dim: int = 50

    @nn.compact
    def __call__(self, conv_features):
        features = EncoderHead(self.feature_dim, self.dtype, name="head")(conv_features)
        out = MLP(self.hidden_dim, self.hidden_layers, 2 * self.action_size, self.dtype, name="mlp")(features)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (jnp.tanh(log_std) + 1)
        return mean, log_std


def sample_tanh_gaussian(key: jax.Array, mean: jnp.ndarray, log_std: jnp.ndarray):
    """A reparameterised tanh-squashed Gaussian sample and its log-probability (SAC, appendix C)."""
    noise = jax.random.normal(key, mean.shape)
    pre_tanh = mean + noise * jnp.exp(log_std)
    action = jnp.tanh(pre_tanh)
    log_prob = jnp.sum(-0.5 * noise**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), -1)
    # log|d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)), numerically stable.
    log_prob -= jnp.sum(2 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2 * pre_tanh)), -1)
    return action, log_prob
