"""DrQ-v2 (agent/drqv2.py) against facebookresearch/drqv2: layer sizes, the std schedule, the
truncated-normal sampler, the critic target by hand, the update's parts, and a learning check."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax import agent
from cibc_jax.agent import drqv2 as drq_lib
from cibc_jax.config import CIBCConfig, DrQV2Config

import bandit

OBS = (24, 24, 9)
A = 2
B = 8
SMALL = dict(hidden_dim=32, feature_dim=16)
DRQ = agent.DrQV2(DrQV2Config(**SMALL))


def make_batch(seed=0, b=B, agent_steps=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 5)
    return dict(obs=jax.random.randint(k[0], (b,) + OBS, 0, 256).astype(jnp.uint8),
                next_obs=jax.random.randint(k[1], (b,) + OBS, 0, 256).astype(jnp.uint8),
                action=jax.random.uniform(k[2], (b, A), minval=-1, maxval=1),
                reward=jax.random.uniform(k[3], (b,)),
                discount=0.99 * jax.random.bernoulli(k[4], 0.8, (b,)).astype(jnp.float32),
                agent_steps=jnp.int32(agent_steps))


@pytest.fixture(scope="module")
def state():
    return DRQ.init(jax.random.PRNGKey(0), OBS, A)


def _linear(n_in, n_out):
    return n_in * n_out + n_out


def test_parameter_counts_equal_the_reference_layers():
    """Counted from drqv2.py's layer definitions at 84x84, frame stack 3, walker's 6 actions:
    Encoder: Conv2d(9, 32, 3, stride=2) and 3 x Conv2d(32, 32, 3, stride=1) (repr_dim 32*35*35);
    Actor: trunk Linear(repr_dim, 50) + LayerNorm(50), policy Linear(50, 1024), Linear(1024, 1024),
    Linear(1024, A); Critic: the same trunk, and Q1, Q2 each Linear(50 + A, 1024), Linear(1024, 1024),
    Linear(1024, 1)."""
    a, repr_dim = 6, 32 * 35 * 35
    shapes = jax.eval_shape(lambda k: agent.DrQV2().init(k, (84, 84, 9), a), jax.random.PRNGKey(0))
    encoder = _linear(9 * 9, 32) + 3 * _linear(32 * 9, 32)
    trunk = _linear(repr_dim, 50) + 2 * 50
    policy = _linear(50, 1024) + _linear(1024, 1024) + _linear(1024, a)
    q = _linear(50 + a, 1024) + _linear(1024, 1024) + _linear(1024, 1)
    assert agent.count_params(shapes.encoder) == encoder == 30_368
    assert agent.count_params(shapes.actor) == trunk + policy
    assert agent.count_params(shapes.critic) == trunk + 2 * q
    assert agent.count_params(shapes.critic_target) == trunk + 2 * q
    assert trunk == 1_960_150


def test_std_schedule_is_the_references_linear_schedule():
    c = DrQV2Config(std_start=1.0, std_end=0.1, std_steps=100)
    got = [float(drq_lib.std_schedule(c, s)) for s in (0, 50, 100, 1000)]
    np.testing.assert_allclose(got, [1.0, 0.55, 0.1, 0.1], rtol=1e-6)


def test_truncated_sample_clips_the_noise_clamps_the_value_and_passes_gradients_straight_through():
    key = jax.random.PRNGKey(3)
    mean = jnp.array([[0.0, 0.95, -0.99]])
    noise = jax.random.normal(key, mean.shape)
    unclipped = drq_lib.truncated_sample(key, mean, 1.0, None)
    np.testing.assert_allclose(unclipped, np.clip(mean + noise, -1 + 1e-6, 1 - 1e-6), rtol=1e-6)
    clipped = drq_lib.truncated_sample(key, mean, 1.0, 0.3)
    np.testing.assert_allclose(clipped, np.clip(mean + np.clip(noise, -0.3, 0.3), -1 + 1e-6, 1 - 1e-6), rtol=1e-6)
    big = drq_lib.truncated_sample(key, jnp.full((1, 3), 5.0), 0.1, None)
    np.testing.assert_allclose(big, 1 - 1e-6)
    # The clamp is straight-through: d sample / d mean is 1 even where the value was clamped.
    grad = jax.grad(lambda m: jnp.sum(drq_lib.truncated_sample(key, m, 0.1, 0.3)))(jnp.full((1, 3), 5.0))
    np.testing.assert_array_equal(grad, 1.0)


def test_the_critic_target_by_hand(state):
    """target = r + discount_n * min(Q1', Q2')(f(s'), a'), a' from the policy at f(s') with clipped
    noise, Q' the target critic and f the online encoder (no shift at pad 0)."""
    drq = agent.DrQV2(DrQV2Config(**SMALL, shift_pad=0, std_steps=100))
    s = drq.init(jax.random.PRNGKey(1), OBS, A)
    s = s.replace(critic_target=jax.tree.map(lambda x: x + 0.01, s.critic_target))  # target != online
    batch, key = make_batch(1, agent_steps=50), jax.random.PRNGKey(7)
    _, metrics = jax.jit(drq.update)(s, batch, key)
    m = drq.modules(A)
    k_target = jax.random.split(key, 4)[2]
    next_h = m.encoder.apply({"params": s.encoder}, batch["next_obs"])
    mean = m.actor.apply({"params": s.actor}, next_h)
    a_next = np.clip(mean + np.clip(0.55 * jax.random.normal(k_target, mean.shape), -0.3, 0.3), -1 + 1e-6, 1 - 1e-6)
    tq1, tq2 = m.critic.apply({"params": s.critic_target}, next_h, jnp.asarray(a_next))
    target = np.asarray(batch["reward"]) + np.asarray(batch["discount"]) * np.minimum(tq1, tq2)
    q1, q2 = m.critic.apply({"params": s.critic}, m.encoder.apply({"params": s.encoder}, batch["obs"]),
                            batch["action"])
    assert float(metrics["target_q"]) == pytest.approx(float(target.mean()), rel=1e-5)
    assert float(metrics["critic_loss"]) == pytest.approx(
        float(np.mean((q1 - target) ** 2) + np.mean((q2 - target) ** 2)), rel=1e-5)
    assert float(metrics["std"]) == pytest.approx(0.55)


