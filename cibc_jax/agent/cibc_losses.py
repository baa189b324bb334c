"""CIBC's losses over any encoder G_f: the style and content InfoNCE (eqs. 9, 12) and the
encoder's adversarial loss L_total (eqs. 13-15). Pure functions; `make_cibc_losses` closes over
the static parts (the CIBC config, the transfer-net module and the base agent's `features`).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import chex
import jax
import jax.numpy as jnp

from cibc_jax.agent.contrastive import (content_randomize_within, info_nce_logits, info_nce_loss,
                                        style_randomize_within, uniform_cross_entropy)


@dataclasses.dataclass(frozen=True)
class CIBCLosses:
    style_logits: Callable
    content_logits: Callable
    adversarial_loss: Callable


def style_sources(key: jax.Array, b: int) -> jax.Array:
    """(B,) the image x' each x_j is randomised with (Algorithm 2): one x' drawn for the batch, and
    for x' itself another image drawn from the rest, so that no image is paired with itself
    ("another image")."""
    k_first, k_other = jax.random.split(key)
    first = jax.random.randint(k_first, (), 0, b)
    other = (first + 1 + jax.random.randint(k_other, (), 0, max(b - 1, 1))) % b
    return jnp.where(jnp.arange(b) == first, other, first)


def make_cibc_losses(config, transfer, features: Callable) -> CIBCLosses:
    """`config` a CIBCConfig, `transfer` the TransferNet module, `features(encoder_params, images)` G_f."""
    eps = config.norm_eps

    def _source_and_alpha(key, b):
        k_src, k_alpha = jax.random.split(key)
        source = style_sources(k_src, b)
        if config.style_alpha == "uniform":
            alpha = jax.random.uniform(k_alpha, (b, 1, 1, 1))
        else:
            alpha = jnp.full((b, 1, 1, 1), float(config.style_alpha))
        return source, alpha

    def style_logits(encoder_params, w_style, style_params, images, key):
        """Eq. 9: anchors G_f(G_fs(x_i)), candidates G_f(SR(G_fs(x_j), G_fs(x'))), (B, B)."""
        b = images.shape[0]
        y = transfer.apply({"params": style_params["net"]}, images)
        chex.assert_equal_shape([y, images])
        source, alpha = _source_and_alpha(key, b)
        mixed = style_randomize_within(y, source, alpha, eps)   # SR(y, y[source])
        anchors, candidates = features(encoder_params, y), features(encoder_params, mixed)
        logits = info_nce_logits(anchors, candidates, w_style)
        chex.assert_shape(logits, (b, b))
        return logits

    def content_logits(encoder_params, content_params, images, key):
        """Eq. 12: anchors G_f(G_fc(x_i)), candidates G_f(CR(G_fc(x_j), G_fc(x'))), (B, B)."""
        b = images.shape[0]
        y = transfer.apply({"params": content_params["net"]}, images)
        chex.assert_equal_shape([y, images])
        source, _ = _source_and_alpha(key, b)
        mixed = content_randomize_within(y, source, eps)   # CR(y, y[source])
        anchors, candidates = features(encoder_params, y), features(encoder_params, mixed)
        logits = info_nce_logits(anchors, candidates, content_params["w"])
        chex.assert_shape(logits, (b, b))
        return logits

    def adversarial_loss(encoder_params, w_style, style_params, content_params, images, key):
        """Eqs. 13-15: L_total = l1 * L_adv_s + l2 * L_adv_c, for G_f (and W_s).

        L_adv_s: G_f and W_s minimise the style InfoNCE. L_adv_c: G_f pushes the content
        softmax towards uniform. The transfer nets are held fixed here. `images` are in [0, 1].
        """
        k_style, k_content = jax.random.split(key)
        total, metrics = jnp.zeros(()), {}
        if config.style:
            logits = style_logits(encoder_params, w_style, jax.lax.stop_gradient(style_params), images, k_style)
            adv_s = info_nce_loss(logits)
            total += config.adv_style_weight * adv_s
            metrics["adv_style"] = adv_s
        if config.content:
            logits = content_logits(encoder_params, jax.lax.stop_gradient(content_params), images, k_content)
            adv_c = uniform_cross_entropy(logits)
            total += config.adv_content_weight * adv_c
            metrics["adv_content"] = adv_c
        metrics["adv_total"] = total
        return total, metrics

    return CIBCLosses(style_logits, content_logits, adversarial_loss)
