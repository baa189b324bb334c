"""The pixel bandit that every agent's slow-lane learning check uses.

A one-step task whose optimal action is read off the pixels: bright frames want action +0.6 on
every dimension, dark frames -0.6; the reward is 1 - mean((a - a*)^2) and every transition ends
the episode. A uniformly random policy earns about 0.3, so a deterministic policy that earns more
than 0.9 has learned to read the frames.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

Extra = Callable[[int], dict]  # batch size -> the agent's own end-of-episode keys


def ends_by_terminal(b: int) -> dict:
    """SAC, CIBC and CURL batches: terminal 1 on every transition."""
    return dict(terminal=jnp.ones((b,)))


def ends_by_discount(b: int) -> dict:
    """DrQ-v2 batches: an n-step discount of 0, late in the std schedule."""
    return dict(discount=jnp.zeros((b,)), agent_steps=jnp.int32(1000))


def make_batch(key, obs_shape, action_dim: int, extra: Extra, b: int = 32):
    """One batch of random actions on random bright/dark frames; returns (batch, best actions)."""
    k1, k2, k3 = jax.random.split(key, 3)
    bright = jax.random.bernoulli(k1, 0.5, (b,))
    noise = jax.random.randint(k2, (b,) + tuple(obs_shape), 0, 40)
    obs = (jnp.where(bright[:, None, None, None], 180, 40) + noise).astype(jnp.uint8)
    best = jnp.where(bright, 0.6, -0.6)[:, None] * jnp.ones((1, action_dim))
    action = jax.random.uniform(k3, (b, action_dim), minval=-1, maxval=1)
    reward = 1 - jnp.mean((action - best) ** 2, -1)
    return dict(obs=obs, next_obs=obs, action=action, reward=reward, **extra(b)), best


def train(agent, state, obs_shape, action_dim: int, extra: Extra, steps: int = 400, seed: int = 12):
    """`steps` updates on fresh bandit batches in one compiled scan; returns (state, metrics per step)."""
    @jax.jit
    def run(s, key):
        def body(s, k):
            kb, ku = jax.random.split(k)
            return agent.update(s, make_batch(kb, obs_shape, action_dim, extra)[0], ku)
        return jax.lax.scan(body, s, jax.random.split(key, steps))
    return run(state, jax.random.PRNGKey(seed))


def greedy_and_random_reward(agent, state, obs_shape, action_dim: int, extra: Extra):
    """Mean reward of the deterministic policy and of the batch's random actions, on 64 new frames."""
    batch, best = make_batch(jax.random.PRNGKey(99), obs_shape, action_dim, extra, 64)
    greedy = agent.act(agent.policy_params(state), batch["obs"], jax.random.PRNGKey(0), deterministic=True)
    return float(jnp.mean(1 - jnp.mean((greedy - best) ** 2, -1))), float(jnp.mean(batch["reward"]))