def test_one_update_moves_each_part_as_the_reference_does(state):
    batch = make_batch(2)
    new, _ = jax.jit(DRQ.update)(state, batch, jax.random.PRNGKey(3))
    for part in ("encoder", "actor", "critic"):
        changed = jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.any(x != y)), getattr(new, part),
                                               getattr(state, part)))
        assert all(changed), part
    # The target critic follows the updated critic by tau (critic_target_tau 0.01), every update.
    tau = DRQ.config.critic_tau
    chex.assert_trees_all_close(new.critic_target, jax.tree.map(lambda t, o: (1 - tau) * t + tau * o,
                                                                state.critic_target, new.critic), rtol=1e-6)
    assert int(new.step) == 1 and int(new.agent_steps) == 0


def test_the_actor_loss_reaches_neither_encoder_nor_critic(state):
    """The actor trains on the stop-gradient features of obs (`obs.detach()` in the reference)."""
    m, batch = DRQ.modules(A), make_batch(3)
    h = m.encoder.apply({"params": state.encoder}, batch["obs"])

    def actor_loss(encoder, critic):
        feats = jax.lax.stop_gradient(m.encoder.apply({"params": encoder}, batch["obs"]))
        action = drq_lib.truncated_sample(jax.random.PRNGKey(0), m.actor.apply({"params": state.actor}, feats), 0.5,
                                          0.3)
        return -jnp.mean(jnp.minimum(*m.critic.apply({"params": jax.lax.stop_gradient(critic)}, h, action)))

    g_enc, g_critic = jax.grad(actor_loss, argnums=(0, 1))(state.encoder, state.critic)
    assert all(not jnp.any(x != 0) for x in jax.tree.leaves((g_enc, g_critic)))


