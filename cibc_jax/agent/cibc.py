"""CIBC as a wrapper over a base agent: the style and content transfer networks, their InfoNCE
updates and the encoder's adversarial term, added to any agent that exposes its encoder.

`CIBC(base, config)` follows the `Agent` protocol. What it needs of `base` (SAC, DrQ-v2 and
CURL do it): `features(encoder_params, images)` (G_f), `encoder_params(state)`,
`with_encoder_params(state, params)`, `encoder_view(obs, key)` (the images G_f trains on),
`feature_dim`, `compute_dtype`, `update_block` and `update_at(state, batch, key, position)`.

One update follows Algorithm 1's order: every `transfer_every` updates G_fs takes a gradient
*ascent* step on the style InfoNCE (eq. 9) and G_fc (with W_c) a descent step on the content
InfoNCE (eq. 12); then, every `encoder_adv_every` updates, G_f and W_s take their own optimiser
step on L_total (eqs. 13-15) against the transfer nets as they now are; then the base's update
(critic, actor, targets). Each set of parameters moves only in the steps of its own loss: no
optimiser's momentum carries an adversarial step into the updates between.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cibc_jax.agent.cibc_losses import make_cibc_losses
from cibc_jax.agent.contrastive import content_randomize, info_nce_loss, style_randomize
from cibc_jax.agent.protocol import blocked_updates
from cibc_jax.agent.sac import SAC, due
from cibc_jax.agent.sac_losses import to_unit
from cibc_jax.config import CIBCConfig
from cibc_jax.networks import TransferNet

Params = Any


class CIBCState(struct.PyTreeNode):
    """The base agent's state and CIBC's own parts. `w_style` is the style InfoNCE's bilinear W_s
    (trained with G_f); `style` holds G_fs (`net`); `content` holds G_fc (`net`) and its bilinear
    W_c (`w`). A disabled branch is None: no parameters, no compute. `step` counts updates and
    stays unbatched when seeds run together."""
    base: Any
    w_style: jax.Array | None
    adversary_opt_state: Any    # the adversarial step's Adam over {"encoder": G_f, "w_style": W_s}
    style: Params | None
    style_opt_state: Any
    content: Params | None
    content_opt_state: Any
    step: jax.Array


@dataclasses.dataclass(frozen=True)
class CIBCParts:
    transfer: TransferNet
    adversary_opt: optax.GradientTransformation
    style_opt: optax.GradientTransformation
    content_opt: optax.GradientTransformation
    losses: Any


@functools.lru_cache(maxsize=None)
def cibc_parts(config: CIBCConfig, base) -> CIBCParts:
    """The transfer-net module, CIBC's optimisers and losses for a config over `base`, built once."""
    base_config = getattr(base, "config", None)
    conv = "seedwise" if getattr(base_config, "conv_impl", "xla") == "seedwise" else "xla"
    transfer = TransferNet(config.transfer_channels, config.transfer_layers, base.compute_dtype, conv,
                           getattr(base_config, "conv_layout", "auto"))
    return CIBCParts(transfer=transfer, adversary_opt=optax.adam(config.adversary_lr),
                     style_opt=optax.adam(config.style_lr), content_opt=optax.adam(config.content_lr),
                     losses=make_cibc_losses(config, transfer, base.features))


def _bilinear(key, dim):
    # CURL initialises W uniformly at random.
    return jax.random.uniform(key, (dim, dim))


