"""CURL (agent/curl.py) against MishaLaskin/curl: layer sizes, the crops, the squashed Gaussian by
hand, each part moving only on its own steps, the encoder's two contrastive Adam steps, and a
learning check."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax import agent
from cibc_jax.agent import curl as curl_lib
from cibc_jax.agent.contrastive import info_nce_logits, info_nce_loss
from cibc_jax.config import CIBCConfig, CURLConfig
from cibc_jax.networks.curl import center_crop, random_crop

import bandit

OBS = (32, 32, 9)
SIZE = 24
A = 2
B = 8
SMALL = dict(hidden_dim=32, feature_dim=16, image_size=SIZE)
CURL = agent.CURL(CURLConfig(**SMALL))


def make_batch(seed=0, b=B):
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return dict(obs=jax.random.randint(k[0], (b,) + OBS, 0, 256).astype(jnp.uint8),
                next_obs=jax.random.randint(k[1], (b,) + OBS, 0, 256).astype(jnp.uint8),
                action=jax.random.uniform(k[2], (b, A), minval=-1, maxval=1),
                reward=jax.random.uniform(k[3], (b,)), terminal=jnp.zeros((b,)))


@pytest.fixture(scope="module")
def state():
    return CURL.init(jax.random.PRNGKey(0), OBS, A)


def _linear(n_in, n_out):
    return n_in * n_out + n_out


def test_parameter_counts_equal_the_reference_layers():
    """Counted from curl_sac.py / encoder.py at 84x84 crops, frame stack 3, walker's 6 actions:
    PixelEncoder: Conv2d(9, 32, 3, stride=2), 3 x Conv2d(32, 32, 3), fc Linear(32*35*35, 50), ln
    LayerNorm(50); Critic: the encoder, Q1 and Q2 each Linear(50 + A, 1024), Linear(1024, 1024),
    Linear(1024, 1); Actor: its own fc and ln on the critic's (tied) convs, trunk Linear(50, 1024),
    Linear(1024, 1024), Linear(1024, 2A); CURL: W (50, 50)."""
    a = 6
    shapes = jax.eval_shape(lambda k: agent.CURL().init(k, (100, 100, 9), a), jax.random.PRNGKey(0))
    convs = _linear(9 * 9, 32) + 3 * _linear(32 * 9, 32)
    head = _linear(32 * 35 * 35, 50) + 2 * 50
    q = _linear(50 + a, 1024) + _linear(1024, 1024) + _linear(1024, 1)
    assert agent.count_params(shapes.critic["encoder"]["convs"]) == convs == 30_368
    assert agent.count_params(shapes.critic) == convs + head + 2 * q
    assert agent.count_params(shapes.actor) == head + _linear(50, 1024) + _linear(1024, 1024) + _linear(1024, 2 * a)
    assert shapes.w.shape == (50, 50)
    assert agent.count_params(shapes.critic_target) == agent.count_params(shapes.critic)


def test_center_and_random_crops():
    images = jnp.arange(2 * 6 * 6 * 1, dtype=jnp.int32).reshape(2, 6, 6, 1)
    np.testing.assert_array_equal(center_crop(images, 4), images[:, 1:5, 1:5])
    tiled = jnp.tile(images, (32, 1, 1, 1))
    crops = random_crop(jax.random.PRNGKey(0), tiled, 4)
    chex.assert_shape(crops, (64, 4, 4, 1))
    for img, crop in zip(np.asarray(tiled), np.asarray(crops)):
        windows = [(i, j) for i in range(3) for j in range(3) if np.array_equal(img[i:i + 4, j:j + 4], crop)]
        assert len(windows) == 1  # a window of its own image
    offsets = {tuple(np.argwhere(np.asarray(tiled)[k] == np.asarray(crops)[k, 0, 0, 0])[0][:2]) for k in range(64)}
    # The reference's randint(0, h - size): offsets 0..1 of 6 -> 4 (all four come up), never 2.
    assert offsets == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_squashed_sample_by_hand():
    """pi = tanh(mu + eps e^log_std); log pi = sum(-eps^2/2 - log_std) - A/2 log 2pi - sum log(relu(1 - pi^2) + 1e-6)."""
    key = jax.random.PRNGKey(4)
    mean, log_std = jnp.array([[0.3, -1.2]]), jnp.array([[-0.5, 0.2]])
    eps = np.asarray(jax.random.normal(key, mean.shape), np.float64)
    pi, log_prob = curl_lib.squashed_sample(key, mean, log_std)
    pre = np.asarray(mean) + eps * np.exp(np.asarray(log_std))
    by_hand = (np.sum(-0.5 * eps ** 2 - np.asarray(log_std)) - np.log(2 * np.pi)
               - np.sum(np.log(np.maximum(1 - np.tanh(pre) ** 2, 0) + 1e-6)))
    np.testing.assert_allclose(pi, np.tanh(pre), rtol=1e-6)
    assert float(log_prob[0]) == pytest.approx(by_hand, rel=1e-5)


def test_act_reads_the_centre_crop_only(state):
    obs = make_batch(1)["obs"]
    policy = CURL.policy_params(state)
    det = CURL.act(policy, obs, jax.random.PRNGKey(0), deterministic=True)
    border = obs.at[:, :2].set(0).at[:, -2:].set(255).at[:, :, :2].set(7)  # outside the central 24x24
    chex.assert_trees_all_close(CURL.act(policy, border, jax.random.PRNGKey(0), deterministic=True), det)
    changed = obs.at[:, 8:24, 8:24].set(0)
    assert not np.allclose(CURL.act(policy, changed, jax.random.PRNGKey(0), deterministic=True), det)
    assert bool(jnp.all(jnp.abs(CURL.act(policy, obs, jax.random.PRNGKey(1))) <= 1))
    # Acting reads the critic's convs and the actor (its head and trunk) only.
    assert agent.count_params(policy) == (agent.count_params(state.critic["encoder"]["convs"])
                                          + agent.count_params(state.actor))


def test_each_part_moves_only_on_its_own_updates():
    """Actor and temperature every 2 updates, targets every 2, the contrastive step (W) every 3."""
    curl = agent.CURL(CURLConfig(**SMALL, curl_update_every=3))
    s = curl.init(jax.random.PRNGKey(2), OBS, A)
    step = jax.jit(curl.update)
    moved = []
    for i in range(6):
        new, metrics = step(s, make_batch(i), jax.random.PRNGKey(10 + i))
        differs = lambda a, b: any(bool(jnp.any(x != y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))  # noqa: E731
        moved.append(dict(actor=differs(new.actor, s.actor), alpha=differs(new.log_alpha, s.log_alpha),
                          target=differs(new.critic_target, s.critic_target), w=differs(new.w, s.w),
                          q=differs(new.critic["q"], s.critic["q"])))
        assert float(metrics["counts"]["curl_loss"]) == float((i + 1) % 3 == 0)
        s = new
    assert [m["actor"] for m in moved] == [False, True] * 3
    assert [m["alpha"] for m in moved] == [False, True] * 3
    assert [m["target"] for m in moved] == [False, True] * 3
    assert [m["w"] for m in moved] == [False, False, True] * 2
    assert all(m["q"] for m in moved)


def test_the_contrastive_step_moves_the_encoder_by_two_adam_steps():
    """On the first update the critic's Adam and the two contrastive Adams (the reference's
    encoder_optimizer and cpc_optimizer both hold the encoder) each move a weight by lr * sign(g),
    or not at all where its gradient is 0. With one contrastive step |delta| could only be 0, lr or
    2 lr; with two it is 3 lr wherever both gradients agree in sign (bar gradients near Adam's eps)."""
    lr = 1e-3
    curl = agent.CURL(CURLConfig(**SMALL, critic_lr=lr, encoder_lr=lr))
    s = curl.init(jax.random.PRNGKey(3), OBS, A)
    new, metrics = jax.jit(curl.update)(s, make_batch(3), jax.random.PRNGKey(4))
    assert float(metrics["counts"]["curl_loss"]) == 1

    def steps(*path):
        a, b = s.critic["encoder"], new.critic["encoder"]
        for p in path:
            a, b = a[p], b[p]
        return np.abs(np.asarray(b - a, np.float64)).ravel() / lr

    scale, kernel = steps("head", "ln", "scale"), steps("head", "fc", "kernel")
    np.testing.assert_allclose(np.sort(scale)[[0, -1]], [1, 3], atol=1e-2)  # every LayerNorm gain: lr or 3 lr
    assert set(np.round(scale)) == {1, 3}
    on_grid = np.abs(kernel - np.round(kernel)) < 1e-2
    assert np.mean(on_grid & (np.round(kernel) <= 3)) > 0.99
    assert np.mean(np.abs(kernel - 3) < 1e-2) > 0.2


@pytest.mark.slow
def test_the_contrastive_loss_is_curls_and_falls_with_its_steps():
    """The logits are z_a W z_pos^T with z_pos from the momentum (target) encoder; repeated
    contrastive steps on one batch lower the loss."""
    curl = agent.CURL(CURLConfig(**SMALL, critic_lr=1e-9, actor_lr=1e-9))
    s = curl.init(jax.random.PRNGKey(5), OBS, A)
    batch, key = make_batch(5), jax.random.PRNGKey(6)
    k_obs, _, k_pos, _, _ = jax.random.split(key, 5)
    m = curl.modules(A)
    enc = lambda p, x: m.encoder.apply({"params": p}, x)  # noqa: E731
    z_a = enc(s.critic["encoder"], random_crop(k_obs, batch["obs"], SIZE))
    z_pos = enc(s.critic_target["encoder"], random_crop(k_pos, batch["obs"], SIZE))
    _, metrics = jax.jit(curl.update)(s, batch, key)
    by_hand = info_nce_loss(info_nce_logits(z_a, z_pos, s.w))
    assert float(metrics["curl_loss"]) == pytest.approx(float(by_hand), rel=1e-3)
    step = jax.jit(lambda s: curl.update(s, batch, key))
    losses = []
    for _ in range(20):
        s, metrics = step(s)
        losses.append(float(metrics["curl_loss"]))
    assert losses[-1] < 0.5 * losses[0]


@pytest.mark.slow
def test_update_many_equals_updates_one_by_one_and_traces_once(state):
    batches = jax.tree.map(lambda *x: jnp.stack(x), *[make_batch(i) for i in range(4)])
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    many, metrics = jax.jit(CURL.update_many)(state, batches, keys)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(s, b, k):
        return CURL.update(s, b, k)

    one = state
    for i in range(4):
        one, m = step(one, jax.tree.map(lambda x: x[i], batches), keys[i])
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], metrics), m, rtol=1e-4, atol=1e-5)
    chex.assert_trees_all_close(many, one, rtol=1e-4, atol=1e-5)
    assert metrics["counts"]["actor_loss"].tolist() == [0, 1, 0, 1]


