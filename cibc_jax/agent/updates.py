"""The single jitted update step (Algorithm 1) and `act`. Seeds: `cibc_jax.seeds`."""
from __future__ import annotations

import math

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
    """Gradients of the critic loss (+ L_total of eq. 15 when `with_adversary`) w.r.t. `state.critic`,
    the metrics, and the online features of `obs` (stop-gradient, for the actor step)."""
    losses = make_losses(state.config, state.modules, state.action_size)
    k_critic, k_adv = jax.random.split(key)

    def objective(critic_params):
        loss, aux = losses.critic_loss(critic_params, state.critic_target, state.actor,
                                       state.log_alpha, batch, k_critic)
        if with_adversary:
            adv, adv_metrics = losses.adversarial_loss(critic_params, state.style, state.content,
                                                       batch["obs"], k_adv)
            loss, aux = loss + adv, {**aux, **adv_metrics}
        return loss, aux

    grads, aux = jax.grad(objective, has_aux=True)(state.critic)
    features = aux.pop("features")
    return grads, aux, features


def critic_update(state: AgentState, batch: dict, key: jax.Array, with_adversary: bool):
    """One critic optimiser step: (critic params, optimiser state, metrics, features of `obs`)."""
    grads, metrics, features = critic_grads(state, batch, key, with_adversary)
    updates, opt_state = state.modules.critic_opt.update(grads, state.critic_opt_state, state.critic)
    return optax.apply_updates(state.critic, updates), opt_state, metrics, features


def actor_update(state: AgentState, critic, features: jax.Array, key: jax.Array):
    """One actor step and one temperature step against `critic`'s Q heads, on encoder features
    of `obs` computed by the critic step (DrQ-v2's reuse; docs/DESIGN.md)."""
    m = state.modules
    losses = make_losses(state.config, m, state.action_size)
    (loss, aux), grads = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        state.actor, critic, state.log_alpha, features, key)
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


def augment_batch(config, batch: dict, key: jax.Array) -> dict:
    """The batch every loss of one update sees: with `augment='shift'`, DrQ's random shift of
    `obs` and, independently, of `next_obs`; otherwise the batch itself."""
    if config.augment != "shift":
        return batch
    k_obs, k_next = jax.random.split(key)
    return {**batch, "obs": random_shift(k_obs, batch["obs"], config.shift_pad),
            "next_obs": random_shift(k_next, batch["next_obs"], config.shift_pad)}


def _when(due, run, skip, operand):
    """`lax.cond` where `due` is traced; a plain Python branch where the schedule makes it static."""
    if isinstance(due, bool):
        return run(operand) if due else skip(operand)
    return jax.lax.cond(due, run, skip, operand)


def _metric_names(config) -> dict:
    """The metrics of each scheduled part (zero where it did not run; `counts` says where it did)."""
    adversarial = ((["adv_total"] + (["adv_style"] if config.style else []) + (["adv_content"] if config.content else []))
                   if config.transfer else [])
    transfer = (["style_infonce"] if config.style else []) + (["content_infonce"] if config.content else [])
    return {"adversarial": adversarial, "actor": ["actor_loss", "entropy", "alpha_loss"], "transfer": transfer}


def scheduled_update(state: AgentState, batch: dict, key: jax.Array, actor_due=None, target_due=None):
    """One CIBC update (Algorithm 1); `actor_due` / `target_due` override the step-counter
    schedule with a static bool (see `update_many`). Returns (state, metrics)."""
    config = state.config
    step = state.step + 1
    k_aug, k_critic, k_actor, k_style, k_content = jax.random.split(key, 5)
    batch = augment_batch(config, batch, k_aug)
    names = _metric_names(config)
    actor_due = _due(step, config.actor_update_every) if actor_due is None else actor_due
    target_due = _due(step, config.target_update_every) if target_due is None else target_due

    def critic_part(with_adversary: bool):
        critic, opt_state, metrics, features = critic_update(state, batch, k_critic, with_adversary)
        metrics = {**{k: jnp.zeros(()) for k in names["adversarial"]}, **metrics}
        return critic, opt_state, metrics, features

    def actor_part(critic, features):
        def run(_):
            return actor_update(state, critic, features, k_actor)

        def skip(_):
            zero = jnp.zeros(())
            return (state.actor, state.actor_opt_state, state.log_alpha, state.alpha_opt_state,
                    {k: zero for k in names["actor"]})
        return _when(actor_due, run, skip, None)

    def target_part(critic):
        def run(_):
            return {"encoder": _soft_update(state.critic_target["encoder"], critic["encoder"], config.encoder_tau),
                    "q": _soft_update(state.critic_target["q"], critic["q"], config.critic_tau)}
        return _when(target_due, run, lambda _: state.critic_target, None)

    def transfer_part(s, critic, run_it: bool):
        if not run_it:
            return s, {k: jnp.zeros(()) for k in names["transfer"]}
        images = to_unit(batch["obs"])
        encoder = jax.lax.stop_gradient(critic["encoder"])
        tm = {}
        if config.style:
            style, opt, tm["style_infonce"] = style_update(
                s, encoder, jax.lax.stop_gradient(critic["w_style"]), images, k_style)
            s = s.replace(style=style, style_opt_state=opt)
        if config.content:
            content, opt, tm["content_infonce"] = content_update(s, encoder, images, k_content)
            s = s.replace(content=content, content_opt_state=opt)
        return s, tm

    def path(with_adversary: bool, with_transfer: bool):
        critic, critic_opt_state, metrics, features = critic_part(with_adversary)
        actor, actor_opt_state, log_alpha, alpha_opt_state, actor_metrics = actor_part(critic, features)
        new = state.replace(critic=critic, critic_target=target_part(critic), actor=actor, log_alpha=log_alpha,
                            critic_opt_state=critic_opt_state, actor_opt_state=actor_opt_state,
                            alpha_opt_state=alpha_opt_state, step=step)
        new, transfer_metrics = transfer_part(new, critic, with_transfer)
        return new, {**metrics, **actor_metrics, **transfer_metrics, "alpha": jnp.exp(log_alpha)}

    if not config.transfer:
        new, metrics = path(False, False)
    elif config.encoder_adv_every == config.transfer_every:
        # One cond per update: the adversarial term and the transfer step fall on the same steps.
        new, metrics = jax.lax.cond(_due(step, config.transfer_every), lambda _: path(True, True),
                                    lambda _: path(False, False), None)
    else:
        adv_due, transfer_due = _due(step, config.encoder_adv_every), _due(step, config.transfer_every)
        new, metrics = jax.lax.cond(adv_due, lambda _: path(True, False), lambda _: path(False, False), None)
        new, transfer_metrics = jax.lax.cond(
            transfer_due, lambda s: transfer_part(s, new.critic, True), lambda s: transfer_part(s, new.critic, False),
            new)
        metrics = {**metrics, **transfer_metrics}
    adversarial_ran = _due(step, config.encoder_adv_every).astype(jnp.float32)
    transfer_ran = _due(step, config.transfer_every).astype(jnp.float32)
    actor_ran = jnp.asarray(actor_due, jnp.float32)
    metrics["counts"] = {**{k: adversarial_ran for k in names["adversarial"]},
                         **{k: actor_ran for k in names["actor"]},
                         **{k: transfer_ran for k in names["transfer"]}}
    return new, metrics