def test_act_deterministic_is_the_mean_and_exploration_follows_the_schedule(state):
    obs = make_batch(4)["obs"]
    policy = DRQ.policy_params(state)
    m = DRQ.modules(A)
    mean = m.actor.apply({"params": state.actor}, m.encoder.apply({"params": state.encoder}, obs))
    chex.assert_trees_all_close(DRQ.act(policy, obs, jax.random.PRNGKey(0), True), mean)
    early = DRQ.act(policy, obs, jax.random.PRNGKey(0))
    late = DRQ.act(policy.replace(agent_steps=jnp.int32(10 ** 7)), obs, jax.random.PRNGKey(0))
    assert bool(jnp.all(jnp.abs(early) < 1)) and bool(jnp.all(jnp.abs(late) < 1))
    # Same noise draw, std 1.0 at step 0 and 0.1 at the schedule's end: 10x closer to the mean.
    inside = np.abs(np.asarray(late)) < 0.99
    np.testing.assert_allclose(np.asarray(late - mean)[inside],
                               0.1 * np.asarray(jax.random.normal(jax.random.PRNGKey(0), mean.shape))[inside],
                               rtol=1e-4, atol=1e-6)
    assert agent.count_params(policy) == agent.count_params((state.encoder, state.actor)) + 1


@pytest.mark.slow
def test_update_many_equals_updates_one_by_one_and_traces_once(state):
    batches = jax.tree.map(lambda *x: jnp.stack(x), *[make_batch(i, agent_steps=10 * i) for i in range(3)])
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    many, metrics = jax.jit(DRQ.update_many)(state, batches, keys)
    one = state

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(s, b, k):
        return DRQ.update(s, b, k)

    for i in range(3):
        one, m = step(one, jax.tree.map(lambda x: x[i], batches), keys[i])
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], metrics), m, rtol=1e-5, atol=1e-6)
    chex.assert_trees_all_close(many, one, rtol=1e-5, atol=1e-6)
    assert int(many.agent_steps) == 20


@pytest.mark.slow
def test_cibc_over_drqv2_uses_encoder_and_critic_trunk_as_g_f(state):
    cibc = agent.CIBC(DRQ, CIBCConfig(transfer_channels=8, transfer_every=1, encoder_adv_every=1))
    s = cibc.init(jax.random.PRNGKey(0), OBS, A)
    params = DRQ.encoder_params(s.base)
    assert set(params) == {"encoder", "trunk"}
    z = DRQ.features(params, make_batch()["obs"])
    chex.assert_shape(z, (B, SMALL["feature_dim"]))
    assert float(jnp.max(jnp.abs(z))) <= 1.0  # LayerNorm then tanh
    new, metrics = jax.jit(cibc.update)(s, make_batch(), jax.random.PRNGKey(1))
    assert np.isfinite(float(metrics["adv_total"])) and np.isfinite(float(metrics["critic_loss"]))
    assert not np.array_equal(np.asarray(new.base.critic["trunk"]["linear"]["kernel"]),
                              np.asarray(s.base.critic["trunk"]["linear"]["kernel"]))
    chex.assert_trees_all_equal(DRQ.encoder_params(DRQ.with_encoder_params(s.base, params)), params)


@pytest.mark.slow
def test_drqv2_learns_a_pixel_bandit():
    """tests/bandit.py's one-step pixel task, ended by a discount of 0 (random policy: ~0.3)."""
    drq = agent.DrQV2(DrQV2Config(hidden_dim=64, feature_dim=16, lr=1e-3, std_steps=100, shift_pad=2))
    s = drq.init(jax.random.PRNGKey(11), OBS, A)
    s, _ = bandit.train(drq, s, OBS, A, bandit.ends_by_discount)
    reward, random_reward = bandit.greedy_and_random_reward(drq, s, OBS, A, bandit.ends_by_discount)
    assert reward > 0.9, f"learned policy reward {reward:.3f}"
    assert reward > random_reward + 0.3