@pytest.mark.slow
def test_cibc_over_curl_takes_the_critics_encoder_as_g_f(state):
    cibc = agent.CIBC(CURL, CIBCConfig(transfer_channels=8, transfer_every=1, encoder_adv_every=1))
    s = cibc.init(jax.random.PRNGKey(0), OBS, A)
    chex.assert_trees_all_equal(CURL.encoder_params(s.base), s.base.critic["encoder"])
    chex.assert_shape(CURL.encoder_view(make_batch()["obs"], jax.random.PRNGKey(0)), (B, SIZE, SIZE, 9))
    new, metrics = jax.jit(cibc.update)(s, make_batch(), jax.random.PRNGKey(1))
    assert np.isfinite(float(metrics["adv_total"])) and np.isfinite(float(metrics["curl_loss"]))
    with pytest.raises(ValueError, match="crops 24x24"):
        CURL.init(jax.random.PRNGKey(0), (20, 20, 9), A)


@pytest.mark.slow
def test_curl_learns_a_pixel_bandit():
    """tests/bandit.py's one-step pixel task (random policy: ~0.3)."""
    obs = (24, 24, 9)  # cropped to 16x16: smaller than the other tests' frames, for the slow lane's time
    curl = agent.CURL(CURLConfig(hidden_dim=64, feature_dim=16, image_size=16, actor_update_every=1,
                                 init_temperature=0.01))
    s = curl.init(jax.random.PRNGKey(11), obs, A)
    s, _ = bandit.train(curl, s, obs, A, bandit.ends_by_terminal)
    reward, random_reward = bandit.greedy_and_random_reward(curl, s, obs, A, bandit.ends_by_terminal)
    assert reward > 0.9, f"learned policy reward {reward:.3f}"
    assert reward > random_reward + 0.3