def update(state: AgentState, batch: dict, key: jax.Array) -> tuple[AgentState, dict]:
    """One CIBC update (Algorithm 1) on a replay batch.

    Every step: the critic (SAC), which trains G_f; its loss gains the encoder
    adversarial term L_total (eq. 15) every `encoder_adv_every` steps. Every
    `actor_update_every` steps: actor and temperature; every `target_update_every`:
    the target critic (tau 0.01, encoder tau 0.05). Every `transfer_every` steps: one
    gradient-ascent step of G_fs on the style InfoNCE (eq. 9) and one descent step of
    G_fc (and W_c) on the content InfoNCE (eq. 12).

    Scheduled parts sit under `lax.cond` on `state.step`; keep `step` unbatched when
    running seeds together (`cibc_jax.seeds`) so those conds stay conds and skip their work.
    `metrics["counts"]` is 1 for each metric whose part ran in this update, 0 where it is a
    placeholder zero.
    """
    return scheduled_update(state, batch, key)


def block_size(config) -> int:
    """L = lcm(actor_update_every, target_update_every): the period of the actor/target schedule."""
    return math.lcm(config.actor_update_every, config.target_update_every)


def update_many(state: AgentState, batches: dict, keys: jax.Array) -> tuple[AgentState, dict]:
    """`len(keys)` updates in a row (batches stacked on a leading axis); metrics stacked likewise.

    Equal to calling `update` that many times. Where the count is a multiple of
    L = lcm(actor_update_every, target_update_every) and `state.step` is too (the training
    loop keeps both so), the actor and target parts follow a static pattern inside blocks
    of L updates instead of a `lax.cond` each: on a GPU every cond waits for its predicate.
    """
    config = state.config
    count = keys.shape[0]
    block = block_size(config)
    if count % block:
        return jax.lax.scan(lambda s, xs: update(s, *xs), state, (batches, keys))

    def run_block(s, xs):
        block_batches, block_keys = xs
        out = []
        for j in range(block):  # static: the block starts at a multiple of `block` updates
            s, m = scheduled_update(s, jax.tree.map(lambda x: x[j], block_batches), block_keys[j],
                                    actor_due=(j + 1) % config.actor_update_every == 0,
                                    target_due=(j + 1) % config.target_update_every == 0)
            out.append(m)
        return s, jax.tree.map(lambda *ms: jnp.stack(ms), *out)

    reshape = lambda x: x.reshape((count // block, block) + x.shape[1:])  # noqa: E731
    state, metrics = jax.lax.scan(run_block, state, (jax.tree.map(reshape, batches), reshape(keys)))
    return state, jax.tree.map(lambda m: m.reshape((count,) + m.shape[2:]), metrics)


def act(state: AgentState, obs: jax.Array, key: jax.Array, deterministic: bool = False) -> jax.Array:
    """Actions in [-1, 1] for uint8 observations (H, W, C) or a batch (..., H, W, C)."""
    m = state.modules
    features = m.encoder.apply({"params": state.critic["encoder"]}, obs)
    mean, log_std = m.actor.apply({"params": state.actor}, features)
    if deterministic:
        return jnp.tanh(mean)
    return sample_tanh_gaussian(key, mean, log_std)[0]
