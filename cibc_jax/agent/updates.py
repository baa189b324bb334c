"""The single jitted update step (Algorithm 1), `act`, and seed-vmapping."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax

from cibc_jax.agent.augment import random_shift
from cibc_jax.agent.contrastive import info_nce_loss
from cibc_jax.agent.losses import make_losses, to_unit
from cibc_jax.agent.state import AgentState
from cibc_jax.networks.actor_critic import sample_tanh_gaussian


def _due(step: jax.Array, every: int) -> jax.Array:
    return (step % every) == 0


def _soft_update(target, online, tau: float):
    return jax.tree.map(lambda t, o: (1 - tau) * t + tau * o, target, online)


def critic_grads(state: AgentState, batch: dict, key: jax.Array, with_adversary: bool):
    """Gradients of the critic loss (+ L_total of eq. 15 when `with_adversary`) w.r.t. `state.critic`."""
    losses = make_losses(state.config, state.modules, state.action_size)
    k_critic, k_adv = jax.random.split(key)

    def objective(critic_params):
        loss, metrics = losses.critic_loss(critic_params, state.critic_target, state.actor,
                                           state.log_alpha, batch, k_critic)
        if with_adversary:
            adv, adv_metrics = losses.adversarial_loss(critic_params, state.style, state.content,
                                                       batch["obs"], k_adv)
            loss, metrics = loss + adv, {**metrics, **adv_metrics}
        return loss, metrics

    return jax.grad(objective, has_aux=True)(state.critic)


def critic_update(state: AgentState, batch: dict, key: jax.Array, with_adversary: bool):
    """One critic optimiser step: (critic params, optimiser state, metrics)."""
    grads, metrics = critic_grads(state, batch, key, with_adversary)
    updates, opt_state = state.modules.critic_opt.update(grads, state.critic_opt_state, state.critic)
    return optax.apply_updates(state.critic, updates), opt_state, metrics


def actor_update(state: AgentState, critic, obs: jax.Array, key: jax.Array):
    """One actor step and one temperature step against `critic`."""
    m = state.modules
    losses = make_losses(state.config, m, state.action_size)
    (loss, aux), grads = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        state.actor, critic, state.log_alpha, obs, key)
    updates, actor_opt_state = m.actor_opt.update(grads, state.actor_opt_state, state.actor)
    actor = optax.apply_updates(state.actor, updates)
    a_loss, a_grad = jax.value_and_grad(losses.alpha_loss)(state.log_alpha, aux["log_prob"])
    a_updates, alpha_opt_state = m.alpha_opt.update(a_grad, state.alpha_opt_state, state.log_alpha)
    log_alpha = optax.apply_updates(state.log_alpha, a_updates)
    return actor, actor_opt_state, log_alpha, alpha_opt_state, {
        "actor_loss": loss, "entropy": aux["entropy"], "alpha_loss": a_loss}


def style_loss(state: AgentState, style_params, encoder, w_style, images, key) -> jax.Array:
    """The style InfoNCE (eq. 9) as a function of G_fs."""
    losses = make_losses(state.config, state.modules, state.action_size)
    return info_nce_loss(losses.style_logits(encoder, w_style, style_params, images, key))


def content_loss(state: AgentState, content_params, encoder, images, key) -> jax.Array:
    """The content InfoNCE (eq. 12) as a function of G_fc and W_c."""
    losses = make_losses(state.config, state.modules, state.action_size)
    return info_nce_loss(losses.content_logits(encoder, content_params, images, key))


def style_update(state: AgentState, encoder, w_style, images, key):
    """Gradient *ascent* on the style InfoNCE: theta_s <- theta_s + lambda_s grad L_style."""
    loss, grads = jax.value_and_grad(lambda p: style_loss(state, p, encoder, w_style, images, key))(state.style)
    grads = jax.tree.map(jnp.negative, grads)
    updates, opt_state = state.modules.style_opt.update(grads, state.style_opt_state, state.style)
    return optax.apply_updates(state.style, updates), opt_state, loss


def content_update(state: AgentState, encoder, images, key):
    """Gradient descent of G_fc and W_c on the content InfoNCE."""
    loss, grads = jax.value_and_grad(lambda p: content_loss(state, p, encoder, images, key))(state.content)
    updates, opt_state = state.modules.content_opt.update(grads, state.content_opt_state, state.content)
    return optax.apply_updates(state.content, updates), opt_state, loss


def update(state: AgentState, batch: dict, key: jax.Array) -> tuple[AgentState, dict]:
    """One CIBC update (Algorithm 1) on a replay batch.

    Every step: the critic (SAC), which trains G_f; its loss gains the encoder
    adversarial term L_total (eq. 15) every `encoder_adv_every` steps. Every
    `actor_update_every` steps: actor and temperature; every `target_update_every`:
    the target critic (tau 0.01, encoder tau 0.05). Every `transfer_every` steps: one
    gradient-ascent step of G_fs on the style InfoNCE (eq. 9) and one descent step of
    G_fc (and W_c) on the content InfoNCE (eq. 12).

    Scheduled parts sit under `lax.cond` on `state.step`; keep `step` unbatched when
    vmapping over seeds (`vmap_seeds`) so those conds stay conds and skip their work.
    """
    config = state.config
    step = state.step + 1
    k_aug, k_critic, k_actor, k_style, k_content = jax.random.split(key, 5)
    if config.augment == "shift":
        ka, kb = jax.random.split(k_aug)
        batch = {**batch, "obs": random_shift(ka, batch["obs"], config.shift_pad),
                 "next_obs": random_shift(kb, batch["next_obs"], config.shift_pad)}

    # ---- critic, with the encoder adversarial loss every T_e steps -------------------------
    if config.transfer:
        adv_keys = ["adv_total"] + (["adv_style"] if config.style else []) + (
            ["adv_content"] if config.content else [])

        def plain(_):
            params, opt_state, metrics = critic_update(state, batch, k_critic, False)
            return params, opt_state, {**metrics, **{k: jnp.zeros(()) for k in adv_keys}}

        critic, critic_opt_state, metrics = jax.lax.cond(
            _due(step, config.encoder_adv_every),
            lambda _: critic_update(state, batch, k_critic, True), plain, None)
    else:
        critic, critic_opt_state, metrics = critic_update(state, batch, k_critic, False)

    # ---- actor and temperature ---------------------------------------------------------------
    def actor_skip(_):
        zero = jnp.zeros(())
        return (state.actor, state.actor_opt_state, state.log_alpha, state.alpha_opt_state,
                {"actor_loss": zero, "entropy": zero, "alpha_loss": zero})

    actor, actor_opt_state, log_alpha, alpha_opt_state, actor_metrics = jax.lax.cond(
        _due(step, config.actor_update_every),
        lambda _: actor_update(state, critic, batch["obs"], k_actor), actor_skip, None)

    # ---- target critic -------------------------------------------------------------------------
    def target_step(_):
        return {"encoder": _soft_update(state.critic_target["encoder"], critic["encoder"], config.encoder_tau),
                "q": _soft_update(state.critic_target["q"], critic["q"], config.critic_tau)}

    critic_target = jax.lax.cond(_due(step, config.target_update_every), target_step,
                                 lambda _: state.critic_target, None)

    # ---- transfer networks every T_s steps -----------------------------------------------------
    new_state = state.replace(critic=critic, critic_target=critic_target, actor=actor,
                              log_alpha=log_alpha, critic_opt_state=critic_opt_state,
                              actor_opt_state=actor_opt_state, alpha_opt_state=alpha_opt_state,
                              step=step)
    transfer_metrics = {}
    if config.transfer:
        images = to_unit(batch["obs"])
        encoder = jax.lax.stop_gradient(critic["encoder"])

        def transfer_step(s):
            tm = {}
            if config.style:
                style, opt, tm["style_infonce"] = style_update(
                    s, encoder, jax.lax.stop_gradient(critic["w_style"]), images, k_style)
                s = s.replace(style=style, style_opt_state=opt)
            if config.content:
                content, opt, tm["content_infonce"] = content_update(s, encoder, images, k_content)
                s = s.replace(content=content, content_opt_state=opt)
            return s, tm

        def transfer_skip(s):
            names = (["style_infonce"] if config.style else []) + (["content_infonce"] if config.content else [])
            return s, {k: jnp.zeros(()) for k in names}

        new_state, transfer_metrics = jax.lax.cond(
            _due(step, config.transfer_every), transfer_step, transfer_skip, new_state)

    metrics = {**metrics, **actor_metrics, **transfer_metrics, "alpha": jnp.exp(log_alpha)}
    return new_state, metrics


def act(state: AgentState, obs: jax.Array, key: jax.Array, deterministic: bool = False) -> jax.Array:
    """Actions in [-1, 1] for uint8 observations (H, W, C) or a batch (..., H, W, C)."""
    m = state.modules
    features = m.encoder.apply({"params": state.critic["encoder"]}, to_unit(obs))
    mean, log_std = m.actor.apply({"params": state.actor}, features)
    if deterministic:
        return jnp.tanh(mean)
    return sample_tanh_gaussian(key, mean, log_std)[0]


def seed_axes(state: AgentState) -> AgentState:
    """`in_axes`/`out_axes` for an AgentState batched over seeds with an unbatched step."""
    return jax.tree.map(lambda _: 0, state).replace(step=None)


def vmap_seeds(fn=update):
    """`fn(state, batch, key)` vmapped over seeds: every leaf batched except `state.step`.

    Seeds update in lockstep, so the schedule's conds see one unbatched counter and
    skip unscheduled work instead of turning into selects.
    """
    @functools.wraps(fn)
    def wrapped(states, batches, keys):
        axes = seed_axes(states)
        return jax.vmap(fn, in_axes=(axes, 0, 0), out_axes=(axes, 0))(states, batches, keys)
    return wrapped


def _check_loop(kind: str) -> None:
    if kind not in ("vmap", "map"):
        raise ValueError(f"seed loop must be 'vmap' or 'map', got {kind!r}")


def _steps_per_seed(states: AgentState, seeds: int) -> AgentState:
    """The shared counter `step` broadcast to one per seed, for a `lax.map` over seeds."""
    return states.replace(step=jnp.broadcast_to(states.step, (seeds,)))


def map_seeds(fn=update):
    """`fn(state, batch, key)` run seed after seed with `lax.map`; same contract as `vmap_seeds`.

    Under `vmap` every conv of a seed-batched network becomes one grouped convolution
    (`feature_group_count` = seeds), whose gradient kernels are much slower on GPUs than
    `seeds` ordinary ones. `lax.map` keeps each seed's update exactly the single-seed
    program; the shared counter `step` is broadcast in and taken back out.
    """
    @functools.wraps(fn)
    def wrapped(states, batches, keys):
        new, out = jax.lax.map(lambda xs: fn(*xs), (_steps_per_seed(states, keys.shape[0]), batches, keys))
        return new.replace(step=new.step[0]), out
    return wrapped


def seed_loop(kind: str, fn=update):
    """`vmap_seeds(fn)` or `map_seeds(fn)` by name ('vmap' | 'map')."""
    _check_loop(kind)
    return vmap_seeds(fn) if kind == "vmap" else map_seeds(fn)


def act_seeds(kind: str = "map", deterministic: bool = False):
    """`act` over seeds: `(states, obs (S, ..., H, W, C), keys (S,)) -> actions (S, ..., A)`."""
    _check_loop(kind)

    def one(state, obs, key):
        return act(state, obs, key, deterministic)

    def wrapped(states, obs, keys):
        if kind == "vmap":
            return jax.vmap(one, in_axes=(seed_axes(states), 0, 0))(states, obs, keys)
        return jax.lax.map(lambda xs: one(*xs), (_steps_per_seed(states, keys.shape[0]), obs, keys))
    return wrapped
