"""SAC with a pixel encoder: the base agent CIBC was shown on (SAC-AE's agent without the decoder).

The critic owns G_f (convs, then a Dense/LayerNorm/tanh head) and twin Q heads; the actor has its
own head on the critic's convs, whose output it sees detached (SAC-AE's and CURL's actors tie
their conv weights to the critic's and detach them). One update (CURL's schedule): every update
the critic (twin Q, soft Bellman residual), which trains G_f; every `actor_update_every` updates
the actor and the temperature, on the stop-gradient conv features of `obs` that the critic step
computed (DrQ-v2's reuse); every `target_update_every` updates the target critic (tau 0.01,
encoder tau 0.05). `update_many` runs blocks of L = lcm(actor, target period)
updates with that schedule as static structure instead of a `lax.cond` per part.

`SAC` also exposes its encoder (`features`, `encoder_params`, `with_encoder_params`,
`encoder_view`), which is what the CIBC wrapper (`agent.cibc`) needs of a base agent.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cibc_jax.agent.augment import random_shift
from cibc_jax.agent.protocol import BatchSpec, blocked_updates
from cibc_jax.agent.sac_losses import make_sac_losses
from cibc_jax.config import SACConfig
from cibc_jax.networks import Actor, Critic, Encoder
from cibc_jax.networks.actor_critic import sample_tanh_gaussian
from cibc_jax.networks.encoder import EncoderConvs, conv_params

Params = Any


@dataclasses.dataclass(frozen=True)
class SACModules:
    """The Flax modules and optax optimisers a config implies (static, hashable)."""
    encoder: Encoder
    convs: EncoderConvs       # the encoder's conv layers alone (what the actor reads)
    critic: Critic
    actor: Actor
    critic_opt: optax.GradientTransformation
    actor_opt: optax.GradientTransformation
    alpha_opt: optax.GradientTransformation


def compute_dtype(config) -> jnp.dtype:
    return jnp.bfloat16 if config.compute_dtype == "bfloat16" else jnp.float32


@functools.lru_cache(maxsize=None)
def sac_parts(config: SACConfig, action_size: int):
    """(modules, losses) for a config and action size, built once (configs are hashable)."""
    dtype = compute_dtype(config)
    m = SACModules(
        encoder=Encoder(config.num_filters, config.num_conv_layers, config.feature_dim, dtype, config.conv_impl,
                        config.conv_layout),
        convs=EncoderConvs(config.num_filters, config.num_conv_layers, dtype, config.conv_impl, config.conv_layout),
        critic=Critic(config.hidden_dim, config.hidden_layers, dtype),
        actor=Actor(action_size, config.hidden_dim, config.hidden_layers, config.log_std_min,
                    config.log_std_max, dtype, config.feature_dim),
        critic_opt=optax.adam(config.critic_lr),
        actor_opt=optax.adam(config.actor_lr),
        alpha_opt=optax.adam(config.alpha_lr, b1=config.alpha_beta1))
    return m, make_sac_losses(config, m, action_size)


class SACState(struct.PyTreeNode):
    """Everything SAC learns and counts. `critic` holds G_f (`encoder`) and the twin Q heads (`q`);
    `step` counts updates and stays unbatched when seeds run together (`SAC.shared_axes`)."""
    critic: Params
    critic_target: Params
    actor: Params
    log_alpha: jax.Array
    critic_opt_state: Any
    actor_opt_state: Any
    alpha_opt_state: Any
    step: jax.Array
    action_size: int = struct.field(pytree_node=False)


class SACPolicy(struct.PyTreeNode):
    """What acting reads: the critic's conv layers (`conv*` of G_f) and the actor."""
    encoder: Params
    actor: Params
    action_size: int = struct.field(pytree_node=False)


def due(step: jax.Array, every: int, position: int | None = None) -> jax.Array | bool:
    """Whether a part run every `every` updates is due at update `step` (counted from 1). Inside a
    static block of updates that starts at a multiple of the block size (`blocked_updates`), the
    update's `position` in it decides, as a Python bool (no cond is traced)."""
    if position is not None:
        return (position + 1) % every == 0
    return (step % every) == 0


def soft_update(target, online, tau: float):
    """(1 - tau) target + tau online, leaf by leaf (a target network's soft update)."""
    return jax.tree.map(lambda t, o: (1 - tau) * t + tau * o, target, online)


def when(due, run: Callable, skip: Callable, operand=None):
    """`lax.cond` where `due` is traced; a plain Python branch where the schedule makes it static."""
    if isinstance(due, bool):
        return run(operand) if due else skip(operand)
    return jax.lax.cond(due, run, skip, operand)


def update_keys(key: jax.Array) -> dict:
    """One update's keys, by use."""
    k_aug, k_critic, k_actor = jax.random.split(key, 3)
    return dict(augment=k_aug, critic=k_critic, actor=k_actor)


