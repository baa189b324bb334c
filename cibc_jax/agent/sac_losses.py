"""SAC's pure losses on encoder features (SAC: Haarnoja et al. 2018; pixels as in SAC-AE / CURL).

`make_sac_losses(config, modules, action_size)` closes over the static parts. Batches are
dicts: `obs`, `next_obs` uint8 (B, H, W, C); `action` (B, A); `reward` (B,); `terminal` (B,)
1.0 only for a true termination (a time limit is not one: bootstrap).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import chex
import jax
import jax.numpy as jnp

from cibc_jax.networks.actor_critic import sample_tanh_gaussian
from cibc_jax.networks.encoder import EncoderHead, conv_params


def to_unit(obs: jnp.ndarray) -> jnp.ndarray:
    """uint8 pixels -> float32 in [0, 1] (obs/255): the transfer networks' input."""
    return obs.astype(jnp.float32) / 255.0


@dataclasses.dataclass(frozen=True)
class SACLosses:
    encode: Callable      # G_f: images -> features
    convs: Callable       # G_f's conv layers alone: images -> flat conv features
    critic_loss: Callable
    actor_loss: Callable
    alpha_loss: Callable


def make_sac_losses(config, m, action_size: int) -> SACLosses:
    """SAC's losses for `config` (a SACConfig) and its modules `m` (encoder, critic, actor)."""

    def encode(encoder_params, images):
        return m.encoder.apply({"params": encoder_params}, images)

    def convs(encoder_params, images):
        return m.convs.apply({"params": conv_params(encoder_params)}, images)

    head = EncoderHead(m.encoder.feature_dim, m.encoder.dtype)

    def encoder_head(encoder_params, conv_features):
        return head.apply({"params": {"fc": encoder_params["fc"], "ln": encoder_params["ln"]}}, conv_features)

    def policy(actor_params, conv_features, key):
        mean, log_std = m.actor.apply({"params": actor_params}, conv_features)
        return sample_tanh_gaussian(key, mean, log_std)

    def critic_loss(critic_params, target_params, actor_params, log_alpha, batch, key):
        """Soft Bellman residual of the twin critics (SAC eq. 5); trains G_f. The next action is the
        actor's on the critic's (detached) convs of `next_obs`, as the references' tied actor does."""
        # uint8 pixels go to the encoder as they are: it scales them in its compute dtype.
        obs, next_obs = batch["obs"], batch["next_obs"]
        b = obs.shape[0]
        conv_features = convs(critic_params["encoder"], obs)
        features = encoder_head(critic_params["encoder"], conv_features)
        chex.assert_shape(features, (b, config.feature_dim))
        next_conv = jax.lax.stop_gradient(convs(critic_params["encoder"], next_obs))
        next_action, next_log_prob = policy(actor_params, next_conv, key)
        target_features = encode(target_params["encoder"], next_obs)
        tq1, tq2 = m.critic.apply({"params": target_params["q"]}, target_features, next_action)
        alpha = jnp.exp(log_alpha)
        target_v = jnp.minimum(tq1, tq2) - alpha * next_log_prob
        target = batch["reward"] + config.discount * (1.0 - batch["terminal"]) * target_v
        target = jax.lax.stop_gradient(target)
        q1, q2 = m.critic.apply({"params": critic_params["q"]}, features, batch["action"])
        chex.assert_shape([q1, q2, target], [(b,)] * 3)
        loss = jnp.mean((q1 - target) ** 2) + jnp.mean((q2 - target) ** 2)
        return loss, {"critic_loss": loss, "q_mean": jnp.mean(q1), "target_q": jnp.mean(target),
                      "conv_features": jax.lax.stop_gradient(conv_features)}

    def actor_loss(actor_params, critic_params, log_alpha, conv_features, key):
        """SAC policy loss on stop-gradient conv features of `obs` (SAC-AE/CURL detach the tied
        convs; the features are the critic step's, as DrQ-v2 reuses them): the actor's own head
        reads them, and Q is the critic's head and Q heads on the same features; no gradient
        reaches G_f or the critic."""
        conv_features = jax.lax.stop_gradient(conv_features)
        action, log_prob = policy(actor_params, conv_features, key)
        chex.assert_shape(action, (conv_features.shape[0], action_size))
        critic_params = jax.lax.stop_gradient(critic_params)
        features = encoder_head(critic_params["encoder"], conv_features)
        q1, q2 = m.critic.apply({"params": critic_params["q"]}, features, action)
        loss = jnp.mean(jnp.exp(jax.lax.stop_gradient(log_alpha)) * log_prob - jnp.minimum(q1, q2))
        return loss, {"actor_loss": loss, "entropy": -jnp.mean(log_prob), "log_prob": log_prob}

    target_entropy = -float(action_size)  # SAC's heuristic, -|A|

    def alpha_loss(log_alpha, log_prob):
        """Temperature loss (SAC eq. 18): alpha (-log pi - H_target). Its gradient raises alpha
        when the policy's entropy -log pi is below the target, and lowers it above."""
        return jnp.mean(jnp.exp(log_alpha) * jax.lax.stop_gradient(-log_prob - target_entropy))

    return SACLosses(encode, convs, critic_loss, actor_loss, alpha_loss)
