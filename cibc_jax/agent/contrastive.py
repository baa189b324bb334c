"""CIBC's randomisation modules and its bilinear InfoNCE losses (pure functions).

Shapes: feature maps y are (B, H, W, C); statistics are per sample and per channel over
the spatial axes; features z, c are (B, D); W is (D, D).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def channel_stats(y: jnp.ndarray, eps: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Per-channel mean and std over the spatial axes, eps inside the sqrt (eqs. 3-4)."""
    mean = jnp.mean(y, axis=(-3, -2), keepdims=True)
    var = jnp.mean((y - mean) ** 2, axis=(-3, -2), keepdims=True)
    return mean, jnp.sqrt(var + eps)


def style_randomize(y: jnp.ndarray, y_style: jnp.ndarray, alpha: jnp.ndarray | float,
                    eps: float = 1e-5) -> jnp.ndarray:
    """SR (eqs. 2-6): y's normalised content re-styled with alpha-interpolated statistics.

    sigma = alpha sigma(y) + (1 - alpha) sigma(y'), mu likewise;
    SR(y, y') = sigma (y - mu(y)) / sigma(y) + mu. alpha == 1 returns y.
    `alpha` broadcasts against (B, 1, 1, 1).
    """
    mu, sigma = channel_stats(y, eps)
    mu_s, sigma_s = channel_stats(y_style, eps)
    mix_sigma = alpha * sigma + (1 - alpha) * sigma_s
    mix_mu = alpha * mu + (1 - alpha) * mu_s
    return mix_sigma * (y - mu) / sigma + mix_mu


def content_randomize(y: jnp.ndarray, y_content: jnp.ndarray, eps: float = 1e-5) -> jnp.ndarray:
    """CR (eq. 10): y's own statistics on y''s normalised content.

    CR(y, y') = sigma(y) (y' - mu(y')) / sigma(y') + mu(y).
    """
    mu, sigma = channel_stats(y, eps)
    mu_c, sigma_c = channel_stats(y_content, eps)
    return sigma * (y_content - mu_c) / sigma_c + mu


def style_randomize_within(y: jnp.ndarray, source: jnp.ndarray, alpha: jnp.ndarray | float,
                           eps: float = 1e-5) -> jnp.ndarray:
    """`style_randomize(y, y[source], alpha)` (eqs. 2-6) with the statistics computed once over the
    batch: stats(y)[source] is stats(y[source]) row for row, so the style maps are never gathered.
    `source` (B,) int: the row whose statistics each row mixes in."""
    mu, sigma = channel_stats(y, eps)
    mix_sigma = alpha * sigma + (1 - alpha) * sigma[source]
    mix_mu = alpha * mu + (1 - alpha) * mu[source]
    return mix_sigma * (y - mu) / sigma + mix_mu


def content_randomize_within(y: jnp.ndarray, source: jnp.ndarray, eps: float = 1e-5) -> jnp.ndarray:
    """`content_randomize(y, y[source])` (eq. 10) with the statistics computed once over the batch:
    each row's own statistics on row `source`'s normalised content."""
    mu, sigma = channel_stats(y, eps)
    return sigma * (y[source] - mu[source]) / sigma[source] + mu


def info_nce_logits(anchors: jnp.ndarray, candidates: jnp.ndarray, w: jnp.ndarray) -> jnp.ndarray:
    """Bilinear logits z_i W c_j with each row's max subtracted (CURL), (B, B)."""
    logits = anchors @ w @ candidates.T
    return logits - jax.lax.stop_gradient(jnp.max(logits, axis=1, keepdims=True))


def info_nce_loss(logits: jnp.ndarray) -> jnp.ndarray:
    """Cross-entropy with the positives on the diagonal (eqs. 9 and 12)."""
    return -jnp.mean(jnp.diagonal(jax.nn.log_softmax(logits, axis=1)))


def uniform_cross_entropy(logits: jnp.ndarray) -> jnp.ndarray:
    """Cross-entropy between the row softmax and the uniform distribution (SagNet's AdvLoss,
    eq. 14): -mean_ij log softmax(logits)_ij. Equals log K when all logits are equal."""
    return -jnp.mean(jax.nn.log_softmax(logits, axis=1))