@dataclasses.dataclass(frozen=True)
class SAC:
    """SAC + pixel encoder (see the module docstring); the `Agent` protocol and CIBC's encoder hooks."""

    config: SACConfig = SACConfig()

    @property
    def batch_spec(self) -> BatchSpec:
        return BatchSpec(keys=("obs", "next_obs", "action", "reward", "terminal"), n_step=1,
                         discount=self.config.discount)

    @property
    def update_block(self) -> int:
        """L = lcm(actor_update_every, target_update_every): the period of the actor/target schedule."""
        return math.lcm(self.config.actor_update_every, self.config.target_update_every)

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    @property
    def compute_dtype(self) -> jnp.dtype:
        return compute_dtype(self.config)

    def parts(self, action_size: int):
        return sac_parts(self.config, action_size)

    # ---------------------------------------------------------------- the Agent protocol
    def init(self, key, obs_shape, action_size) -> SACState:
        if len(obs_shape) != 3:
            raise ValueError(f"obs_shape must be (height, width, channels), got {obs_shape}")
        if action_size < 1:
            raise ValueError(f"action_size must be >= 1, got {action_size}")
        m, _ = self.parts(int(action_size))
        k_encoder, k_q, k_actor = jax.random.split(key, 3)
        image = jnp.zeros((1,) + tuple(obs_shape), jnp.float32)
        features = jnp.zeros((1, self.config.feature_dim))
        action = jnp.zeros((1, action_size))
        critic = {"encoder": m.encoder.init(k_encoder, image)["params"],
                  "q": m.critic.init(k_q, features, action)["params"]}
        conv_features = jax.eval_shape(lambda p: m.convs.apply({"params": conv_params(p)}, image), critic["encoder"])
        actor = m.actor.init(k_actor, jnp.zeros(conv_features.shape, jnp.float32))["params"]
        log_alpha = jnp.log(jnp.asarray(self.config.init_temperature, jnp.float32))
        return SACState(critic=critic, critic_target=jax.tree.map(jnp.copy, critic), actor=actor,
                        log_alpha=log_alpha, critic_opt_state=m.critic_opt.init(critic),
                        actor_opt_state=m.actor_opt.init(actor), alpha_opt_state=m.alpha_opt.init(log_alpha),
                        step=jnp.zeros((), jnp.int32), action_size=int(action_size))

    def policy_params(self, state: SACState) -> SACPolicy:
        return SACPolicy(encoder=conv_params(state.critic["encoder"]), actor=state.actor,
                         action_size=state.action_size)

    def policy_features(self, policy: SACPolicy, obs) -> jax.Array:
        """G_f's flat conv features of uint8 `obs` (..., H, W, C): what the critic's and the actor's
        heads read, float32 (..., D)."""
        m, _ = self.parts(policy.action_size)
        return m.convs.apply({"params": policy.encoder}, obs).astype(jnp.float32)

    def probe_layers(self, state: SACState, obs) -> dict:
        """The layers the style-bias probe reads of uint8 `obs` (B, H, W, C), float32 (B, D) each: the
        conv features (what the actor reads), G_f's output (what the critic's Q heads read, and
        CIBC's losses act on), the policy's mean action and both Q of it."""
        m, _ = self.parts(state.action_size)
        conv = m.convs.apply({"params": conv_params(state.critic["encoder"])}, obs)
        representation = m.encoder.apply({"params": state.critic["encoder"]}, obs)
        mean, _ = m.actor.apply({"params": state.actor}, conv)
        action = jnp.tanh(mean)
        q1, q2 = m.critic.apply({"params": state.critic["q"]}, representation, action)
        return {name: x.astype(jnp.float32) for name, x in
                (("conv", conv), ("representation", representation), ("action", action),
                 ("q", jnp.stack([q1, q2], -1)))}

    def act(self, policy: SACPolicy, obs, key, deterministic: bool = False):
        m, _ = self.parts(policy.action_size)
        conv_features = m.convs.apply({"params": policy.encoder}, obs)
        mean, log_std = m.actor.apply({"params": policy.actor}, conv_features)
        if deterministic:
            return jnp.tanh(mean)
        return sample_tanh_gaussian(key, mean, log_std)[0]

    def update(self, state: SACState, batch: dict, key) -> tuple[SACState, dict]:
        return self.update_at(state, batch, key, None)

    def update_many(self, state: SACState, batches: dict, keys) -> tuple[SACState, dict]:
        return blocked_updates(self.update_at, self.update_block, state, batches, keys)

    def shared_axes(self, state: SACState):
        # Seeds update in lockstep; one unbatched counter keeps the schedule's conds real conds.
        return jax.tree.map(lambda _: 0, state).replace(step=None)

    # ---------------------------------------------------------------- what CIBC needs of a base
    def features(self, encoder_params, images, action_size: int = 1):
        """G_f: images (..., H, W, C), uint8 pixels or float maps in pixel/255 units -> (..., D)."""
        m, _ = self.parts(action_size)
        return m.encoder.apply({"params": encoder_params}, images)

    def encoder_params(self, state: SACState):
        return state.critic["encoder"]

    def with_encoder_params(self, state: SACState, params) -> SACState:
        return state.replace(critic={**state.critic, "encoder": params})

    def encoder_view(self, obs, key):
        """The images the encoder trains on for replay observations `obs` (the update's augmentation)."""
        return augment_images(self.config, obs, key)

    # ---------------------------------------------------------------- one update
    def update_at(self, state: SACState, batch: dict, key, position: int | None):
        """One update; `position` is its place in a static block (`blocked_updates`) or None."""
        config = self.config
        m, losses = self.parts(state.action_size)
        step = state.step + 1
        keys = update_keys(key)
        batch = augment_batch(config, batch, keys["augment"])
        actor_due = due(step, config.actor_update_every, position)
        target_due = due(step, config.target_update_every, position)

        critic, critic_opt_state, aux, conv_features = self.critic_step(state, batch, keys["critic"])

        def actor_run(_):
            return actor_update(m, losses, state, critic, conv_features, keys["actor"])

        def actor_skip(_):
            zero = jnp.zeros(())
            return (state.actor, state.actor_opt_state, state.log_alpha, state.alpha_opt_state,
                    {k: zero for k in ACTOR_METRICS})

        actor, actor_opt_state, log_alpha, alpha_opt_state, actor_metrics = when(actor_due, actor_run, actor_skip)

        def target_run(_):
            return {"encoder": soft_update(state.critic_target["encoder"], critic["encoder"], config.encoder_tau),
                    "q": soft_update(state.critic_target["q"], critic["q"], config.critic_tau)}

        critic_target = when(target_due, target_run, lambda _: state.critic_target)
        new = state.replace(critic=critic, critic_target=critic_target, actor=actor, log_alpha=log_alpha,
                            critic_opt_state=critic_opt_state, actor_opt_state=actor_opt_state,
                            alpha_opt_state=alpha_opt_state, step=step)
        actor_ran = jnp.asarray(actor_due, jnp.float32)
        metrics = {**aux, **actor_metrics, "alpha": jnp.exp(log_alpha),
                   "counts": {k: actor_ran for k in ACTOR_METRICS}}
        return new, metrics

    def critic_step(self, state: SACState, batch: dict, key):
        """One critic optimiser step (SAC eq. 5; trains G_f): (critic, optimiser state, metrics,
        stop-gradient conv features of `obs` for the actor step)."""
        m, losses = self.parts(state.action_size)
        grads, aux = jax.grad(lambda p: losses.critic_loss(p, state.critic_target, state.actor, state.log_alpha,
                                                           batch, key), has_aux=True)(state.critic)
        conv_features = aux.pop("conv_features")
        updates, critic_opt_state = m.critic_opt.update(grads, state.critic_opt_state, state.critic)
        return optax.apply_updates(state.critic, updates), critic_opt_state, aux, conv_features


