"""CURL (Laskin et al. 2020; MishaLaskin/curl, `curl_sac.py`) as an `Agent`: SAC plus a
momentum-encoder bilinear contrastive loss, on random 84x84 crops of 100x100 renders.

One update, in the reference's order: the critic (soft Bellman residual, trains the encoder);
every `actor_update_every` updates the actor (its own Linear+LayerNorm head on the critic's
conv features, recomputed after the critic's step since the reference ties the actor's convs to
the critic's, and stop-gradient) and the temperature; every `target_update_every` the target
critic (Q heads tau 0.01, encoder tau 0.05); every `curl_update_every` the contrastive step:
anchors z_a = f_q(crop_1(obs)), positives z_pos = f_k(crop_2(obs)) from the momentum (target)
encoder, logits z_a W z_pos^T minus each row's max, cross-entropy with the positives on the
diagonal; the query encoder and W take Adam steps. As in the reference, where both its
`encoder_optimizer` and `cpc_optimizer` hold the query encoder (with equal moments, since they
see the same gradients), the encoder moves by two of those steps per contrastive update.
Acting centre-crops the 100x100 observation.

For CIBC (`agent.cibc`) G_f is the critic's encoder (convs and head).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cibc_jax.agent.contrastive import info_nce_logits, info_nce_loss
from cibc_jax.agent.protocol import BatchSpec, blocked_updates
from cibc_jax.agent.sac import compute_dtype, due, soft_update, when
from cibc_jax.config import CURLConfig
from cibc_jax.networks.curl import CURLActor, CURLEncoder, CURLQ, center_crop, random_crop

Params = Any


@dataclasses.dataclass(frozen=True)
class CURLModules:
    encoder: CURLEncoder
    q: CURLQ
    actor: CURLActor
    critic_opt: optax.GradientTransformation
    actor_opt: optax.GradientTransformation
    alpha_opt: optax.GradientTransformation
    encoder_opt: optax.GradientTransformation
    w_opt: optax.GradientTransformation


@functools.lru_cache(maxsize=None)
def curl_modules(config: CURLConfig, action_size: int) -> CURLModules:
    dtype = compute_dtype(config)
    return CURLModules(
        encoder=CURLEncoder(config.num_filters, config.num_conv_layers, config.feature_dim, dtype, config.conv_layout),
        q=CURLQ(config.hidden_dim, dtype),
        actor=CURLActor(action_size, config.feature_dim, config.hidden_dim, config.log_std_min, config.log_std_max,
                        dtype),
        critic_opt=optax.adam(config.critic_lr, b1=config.critic_beta1),
        actor_opt=optax.adam(config.actor_lr, b1=config.actor_beta1),
        alpha_opt=optax.adam(config.alpha_lr, b1=config.alpha_beta1),
        encoder_opt=optax.adam(config.encoder_lr), w_opt=optax.adam(config.encoder_lr))


class CURLState(struct.PyTreeNode):
    critic: Params          # {"encoder": {"convs", "head"}, "q"}
    critic_target: Params
    actor: Params           # {"head", "trunk0..2"}: its own head on the critic's conv features
    w: jax.Array            # the contrastive bilinear W
    log_alpha: jax.Array
    critic_opt_state: Any
    actor_opt_state: Any
    alpha_opt_state: Any
    encoder_opt_state: Any  # the contrastive step's Adam on the query encoder
    w_opt_state: Any
    step: jax.Array
    action_size: int = struct.field(pytree_node=False)


class CURLPolicy(struct.PyTreeNode):
    convs: Params
    actor: Params
    action_size: int = struct.field(pytree_node=False)


def squashed_sample(key, mean, log_std):
    """The reference's `Actor.forward`: pi = tanh(mu + eps std), its log-probability with CURL's
    squash correction -sum log(relu(1 - pi^2) + 1e-6)."""
    noise = jax.random.normal(key, mean.shape)
    pre = mean + noise * jnp.exp(log_std)
    log_prob = jnp.sum(-0.5 * noise ** 2 - log_std, -1) - 0.5 * jnp.log(2 * jnp.pi) * mean.shape[-1]
    pi = jnp.tanh(pre)
    log_prob -= jnp.sum(jnp.log(jax.nn.relu(1 - pi ** 2) + 1e-6), -1)
    return pi, log_prob


@dataclasses.dataclass(frozen=True)
class CURL:
    """CURL (see the module docstring); the `Agent` protocol and CIBC's encoder hooks."""

    config: CURLConfig = CURLConfig()

    @property
    def batch_spec(self) -> BatchSpec:
        return BatchSpec(keys=("obs", "next_obs", "action", "reward", "terminal"), n_step=1,
                         discount=self.config.discount)

    @property
    def update_block(self) -> int:
        c = self.config
        return math.lcm(c.actor_update_every, c.target_update_every, c.curl_update_every)

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    @property
    def compute_dtype(self):
        return compute_dtype(self.config)

    def modules(self, action_size: int) -> CURLModules:
        return curl_modules(self.config, action_size)

    # ---------------------------------------------------------------- the Agent protocol
    def init(self, key, obs_shape, action_size) -> CURLState:
        if len(obs_shape) != 3:
            raise ValueError(f"obs_shape must be (height, width, channels), got {obs_shape}")
        size = self.config.image_size
        if min(obs_shape[:2]) < size:
            raise ValueError(f"CURL crops {size}x{size} windows; observations of {obs_shape[:2]} are smaller")
        m = self.modules(int(action_size))
        k_enc, k_q, k_actor, k_w = jax.random.split(key, 4)
        image = jnp.zeros((1, size, size, obs_shape[2]), jnp.uint8)
        encoder = m.encoder.init(k_enc, image)["params"]
        z = jnp.zeros((1, self.config.feature_dim))
        h = m.encoder.apply({"params": encoder}, image, method=CURLEncoder.conv_features)
        critic = {"encoder": encoder, "q": m.q.init(k_q, z, jnp.zeros((1, action_size)))["params"]}
        actor = m.actor.init(k_actor, h)["params"]
        w = jax.random.uniform(k_w, (self.config.feature_dim, self.config.feature_dim))  # torch.rand
        log_alpha = jnp.log(jnp.asarray(self.config.init_temperature, jnp.float32))
        return CURLState(critic=critic, critic_target=jax.tree.map(jnp.copy, critic), actor=actor, w=w,
                         log_alpha=log_alpha, critic_opt_state=m.critic_opt.init(critic),
                         actor_opt_state=m.actor_opt.init(actor), alpha_opt_state=m.alpha_opt.init(log_alpha),
                         encoder_opt_state=m.encoder_opt.init(encoder), w_opt_state=m.w_opt.init(w),
                         step=jnp.zeros((), jnp.int32), action_size=int(action_size))

    def policy_params(self, state: CURLState) -> CURLPolicy:
        return CURLPolicy(convs=state.critic["encoder"]["convs"], actor=state.actor, action_size=state.action_size)

    def policy_features(self, policy: CURLPolicy, obs) -> jax.Array:
        """The critic's flat conv features of the centre crop of uint8 `obs` (what acting reads)."""
        m = self.modules(policy.action_size)
        obs = center_crop(obs, self.config.image_size)
        return m.encoder.apply({"params": {"convs": policy.convs}}, obs,
                               method=CURLEncoder.conv_features).astype(jnp.float32)

    def probe_layers(self, state: CURLState, obs) -> dict:
        """The layers the style-bias probe reads of the centre crop of uint8 `obs`, float32 (B, D)
        each: the critic's conv features (what acting reads), its projection (G_f: convs, Linear,
        LayerNorm; what the Q heads and CURL's contrastive loss read), the mean action and both Q."""
        m = self.modules(state.action_size)
        obs = center_crop(obs, self.config.image_size)
        encoder = state.critic["encoder"]
        conv = m.encoder.apply({"params": {"convs": encoder["convs"]}}, obs, method=CURLEncoder.conv_features)
        projection = m.encoder.apply({"params": encoder}, obs)
        mean, _ = m.actor.apply({"params": state.actor}, conv)
        action = jnp.tanh(mean)
        q1, q2 = m.q.apply({"params": state.critic["q"]}, projection, action)
        return {name: x.astype(jnp.float32) for name, x in
                (("conv", conv), ("representation", projection), ("action", action), ("q", jnp.stack([q1, q2], -1)))}

    def act(self, policy: CURLPolicy, obs, key, deterministic: bool = False):
        m = self.modules(policy.action_size)
        obs = center_crop(obs, self.config.image_size)
        h = m.encoder.apply({"params": {"convs": policy.convs}}, obs, method=CURLEncoder.conv_features)
        mean, log_std = m.actor.apply({"params": policy.actor}, h)
        if deterministic:
            return jnp.tanh(mean)
        return squashed_sample(key, mean, log_std)[0]

    def update(self, state: CURLState, batch: dict, key):
        return self.update_at(state, batch, key, None)

    def update_many(self, state: CURLState, batches: dict, keys):
        return blocked_updates(self.update_at, self.update_block, state, batches, keys)

    def shared_axes(self, state: CURLState):
        return jax.tree.map(lambda _: 0, state).replace(step=None)

    # ---------------------------------------------------------------- what CIBC needs of a base
    def features(self, encoder_params, images, action_size: int = 1):
        """G_f: the critic's encoder (convs, Linear, LayerNorm), (..., feature_dim)."""
        return self.modules(action_size).encoder.apply({"params": encoder_params}, images)

    def encoder_params(self, state: CURLState):
        return state.critic["encoder"]

    def with_encoder_params(self, state: CURLState, params) -> CURLState:
        return state.replace(critic={**state.critic, "encoder": params})

    def encoder_view(self, obs, key):
        """A random crop of each replay observation, as the critic sees them."""
        return random_crop(key, obs, self.config.image_size)

    # ---------------------------------------------------------------- one update
    def update_at(self, state: CURLState, batch: dict, key, position):
        c, m = self.config, self.modules(state.action_size)
        step = state.step + 1
        k_obs, k_next, k_pos, k_critic, k_actor = jax.random.split(key, 5)
        actor_due, target_due, curl_due = (due(step, c.actor_update_every, position),
                                           due(step, c.target_update_every, position),
                                           due(step, c.curl_update_every, position))
        size = c.image_size
        obs = random_crop(k_obs, batch["obs"], size)           # also the contrastive anchors
        next_obs = random_crop(k_next, batch["next_obs"], size)
        positives = random_crop(k_pos, batch["obs"], size)
        encode = lambda p, x: m.encoder.apply({"params": p}, x)  # noqa: E731
        convs_of = lambda p, x: m.encoder.apply({"params": p}, x, method=CURLEncoder.conv_features)  # noqa: E731
        head_of = lambda p, h: m.encoder.apply({"params": p}, h, method=lambda mod, hh: mod.head(hh))  # noqa: E731
        alpha = jnp.exp(state.log_alpha)

        def critic_loss(critic):
            h = convs_of(critic["encoder"], obs)
            z = head_of(critic["encoder"], h)
            next_h = jax.lax.stop_gradient(convs_of(critic["encoder"], next_obs))
            next_mean, next_log_std = m.actor.apply({"params": state.actor}, next_h)
            next_action, next_log_prob = squashed_sample(k_critic, next_mean, next_log_std)
            tq1, tq2 = m.q.apply({"params": state.critic_target["q"]}, encode(state.critic_target["encoder"], next_obs),
                                 next_action)
            target_v = jnp.minimum(tq1, tq2) - alpha * next_log_prob
            target = jax.lax.stop_gradient(batch["reward"] + (1.0 - batch["terminal"]) * c.discount * target_v)
            q1, q2 = m.q.apply({"params": critic["q"]}, z, batch["action"])
            loss = jnp.mean((q1 - target) ** 2) + jnp.mean((q2 - target) ** 2)
            return loss, {"critic_loss": loss, "q_mean": jnp.mean(q1), "target_q": jnp.mean(target)}

        grads, aux = jax.grad(critic_loss, has_aux=True)(state.critic)
        updates, critic_opt_state = m.critic_opt.update(grads, state.critic_opt_state, state.critic)
        critic = optax.apply_updates(state.critic, updates)

        def actor_run(_):
            # The actor's convs are the critic's (tied in the reference), read after the critic's step.
            h = jax.lax.stop_gradient(convs_of(critic["encoder"], obs))

            def loss_fn(actor_params, log_alpha):
                mean, log_std = m.actor.apply({"params": actor_params}, h)
                pi, log_prob = squashed_sample(k_actor, mean, log_std)
                q1, q2 = m.q.apply({"params": critic["q"]}, head_of(critic["encoder"], h), pi)
                loss = jnp.mean(jnp.exp(jax.lax.stop_gradient(log_alpha)) * log_prob - jnp.minimum(q1, q2))
                entropy = 0.5 * log_std.shape[-1] * (1.0 + jnp.log(2 * jnp.pi)) + jnp.sum(log_std, -1)
                return loss, (log_prob, jnp.mean(entropy))

            (loss, (log_prob, entropy)), a_grads = jax.value_and_grad(loss_fn, has_aux=True)(state.actor,
                                                                                              state.log_alpha)
            a_updates, actor_opt_state = m.actor_opt.update(a_grads, state.actor_opt_state, state.actor)
            actor = optax.apply_updates(state.actor, a_updates)
            alpha_loss, g = jax.value_and_grad(lambda la: jnp.mean(jnp.exp(la) * jax.lax.stop_gradient(
                -log_prob + state.action_size)))(state.log_alpha)  # target entropy -|A|
            al_updates, alpha_opt_state = m.alpha_opt.update(g, state.alpha_opt_state, state.log_alpha)
            return (actor, actor_opt_state, optax.apply_updates(state.log_alpha, al_updates), alpha_opt_state,
                    {"actor_loss": loss, "entropy": entropy, "alpha_loss": alpha_loss})

        def actor_skip(_):
            zero = jnp.zeros(())
            return (state.actor, state.actor_opt_state, state.log_alpha, state.alpha_opt_state,
                    {"actor_loss": zero, "entropy": zero, "alpha_loss": zero})

        actor, actor_opt_state, log_alpha, alpha_opt_state, actor_metrics = when(actor_due, actor_run, actor_skip)

        def target_run(_):
            return {"encoder": soft_update(state.critic_target["encoder"], critic["encoder"], c.encoder_tau),
                    "q": soft_update(state.critic_target["q"], critic["q"], c.critic_tau)}

        critic_target = when(target_due, target_run, lambda _: state.critic_target)

        def curl_run(_):
            z_pos = jax.lax.stop_gradient(encode(critic_target["encoder"], positives))

            def loss_fn(params):
                # CURL's compute_logits (z_a W z_pos^T, each row's max off) and its cross-entropy.
                return info_nce_loss(info_nce_logits(encode(params["encoder"], obs), z_pos, params["w"]))

            loss, g = jax.value_and_grad(loss_fn)({"encoder": critic["encoder"], "w": state.w})
            e_updates, encoder_opt_state = m.encoder_opt.update(g["encoder"], state.encoder_opt_state,
                                                                critic["encoder"])
            # Two equal steps: the reference's encoder_optimizer and cpc_optimizer both hold the encoder.
            encoder = jax.tree.map(lambda p, u: p + 2 * u, critic["encoder"], e_updates)
            w_updates, w_opt_state = m.w_opt.update(g["w"], state.w_opt_state, state.w)
            return encoder, encoder_opt_state, optax.apply_updates(state.w, w_updates), w_opt_state, loss

        def curl_skip(_):
            return critic["encoder"], state.encoder_opt_state, state.w, state.w_opt_state, jnp.zeros(())

        encoder, encoder_opt_state, w, w_opt_state, curl_loss = when(curl_due, curl_run, curl_skip)
        new = state.replace(critic={**critic, "encoder": encoder}, critic_target=critic_target, actor=actor, w=w,
                            log_alpha=log_alpha, critic_opt_state=critic_opt_state, actor_opt_state=actor_opt_state,
                            alpha_opt_state=alpha_opt_state, encoder_opt_state=encoder_opt_state,
                            w_opt_state=w_opt_state, step=step)
        actor_ran, curl_ran = jnp.asarray(actor_due, jnp.float32), jnp.asarray(curl_due, jnp.float32)
        metrics = {**aux, **actor_metrics, "alpha": jnp.exp(log_alpha), "curl_loss": curl_loss,
                   "counts": {"actor_loss": actor_ran, "entropy": actor_ran, "alpha_loss": actor_ran,
                              "curl_loss": curl_ran}}
        return new, metrics

