"""DrQ-v2 (Yarats et al. 2021; facebookresearch/drqv2, `drqv2.py`) as an `Agent`.

DDPG with a clipped double Q, n-step returns and DrQ's random shift. One update (the reference
runs one every 2 agent steps: `updates_per_step` 0.5 in its defaults): both `obs` and `next_obs`
are randomly shifted (pad 4, replicate padding); the encoder and critic minimise the double-Q
Bellman residual against the target critic at a next action drawn from the truncated normal
policy (noise clipped at `std_clip`); the actor maximises min(Q1, Q2) of its clipped sample on the
stop-gradient features; the target critic (trunk and Q heads) moves by tau = 0.01. The policy's
std follows the linear schedule `std_start -> std_end` over `std_steps` agent steps, read off
`batch["agent_steps"]` (which the loop provides).

For CIBC (`agent.cibc`) its feature extractor G_f is the encoder followed by the critic's trunk:
the 50-dimensional features the critic learns from.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cibc_jax.agent.augment import random_shift
from cibc_jax.agent.protocol import BatchSpec, scan_updates
from cibc_jax.agent.sac import compute_dtype, soft_update
from cibc_jax.config import DrQV2Config
from cibc_jax.networks.drqv2 import DrQActor, DrQCritic, DrQEncoder

Params = Any
EPS = 1e-6  # the reference's TruncatedNormal keeps samples in [-1 + eps, 1 - eps]


@dataclasses.dataclass(frozen=True)
class DrQV2Modules:
    encoder: DrQEncoder
    actor: DrQActor
    critic: DrQCritic
    opt: optax.GradientTransformation  # the reference's three Adams share one learning rate


@functools.lru_cache(maxsize=None)
def drqv2_modules(config: DrQV2Config, action_size: int) -> DrQV2Modules:
    dtype = compute_dtype(config)
    return DrQV2Modules(encoder=DrQEncoder(config.num_filters, dtype, config.conv_layout),
                        actor=DrQActor(action_size, config.feature_dim, config.hidden_dim, dtype),
                        critic=DrQCritic(config.feature_dim, config.hidden_dim, dtype),
                        opt=optax.adam(config.lr))


class DrQV2State(struct.PyTreeNode):
    encoder: Params
    actor: Params
    critic: Params          # {"trunk", "q1", "q2"}
    critic_target: Params
    encoder_opt_state: Any
    actor_opt_state: Any
    critic_opt_state: Any
    agent_steps: jax.Array  # the agent steps taken when the newest batch was drawn (the std schedule)
    step: jax.Array         # updates done
    action_size: int = struct.field(pytree_node=False)


class DrQV2Policy(struct.PyTreeNode):
    encoder: Params
    actor: Params
    agent_steps: jax.Array
    action_size: int = struct.field(pytree_node=False)


def std_schedule(config: DrQV2Config, agent_steps) -> jax.Array:
    """The reference's `linear(start, end, duration)`: start -> end over `std_steps` agent steps, then end."""
    mix = jnp.clip(jnp.asarray(agent_steps, jnp.float32) / config.std_steps, 0.0, 1.0)
    return (1.0 - mix) * config.std_start + mix * config.std_end


def truncated_sample(key, mean, std, clip: float | None):
    """The reference's `TruncatedNormal.sample(clip)`: mean + N(0, std) noise (clipped to +-clip when
    given), then the value clamped to [-1 + eps, 1 - eps] with a straight-through gradient."""
    noise = std * jax.random.normal(key, mean.shape)
    if clip is not None:
        noise = jnp.clip(noise, -clip, clip)
    x = mean + noise
    return x + jax.lax.stop_gradient(jnp.clip(x, -1.0 + EPS, 1.0 - EPS) - x)


def normal_log_prob(x, mean, std):
    return -((x - mean) ** 2) / (2 * std ** 2) - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi)