ACTOR_METRICS = ("actor_loss", "entropy", "alpha_loss")


def actor_update(m: SACModules, losses, state: SACState, critic, conv_features, key):
    """One actor step and one temperature step against `critic`'s head and Q heads, on the conv
    features of `obs` computed by the critic step (DrQ-v2's reuse; docs/DESIGN.md)."""
    (loss, aux), grads = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        state.actor, critic, state.log_alpha, conv_features, key)
    updates, actor_opt_state = m.actor_opt.update(grads, state.actor_opt_state, state.actor)
    actor = optax.apply_updates(state.actor, updates)
    a_loss, a_grad = jax.value_and_grad(losses.alpha_loss)(state.log_alpha, aux["log_prob"])
    a_updates, alpha_opt_state = m.alpha_opt.update(a_grad, state.alpha_opt_state, state.log_alpha)
    log_alpha = optax.apply_updates(state.log_alpha, a_updates)
    return actor, actor_opt_state, log_alpha, alpha_opt_state, {
        "actor_loss": loss, "entropy": aux["entropy"], "alpha_loss": a_loss}


def augment_images(config, obs, key):
    """With `augment='shift'` DrQ's random shift of a batch of images; otherwise the images."""
    if config.augment != "shift":
        return obs
    return random_shift(key, obs, config.shift_pad)


def augment_batch(config, batch: dict, key: jax.Array) -> dict:
    """The batch every loss of one update sees: with `augment='shift'`, DrQ's random shift of
    `obs` and, independently, of `next_obs`; otherwise the batch itself."""
    if config.augment != "shift":
        return batch
    k_obs, k_next = jax.random.split(key)
    return {**batch, "obs": random_shift(k_obs, batch["obs"], config.shift_pad),
            "next_obs": random_shift(k_next, batch["next_obs"], config.shift_pad)}