@dataclasses.dataclass(frozen=True)
class CIBC:
    """Contrastive Inductive Bias Controlling Networks on a base agent (see docs/DESIGN.md)."""

    base: Any = SAC()
    config: CIBCConfig = CIBCConfig()

    @property
    def parts(self) -> CIBCParts:
        return cibc_parts(self.config, self.base)

    @property
    def batch_spec(self):
        return self.base.batch_spec

    @property
    def update_block(self) -> int:
        return self.base.update_block

    def metric_names(self) -> dict:
        """CIBC's metrics by the part that computes them (zero where it did not run; `counts` says)."""
        c = self.config
        adversarial = ["adv_total"] + (["adv_style"] if c.style else []) + (["adv_content"] if c.content else [])
        transfer = (["style_infonce"] if c.style else []) + (["content_infonce"] if c.content else [])
        return {"adversarial": adversarial, "transfer": transfer}

    # ---------------------------------------------------------------- the Agent protocol
    def init(self, key, obs_shape, action_size) -> CIBCState:
        base = self.base.init(jax.random.split(key, 5)[0], obs_shape, action_size)
        return self.init_around(key, base, obs_shape)

    def init_around(self, key, base, obs_shape) -> CIBCState:
        """CIBC's own parts (transfer nets, W_s, W_c, optimiser states) around a base state `base`
        (the first of `key`'s five splits is the base's, unused here)."""
        _, k_w_style, k_style, k_content, k_w_content = jax.random.split(key, 5)
        p, c = self.parts, self.config
        image = jnp.zeros((1,) + tuple(obs_shape), jnp.float32)
        dim = self.base.feature_dim
        w_style = _bilinear(k_w_style, dim) if c.style else None
        style = {"net": p.transfer.init(k_style, image)["params"]} if c.style else None
        content = ({"net": p.transfer.init(k_content, image)["params"], "w": _bilinear(k_w_content, dim)}
                   if c.content else None)
        adversarial = self._adversarial_params(base, w_style)
        return CIBCState(base=base, w_style=w_style, adversary_opt_state=p.adversary_opt.init(adversarial),
                         style=style, style_opt_state=p.style_opt.init(style) if c.style else None,
                         content=content, content_opt_state=p.content_opt.init(content) if c.content else None,
                         step=jnp.zeros((), jnp.int32))

    def policy_params(self, state: CIBCState):
        return self.base.policy_params(state.base)

    def act(self, policy, obs, key, deterministic: bool = False):
        return self.base.act(policy, obs, key, deterministic)

    def policy_features(self, policy, obs):
        """The base's encoder features (the optional protocol method `policy_features`)."""
        return self.base.policy_features(policy, obs)

    def probe_layers(self, state: CIBCState, obs) -> dict:
        """The base's layers (the optional protocol method `probe_layers`): CIBC acts on its G_f."""
        return self.base.probe_layers(state.base, obs)

    def update(self, state: CIBCState, batch: dict, key):
        return self.update_at(state, batch, key, None)

    def update_many(self, state: CIBCState, batches: dict, keys):
        return blocked_updates(self.update_at, self.update_block, state, batches, keys)

    def shared_axes(self, state: CIBCState):
        axes = jax.tree.map(lambda _: 0, state).replace(step=None)
        return axes.replace(base=self.base.shared_axes(state.base))

    def pictures(self, state: CIBCState, obs):
        """The optional picture hook: what the transfer networks make of `obs`."""
        return transfer_images(self, state, obs)

    # ---------------------------------------------------------------- one update
    def update_at(self, state: CIBCState, batch: dict, key, position):
        k_base, k_view, k_adversary, k_style, k_content = jax.random.split(key, 5)
        # The images G_f trains on (the base's view of the replay observations: its crop or shift),
        # made inside the branches that read them: CIBC's steps run 1 update in `transfer_every`.
        # Where the two steps have conds of their own, each makes the same view; the second from a
        # clone of the key (the same values; one use of each key for JAX's key-reuse checker).
        made = []

        def images():
            key = jax.random.clone(k_view) if made else k_view
            made.append(key)
            return to_unit(self.base.encoder_view(batch["obs"], key))
        s, cibc_metrics = self.cibc_update(state, images, k_adversary, k_style, k_content)
        base, metrics = self.base.update_at(s.base, batch, k_base, position)  # then critic and actor
        return s.replace(base=base), {**metrics, **cibc_metrics,
                                      "counts": {**metrics.get("counts", {}), **cibc_metrics["counts"]}}

    def cibc_update(self, state: CIBCState, images, k_adversary, k_style, k_content):
        """CIBC's share of one update, before the base's (Algorithm 1): the transfer nets every
        `transfer_every` updates, then the encoder's adversarial step every `encoder_adv_every`.
        `images` float (B, H, W, C) in [0, 1], or a function of no arguments that makes them: then
        they are made only inside the conds' branches that run a step, not on every update.
        (state, metrics with their `counts`)."""
        c = self.config
        make_images = images if callable(images) else (lambda: images)
        step = state.step + 1
        names = self.metric_names()

        def transfer_part(s, run_it: bool, x=None):
            if not run_it:
                return s, {k: jnp.zeros(()) for k in names["transfer"]}
            return self.transfer_step(s, make_images() if x is None else x, k_style, k_content)

        def adversary_part(s, run_it: bool, x=None):
            if not run_it:
                return s, {k: jnp.zeros(()) for k in names["adversarial"]}
            return self.adversarial_step(s, make_images() if x is None else x, k_adversary)

        def both(s, run_it: bool):  # Algorithm 1: the transfer nets first, then the encoder's adversarial step
            x = make_images() if run_it else None
            s, transfer = transfer_part(s, run_it, x)
            s, adversarial = adversary_part(s, run_it, x)
            return s, {**transfer, **adversarial}

        s = state.replace(step=step)
        if c.encoder_adv_every == c.transfer_every:
            # One cond per update: the adversarial and transfer steps fall on the same updates.
            s, cibc_metrics = jax.lax.cond(due(step, c.transfer_every), lambda x: both(x, True),
                                           lambda x: both(x, False), s)
        else:
            s, transfer = jax.lax.cond(due(step, c.transfer_every), lambda x: transfer_part(x, True),
                                       lambda x: transfer_part(x, False), s)
            s, adversarial = jax.lax.cond(due(step, c.encoder_adv_every), lambda x: adversary_part(x, True),
                                          lambda x: adversary_part(x, False), s)
            cibc_metrics = {**transfer, **adversarial}
        adversarial_ran = due(step, c.encoder_adv_every).astype(jnp.float32)
        transfer_ran = due(step, c.transfer_every).astype(jnp.float32)
        counts = {**{k: adversarial_ran for k in names["adversarial"]}, **{k: transfer_ran for k in names["transfer"]}}
        return s, {**cibc_metrics, "counts": counts}

    def _adversarial_params(self, base_state, w_style) -> dict:
        """What the adversarial step trains: G_f, and W_s with the style branch."""
        params = {"encoder": self.base.encoder_params(base_state)}
        return {**params, "w_style": w_style} if self.config.style else params

    def adversarial_loss(self, state: CIBCState, params: dict, images, key):
        """L_total (eqs. 13-15) of G_f and W_s (`params`), with `state`'s transfer nets held fixed."""
        return self.parts.losses.adversarial_loss(params["encoder"], params.get("w_style"), state.style,
                                                  state.content, images, key)

    def adversarial_step(self, s: CIBCState, images, key):
        """The encoder's adversarial step: G_f and W_s descend L_total with their own optimiser,
        (state, {"adv_total", "adv_style", "adv_content"})."""
        params = self._adversarial_params(s.base, s.w_style)
        grads, metrics = jax.grad(lambda q: self.adversarial_loss(s, q, images, key), has_aux=True)(params)
        updates, opt_state = self.parts.adversary_opt.update(grads, s.adversary_opt_state, params)
        params = optax.apply_updates(params, updates)
        return s.replace(base=self.base.with_encoder_params(s.base, params["encoder"]),
                         w_style=params.get("w_style"), adversary_opt_state=opt_state), metrics

    def transfer_step(self, s: CIBCState, images, style_key, content_key):
        """One step of each transfer net (eqs. 9 and 12) against the encoder as it is in `s`:
        (state, {"style_infonce", "content_infonce"})."""
        c, p = self.config, self.parts
        encoder = jax.lax.stop_gradient(self.base.encoder_params(s.base))
        out = {}
        if c.style:
            style, opt, out["style_infonce"] = style_update(p, s, encoder, jax.lax.stop_gradient(s.w_style),
                                                            images, style_key)
            s = s.replace(style=style, style_opt_state=opt)
        if c.content:
            content, opt, out["content_infonce"] = content_update(p, s, encoder, images, content_key)
            s = s.replace(content=content, content_opt_state=opt)
        return s, out