@dataclasses.dataclass(frozen=True)
class DrQV2:
    """DrQ-v2 (see the module docstring); the `Agent` protocol and CIBC's encoder hooks."""

    config: DrQV2Config = DrQV2Config()

    @property
    def batch_spec(self) -> BatchSpec:
        return BatchSpec(keys=("obs", "next_obs", "action", "reward", "discount", "agent_steps"),
                         n_step=self.config.n_step, discount=self.config.discount)

    @property
    def update_block(self) -> int:
        return 1  # every part runs in every update

    @property
    def feature_dim(self) -> int:
        return self.config.feature_dim

    @property
    def compute_dtype(self):
        return compute_dtype(self.config)

    def modules(self, action_size: int) -> DrQV2Modules:
        return drqv2_modules(self.config, action_size)

    # ---------------------------------------------------------------- the Agent protocol
    def init(self, key, obs_shape, action_size) -> DrQV2State:
        if len(obs_shape) != 3:
            raise ValueError(f"obs_shape must be (height, width, channels), got {obs_shape}")
        m = self.modules(int(action_size))
        k_enc, k_actor, k_critic = jax.random.split(key, 3)
        image = jnp.zeros((1,) + tuple(obs_shape), jnp.uint8)
        encoder = m.encoder.init(k_enc, image)["params"]
        h = jnp.zeros((1, m.encoder.apply({"params": encoder}, image).shape[-1]))
        actor = m.actor.init(k_actor, h)["params"]
        critic = m.critic.init(k_critic, h, jnp.zeros((1, action_size)))["params"]
        return DrQV2State(encoder=encoder, actor=actor, critic=critic, critic_target=jax.tree.map(jnp.copy, critic),
                          encoder_opt_state=m.opt.init(encoder), actor_opt_state=m.opt.init(actor),
                          critic_opt_state=m.opt.init(critic), agent_steps=jnp.zeros((), jnp.int32),
                          step=jnp.zeros((), jnp.int32), action_size=int(action_size))

    def policy_params(self, state: DrQV2State) -> DrQV2Policy:
        return DrQV2Policy(encoder=state.encoder, actor=state.actor, agent_steps=state.agent_steps,
                           action_size=state.action_size)

    def policy_features(self, policy: DrQV2Policy, obs) -> jax.Array:
        """The encoder's flat conv features of uint8 `obs`: what the actor's and critic's trunks read."""
        m = self.modules(policy.action_size)
        return m.encoder.apply({"params": policy.encoder}, obs).astype(jnp.float32)

    def probe_layers(self, state: DrQV2State, obs) -> dict:
        """The layers the style-bias probe reads of uint8 `obs`, float32 (B, D) each: the encoder's conv
        features, the critic's trunk (G_f: what the Q heads read), the policy's mean action and both Q."""
        m = self.modules(state.action_size)
        conv = m.encoder.apply({"params": state.encoder}, obs)
        trunk = m.critic.apply({"params": {"trunk": state.critic["trunk"]}}, conv, method=DrQCritic.features)
        action = m.actor.apply({"params": state.actor}, conv)
        q1, q2 = m.critic.apply({"params": state.critic}, conv, action)
        return {name: x.astype(jnp.float32) for name, x in
                (("conv", conv), ("representation", trunk), ("action", action), ("q", jnp.stack([q1, q2], -1)))}

    def act(self, policy: DrQV2Policy, obs, key, deterministic: bool = False):
        m = self.modules(policy.action_size)
        mean = m.actor.apply({"params": policy.actor}, m.encoder.apply({"params": policy.encoder}, obs))
        if deterministic:
            return mean
        return truncated_sample(key, mean, std_schedule(self.config, policy.agent_steps), None)

    def update(self, state: DrQV2State, batch: dict, key):
        config, m = self.config, self.modules(state.action_size)
        k_obs, k_next, k_target, k_actor = jax.random.split(key, 4)
        agent_steps = jnp.asarray(batch["agent_steps"], jnp.int32).reshape(())
        std = std_schedule(config, agent_steps)
        obs = random_shift(k_obs, batch["obs"], config.shift_pad)
        next_obs = random_shift(k_next, batch["next_obs"], config.shift_pad)

        def critic_loss(params):
            h = m.encoder.apply({"params": params["encoder"]}, obs)
            next_h = jax.lax.stop_gradient(m.encoder.apply({"params": params["encoder"]}, next_obs))
            next_mean = m.actor.apply({"params": state.actor}, next_h)
            next_action = truncated_sample(k_target, next_mean, std, config.std_clip)
            tq1, tq2 = m.critic.apply({"params": state.critic_target}, next_h, next_action)
            target = jax.lax.stop_gradient(batch["reward"] + batch["discount"] * jnp.minimum(tq1, tq2))
            q1, q2 = m.critic.apply({"params": params["critic"]}, h, batch["action"])
            loss = jnp.mean((q1 - target) ** 2) + jnp.mean((q2 - target) ** 2)
            return loss, {"critic_loss": loss, "q_mean": jnp.mean(q1), "target_q": jnp.mean(target),
                          "h": jax.lax.stop_gradient(h)}

        grads, aux = jax.grad(critic_loss, has_aux=True)({"encoder": state.encoder, "critic": state.critic})
        h = aux.pop("h")
        enc_updates, encoder_opt_state = m.opt.update(grads["encoder"], state.encoder_opt_state, state.encoder)
        critic_updates, critic_opt_state = m.opt.update(grads["critic"], state.critic_opt_state, state.critic)
        encoder = optax.apply_updates(state.encoder, enc_updates)
        critic = optax.apply_updates(state.critic, critic_updates)

        def actor_loss(actor_params):
            mean = m.actor.apply({"params": actor_params}, h)  # h: the stop-gradient features of obs
            action = truncated_sample(k_actor, mean, std, config.std_clip)
            q1, q2 = m.critic.apply({"params": critic}, h, action)
            log_prob = jnp.sum(normal_log_prob(action, mean, std), -1)
            return -jnp.mean(jnp.minimum(q1, q2)), {"actor_logprob": jnp.mean(log_prob)}

        (a_loss, a_aux), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(state.actor)
        a_updates, actor_opt_state = m.opt.update(a_grads, state.actor_opt_state, state.actor)
        actor = optax.apply_updates(state.actor, a_updates)
        critic_target = soft_update(state.critic_target, critic, config.critic_tau)
        entropy = state.action_size * (0.5 + 0.5 * jnp.log(2 * jnp.pi) + jnp.log(std))
        new = state.replace(encoder=encoder, actor=actor, critic=critic, critic_target=critic_target,
                            encoder_opt_state=encoder_opt_state, actor_opt_state=actor_opt_state,
                            critic_opt_state=critic_opt_state, agent_steps=agent_steps, step=state.step + 1)
        return new, {**aux, "actor_loss": a_loss, **a_aux, "actor_entropy": entropy, "std": std}

    def update_at(self, state: DrQV2State, batch: dict, key, position):
        """One update (every part runs in every update: `position` changes nothing)."""
        return self.update(state, batch, key)

    def update_many(self, state: DrQV2State, batches: dict, keys):
        return scan_updates(self.update, state, batches, keys)

    def shared_axes(self, state: DrQV2State):
        # The counters are the same for every seed (they update in lockstep).
        return jax.tree.map(lambda _: 0, state).replace(step=None, agent_steps=None)

    # ---------------------------------------------------------------- what CIBC needs of a base
    def features(self, encoder_params, images, action_size: int = 1):
        """G_f: the encoder, then the critic's trunk (Linear -> LayerNorm -> tanh), (..., feature_dim)."""
        m = self.modules(action_size)
        h = m.encoder.apply({"params": encoder_params["encoder"]}, images)
        return m.critic.apply({"params": {"trunk": encoder_params["trunk"]}}, h, method=DrQCritic.features)

    def encoder_params(self, state: DrQV2State):
        return {"encoder": state.encoder, "trunk": state.critic["trunk"]}

    def with_encoder_params(self, state: DrQV2State, params) -> DrQV2State:
        return state.replace(encoder=params["encoder"], critic={**state.critic, "trunk": params["trunk"]})

    def encoder_view(self, obs, key):
        return random_shift(key, obs, self.config.shift_pad)
