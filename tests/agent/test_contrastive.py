"""SR, CR and the InfoNCE losses against hand computations."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax.agent.augment import random_shift
from cibc_jax.agent.contrastive import (channel_stats, content_randomize, info_nce_logits, info_nce_loss,
                                        style_randomize, uniform_cross_entropy)


def _maps(seed, shape=(3, 5, 4, 2)):
    return jax.random.normal(jax.random.PRNGKey(seed), shape) * 2.0 + 1.5


def test_style_randomize_with_alpha_one_returns_its_input():
    y, y2 = _maps(0), _maps(1)
    chex.assert_trees_all_close(style_randomize(y, y2, 1.0), y, atol=1e-5)


def test_style_randomize_hand_computed():
    # One sample, one channel, 2x2 map: y = [0, 2, 4, 6], y' = [1, 1, 3, 3].
    y = jnp.array([0.0, 2.0, 4.0, 6.0]).reshape(1, 2, 2, 1)
    y2 = jnp.array([1.0, 1.0, 3.0, 3.0]).reshape(1, 2, 2, 1)
    eps, alpha = 1e-5, 0.25
    mu, sigma = 3.0, np.sqrt(5.0 + eps)      # var(y) = 5
    mu2, sigma2 = 2.0, np.sqrt(1.0 + eps)    # var(y') = 1
    mix_sigma, mix_mu = alpha * sigma + (1 - alpha) * sigma2, alpha * mu + (1 - alpha) * mu2
    expected = mix_sigma * (np.array([0, 2, 4, 6]) - mu) / sigma + mix_mu
    np.testing.assert_allclose(style_randomize(y, y2, alpha, eps).ravel(), expected, rtol=1e-6)


def test_content_randomize_keeps_own_statistics_and_takes_other_content():
    y, y2 = _maps(2), _maps(3)
    out = content_randomize(y, y2, eps=0.0)
    mu, sigma = channel_stats(y, 0.0)
    mu_o, sigma_o = channel_stats(out, 0.0)
    chex.assert_trees_all_close((mu_o, sigma_o), (mu, sigma), atol=1e-5)
    mu2, sigma2 = channel_stats(y2, 0.0)
    chex.assert_trees_all_close((out - mu_o) / sigma_o, (y2 - mu2) / sigma2, atol=1e-5)


def test_content_randomize_hand_computed():
    y = jnp.array([0.0, 2.0, 4.0, 6.0]).reshape(1, 2, 2, 1)
    y2 = jnp.array([1.0, 1.0, 3.0, 3.0]).reshape(1, 2, 2, 1)
    # sigma(y) (y' - 2) / 1 + 3 with sigma(y) = sqrt(5)
    expected = np.sqrt(5.0) * (np.array([1, 1, 3, 3]) - 2.0) + 3.0
    np.testing.assert_allclose(content_randomize(y, y2, eps=0.0).ravel(), expected, rtol=1e-6)


def test_info_nce_two_by_two_hand_value():
    z = jnp.array([[1.0, 0.0], [0.0, 2.0]])
    c = jnp.array([[1.0, 1.0], [0.0, 1.0]])
    w = jnp.array([[1.0, 0.0], [0.0, 0.5]])
    # z W c^T = [[1, 0], [1, 1]]; minus row max: [[0, -1], [0, 0]].
    logits = info_nce_logits(z, c, w)
    np.testing.assert_allclose(logits, [[0.0, -1.0], [0.0, 0.0]])
    row0 = -np.log(1.0 / (1.0 + np.exp(-1.0)))
    row1 = -np.log(np.exp(0.0) / 2.0)
    assert float(info_nce_loss(logits)) == pytest.approx((row0 + row1) / 2, rel=1e-6)


@pytest.mark.parametrize("k", [2, 7, 32])
def test_uniform_cross_entropy_is_log_k_for_equal_logits(k):
    assert float(uniform_cross_entropy(jnp.full((k, k), 3.7))) == pytest.approx(np.log(k), rel=2e-5)  # float32
    # ... and larger for peaked logits.
    assert float(uniform_cross_entropy(10.0 * jnp.eye(k))) > np.log(k)


def test_random_shift_is_a_shifted_crop_of_the_padded_image():
    images = jax.random.randint(jax.random.PRNGKey(0), (6, 16, 16, 3), 0, 256).astype(jnp.uint8)
    out = random_shift(jax.random.PRNGKey(1), images, pad=4)
    chex.assert_shape(out, images.shape)
    assert out.dtype == jnp.uint8
    padded = np.pad(np.asarray(images), ((0, 0), (4, 4), (4, 4), (0, 0)), mode="edge")
    offsets = []
    for i in range(6):
        matches = [(dy, dx) for dy in range(9) for dx in range(9)
                   if np.array_equal(padded[i, dy:dy + 16, dx:dx + 16], out[i])]
        assert matches, f"image {i} is not a crop of its padded original"
        offsets.append(matches[0])
    assert len(set(offsets)) > 1, "every image got the same shift"


def test_style_sources_never_pair_an_image_with_itself():
    from cibc_jax.agent.cibc_losses import style_sources
    for b in (2, 3, 8):
        for i in range(50):
            src = np.asarray(style_sources(jax.random.PRNGKey(i), b))
            assert src.shape == (b,) and ((0 <= src) & (src < b)).all()
            assert (src != np.arange(b)).all(), (b, src)  # "another image"
            if b > 2:  # one x' for every row but x' itself (Algorithm 2), which gets another
                first = np.bincount(src).argmax()
                assert (src == first).sum() == b - 1 and src[first] != first