def style_loss(parts: CIBCParts, style_params, encoder, w_style, images, key) -> jax.Array:
    """The style InfoNCE (eq. 9) as a function of G_fs."""
    return info_nce_loss(parts.losses.style_logits(encoder, w_style, style_params, images, key))


def content_loss(parts: CIBCParts, content_params, encoder, images, key) -> jax.Array:
    """The content InfoNCE (eq. 12) as a function of G_fc and W_c."""
    return info_nce_loss(parts.losses.content_logits(encoder, content_params, images, key))


def style_update(parts: CIBCParts, state: CIBCState, encoder, w_style, images, key):
    """Gradient *ascent* on the style InfoNCE: theta_s <- theta_s + lambda_s grad L_style."""
    loss, grads = jax.value_and_grad(lambda q: style_loss(parts, q, encoder, w_style, images, key))(state.style)
    grads = jax.tree.map(jnp.negative, grads)
    updates, opt_state = parts.style_opt.update(grads, state.style_opt_state, state.style)
    return optax.apply_updates(state.style, updates), opt_state, loss


def content_update(parts: CIBCParts, state: CIBCState, encoder, images, key):
    """Gradient descent of G_fc and W_c on the content InfoNCE."""
    loss, grads = jax.value_and_grad(lambda q: content_loss(parts, q, encoder, images, key))(state.content)
    updates, opt_state = parts.content_opt.update(grads, state.content_opt_state, state.content)
    return optax.apply_updates(state.content, updates), opt_state, loss


def _display(x: jax.Array) -> jax.Array:
    """Maps (B, H, W, C >= 3) -> uint8 RGB of each newest frame, min-max scaled per image."""
    x = x[..., -3:].astype(jnp.float32)
    lo = jnp.min(x, axis=(1, 2, 3), keepdims=True)
    hi = jnp.max(x, axis=(1, 2, 3), keepdims=True)
    return jnp.round((x - lo) / jnp.maximum(hi - lo, 1e-8) * 255).astype(jnp.uint8)


def transfer_images(agent: CIBC, state: CIBCState, obs: jax.Array) -> dict[str, jax.Array]:
    """What the transfer networks make of `obs` (B, H, W, C) uint8, each row restyled by another row.

    `style transfer (SR)`: SR(G_fs(x_i), G_fs(x_{B-1-i})) at alpha = 0.5 (eqs. 2-6): row i's content with
    statistics halfway to row B-1-i's; `content transfer (CR)`: CR(G_fc(x_i), G_fc(x_{B-1-i})) (eq. 10): row
    B-1-i's content with row i's statistics. Newest frame, display-scaled.
    """
    p, eps = agent.parts, agent.config.norm_eps
    images = to_unit(obs)
    out = {}
    if state.style is not None:
        y = p.transfer.apply({"params": state.style["net"]}, images)
        out["style transfer (SR)"] = _display(style_randomize(y, y[::-1], 0.5, eps))
    if state.content is not None:
        y = p.transfer.apply({"params": state.content["net"]}, images)
        out["content transfer (CR)"] = _display(content_randomize(y, y[::-1], eps))
    return out
