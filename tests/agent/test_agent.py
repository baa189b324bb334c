"""The agents: SAC (the base) and CIBC over it. Gradient directions, schedule, tracing, ablations, precision."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cibc_jax import agent
from cibc_jax.agent import cibc as cibc_lib
from cibc_jax.agent import sac as sac_lib
from cibc_jax.agent.sac_losses import to_unit
from cibc_jax.config import CIBCConfig, SACConfig

import bandit

OBS = (32, 32, 9)
A = 2
B = 8
SMALL_SAC = dict(hidden_dim=64)
SMALL_CIBC = dict(transfer_channels=8)


def make_cibc(sac=None, **cibc):
    """CIBC on SAC at test sizes."""
    return agent.CIBC(agent.SAC(SACConfig(**{**SMALL_SAC, **(sac or {})})), CIBCConfig(**{**SMALL_CIBC, **cibc}))


CIBC = make_cibc()


def make_batch(seed=0, b=B):
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return dict(obs=jax.random.randint(k[0], (b,) + OBS, 0, 256).astype(jnp.uint8),
                next_obs=jax.random.randint(k[1], (b,) + OBS, 0, 256).astype(jnp.uint8),
                action=jax.random.uniform(k[2], (b, A), minval=-1, maxval=1),
                reward=jax.random.uniform(k[3], (b,)),
                terminal=jnp.zeros((b,)))


@pytest.fixture(scope="module")
def batch():
    return make_batch()


@pytest.fixture(scope="module")
def state():
    return CIBC.init(jax.random.PRNGKey(0), OBS, A)


def assert_equal_but_for_tiny_gradients(a, b, lr=1e-3):
    """Two trees computed by different programs after an Adam step: equal to rounding except where a
    gradient sat near Adam's 1e-8 epsilon and g / (|g| + eps) turned 1e-9 noise into part of a step
    (under 1% of the entries, each by less than two steps: +lr and -lr where the sign flipped)."""
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        diff = np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))
        assert np.mean(diff > 1e-5) < 0.01 and diff.max() < 2 * lr, (np.mean(diff > 1e-5), diff.max())


def _sac_parts(s):
    return CIBC.base.parts(s.base.action_size)


def test_init_structure_and_bad_input(state):
    base = state.base
    assert set(base.critic) == {"encoder", "q"} and state.w_style.shape == (50, 50)
    assert set(state.adversary_opt_state[0].mu) == {"encoder", "w_style"}
    assert set(state.content) == {"net", "w"} and set(state.style) == {"net"}
    chex.assert_trees_all_close(base.critic_target["encoder"], base.critic["encoder"])
    assert float(jnp.exp(base.log_alpha)) == pytest.approx(0.1)
    conv0 = base.critic["encoder"]["conv0"]["kernel"]
    chex.assert_shape(conv0, (3, 3, 9, 32))
    chex.assert_shape(base.critic["encoder"]["fc"]["kernel"], (9 * 9 * 32, 50))  # 32->15->13->11->9
    with pytest.raises(ValueError, match="obs_shape"):
        CIBC.init(jax.random.PRNGKey(0), (32, 32), A)
    with pytest.raises(ValueError, match="transfer_every"):
        CIBCConfig(transfer_every=0)
    with pytest.raises(ValueError, match="--no-cibc"):
        CIBCConfig(style=False, content=False)
    agent.check_agent(CIBC)
    agent.check_agent(CIBC.base)


def test_act_shapes_and_bounds(state, batch):
    policy = CIBC.policy_params(state)
    a = CIBC.act(policy, batch["obs"], jax.random.PRNGKey(1))
    chex.assert_shape(a, (B, A))
    assert (jnp.abs(a) <= 1).all()
    det = CIBC.act(policy, batch["obs"][0], jax.random.PRNGKey(1), deterministic=True)
    chex.assert_shape(det, (A,))
    chex.assert_trees_all_close(det, CIBC.act(policy, batch["obs"][0], jax.random.PRNGKey(2), True))
    # What acting reads is the critic's convs and the actor (with its own head) only: evaluation copies just this.
    convs = {k: v for k, v in state.base.critic["encoder"].items() if k.startswith("conv")}
    assert set(policy.encoder) == set(convs) and set(state.base.actor) == {"head", "mlp"}
    assert agent.count_params(policy) == agent.count_params(convs) + agent.count_params(state.base.actor)


def _style_args(state, batch):
    return state.base.critic["encoder"], state.w_style, to_unit(batch["obs"]), jax.random.PRNGKey(5)


def test_style_step_increases_style_infonce(state, batch):
    enc, w, images, key = _style_args(state, batch)
    p = CIBC.parts
    before = cibc_lib.style_loss(p, state.style, enc, w, images, key)
    style, _, _ = jax.jit(lambda s: cibc_lib.style_update(p, s, enc, w, images, key))(state)
    after = cibc_lib.style_loss(p, style, enc, w, images, key)
    assert float(after) > float(before)


def test_content_step_decreases_content_infonce(state, batch):
    enc, images, key = state.base.critic["encoder"], to_unit(batch["obs"]), jax.random.PRNGKey(6)
    p = CIBC.parts
    before = cibc_lib.content_loss(p, state.content, enc, images, key)
    content, _, _ = jax.jit(lambda s: cibc_lib.content_update(p, s, enc, images, key))(state)
    after = cibc_lib.content_loss(p, content, enc, images, key)
    assert float(after) < float(before)


def test_the_encoder_adversarial_step_decreases_l_total(state, batch):
    key, images = jax.random.PRNGKey(7), to_unit(batch["obs"])
    params = {"encoder": state.base.critic["encoder"], "w_style": state.w_style}

    def l_total(p):
        return CIBC.adversarial_loss(state, p, images, key)[0]

    grads = jax.grad(l_total)(params)
    assert float(jnp.abs(grads["encoder"]["conv0"]["kernel"]).sum()) > 0
    assert float(jnp.abs(grads["w_style"]).sum()) > 0
    stepped, metrics = jax.jit(CIBC.adversarial_step)(state, images, key)
    after = {"encoder": stepped.base.critic["encoder"], "w_style": stepped.w_style}
    assert float(l_total(after)) < float(l_total(params))
    assert float(metrics["adv_total"]) == pytest.approx(float(l_total(params)), rel=1e-5)
    # By hand: L_total = lambda_1 L_adv_s + lambda_2 L_adv_c (eq. 15).
    c = CIBC.config
    assert float(metrics["adv_total"]) == pytest.approx(
        c.adv_style_weight * float(metrics["adv_style"]) + c.adv_content_weight * float(metrics["adv_content"]),
        rel=1e-5)
    chex.assert_trees_all_equal(stepped.base.critic["q"], state.base.critic["q"])  # only G_f and W_s move


@pytest.mark.slow
def test_one_update_follows_algorithm_1s_order(batch):
    """Transfer nets first (against G_f as it was), then the encoder's adversarial step (against
    the new transfer nets), then the base's critic and actor (on G_f after its adversarial step)."""
    cibc = make_cibc(transfer_every=1, encoder_adv_every=1)
    s0 = cibc.init(jax.random.PRNGKey(3), OBS, A)
    key = jax.random.PRNGKey(30)
    new, _ = jax.jit(cibc.update)(s0, batch, key)
    k_base, k_view, k_adversary, k_style, k_content = jax.random.split(key, 5)
    images = to_unit(cibc.base.encoder_view(batch["obs"], k_view))
    by_hand, _ = cibc.transfer_step(s0, images, k_style, k_content)
    by_hand, _ = cibc.adversarial_step(by_hand, images, k_adversary)
    base, _ = cibc.base.update(by_hand.base, batch, k_base)
    chex.assert_trees_all_close(new.style, by_hand.style, rtol=1e-5, atol=1e-6)
    for got, want in ((new.w_style, by_hand.w_style), (new.base.critic, base.critic), (new.base.actor, base.actor)):
        assert_equal_but_for_tiny_gradients(got, want)
    # Out of order it differs everywhere: the base update before the transfer and adversarial steps.
    wrong, _ = cibc.base.update(s0.base, batch, k_base)
    assert np.mean(np.abs(np.asarray(wrong.critic["encoder"]["fc"]["kernel"])
                          - np.asarray(new.base.critic["encoder"]["fc"]["kernel"])) > 1e-5) > 0.1


@pytest.mark.slow
def test_parameters_move_only_in_the_steps_of_their_own_loss(batch):
    """W_s and G_f's adversarial share have their own optimiser step: between adversarial updates
    W_s stays bit for bit, and CIBC's update is exactly the base's update."""
    cibc = make_cibc(transfer_every=3, encoder_adv_every=3)
    step = jax.jit(cibc.update)
    base_step = jax.jit(cibc.base.update)
    s = cibc.init(jax.random.PRNGKey(2), OBS, A)
    history = [s]
    for i in range(5):
        s, _ = step(s, make_batch(i), jax.random.PRNGKey(20 + i))
        history.append(s)
    w = [np.asarray(h.w_style) for h in history]
    content_w = [np.asarray(h.content["w"]) for h in history]
    np.testing.assert_array_equal(w[0], w[1]); np.testing.assert_array_equal(w[1], w[2])  # noqa: E702
    assert not np.array_equal(w[2], w[3])                                                    # update 3: adversarial
    np.testing.assert_array_equal(w[3], w[4]); np.testing.assert_array_equal(w[4], w[5])  # noqa: E702
    np.testing.assert_array_equal(content_w[3], content_w[4])
    for i in (0, 1, 3, 4):  # the non-adversarial updates (1, 2, 4, 5): the base's update alone
        k_base = jax.random.split(jax.random.PRNGKey(20 + i), 5)[0]
        alone, _ = base_step(history[i].base, make_batch(i), k_base)
        chex.assert_trees_all_equal(alone.critic, history[i + 1].base.critic)
        chex.assert_trees_all_equal(alone.critic_opt_state, history[i + 1].base.critic_opt_state)


def test_fifty_critic_steps_decrease_the_critic_loss(state, batch):
    sac = CIBC.base
    _, losses = _sac_parts(state)
    key = jax.random.PRNGKey(8)

    def loss_of(s):
        return losses.critic_loss(s.critic, s.critic_target, s.actor, s.log_alpha, batch,
                                  jax.random.split(key)[0])[0]

    @jax.jit
    def fifty(s):
        def body(s, _):
            critic, opt_state, _, _ = sac.critic_step(s, batch, key)
            return s.replace(critic=critic, critic_opt_state=opt_state), None
        return jax.lax.scan(body, s, length=50)[0]

    base = sac.init(jax.random.PRNGKey(0), OBS, A)
    assert float(loss_of(fifty(base))) < 0.5 * float(loss_of(base))


def test_actor_loss_gradients_into_the_encoder_are_exactly_zero(state, batch):
    _, losses = _sac_parts(state)
    base = state.base

    def through_encoder(critic):  # the actor's conv features come from the critic's convs
        features = losses.convs(critic["encoder"], batch["obs"])
        return losses.actor_loss(base.actor, critic, base.log_alpha, features, jax.random.PRNGKey(9))[0]

    grads = jax.grad(through_encoder)(base.critic)
    for leaf in jax.tree.leaves(grads["encoder"]):
        assert not jnp.any(leaf != 0)
    features = losses.convs(base.critic["encoder"], batch["obs"])
    actor_grads = jax.grad(lambda p: losses.actor_loss(p, base.critic, base.log_alpha, features,
                                                       jax.random.PRNGKey(9))[0])(base.actor)
    assert any(float(jnp.abs(g).sum()) > 0 for g in jax.tree.leaves(actor_grads))


def test_the_actor_step_reuses_the_critic_steps_features(batch):
    """DrQ-v2's reuse: the actor trains on the critic step's stop-gradient conv features of `obs`
    (the convs before this update's critic step), so `obs` is encoded once per update."""
    sac = CIBC.base
    s = sac.init(jax.random.PRNGKey(0), OBS, A)
    s = s.replace(step=jnp.int32(sac.config.actor_update_every - 1))  # the next update runs the actor
    new, _ = sac.update(s, batch, jax.random.PRNGKey(4))
    m, losses = sac.parts(A)
    keys = sac_lib.update_keys(jax.random.PRNGKey(4))
    features = losses.convs(s.critic["encoder"], batch["obs"])
    by_hand = sac_lib.actor_update(m, losses, s, new.critic, features, keys["actor"])[0]
    chex.assert_trees_all_close(new.actor, by_hand, rtol=1e-5, atol=1e-6)
    convs = str(jax.make_jaxpr(lambda c, f: sac_lib.actor_update(m, losses, s, c, f, keys["actor"]))(
        new.critic, features)).count("conv_general_dilated")
    assert convs == 0  # no encoder pass in the actor step


@pytest.mark.slow
@pytest.mark.parametrize("every", [5, 3])
def test_update_many_equals_updates_one_by_one(batch, every):
    """Blocks with a static actor/target schedule compute what one-by-one updates compute.

    With no CIBC step among the four updates (every=5) the two agree to float rounding. With
    CIBC's steps due at update 3 (every=3) rounding is magnified by the adversarial optimiser's
    first Adam step, g / (|g| + 1e-8): about a third of G_f's gradients there are below 1e-8, so
    noise of order 1e-9 moves those weights by up to half of one 1e-3 step (measured: 5.8e-4);
    there the metrics are compared at 1%, and the counts exactly."""
    cibc = make_cibc(transfer_every=every, encoder_adv_every=every)
    s0 = cibc.init(jax.random.PRNGKey(2), OBS, A)
    batches = jax.tree.map(lambda x: jnp.stack([x, x[::-1], x, x[::-1]]), batch)
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    many, metrics = jax.jit(cibc.update_many)(s0, batches, keys)
    one, update = s0, jax.jit(cibc.update)  # one jitted function: a jit per call would trace and lower 4 times
    tolerance = dict(rtol=1e-5, atol=1e-6) if every == 5 else dict(rtol=1e-2, atol=1e-3)
    for i in range(4):
        one, m = update(one, jax.tree.map(lambda x: x[i], batches), keys[i])
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], metrics), m, **tolerance)
    if every == 5:
        # The actor's own head (2,592 x 50 inputs here) has gradients near 1e-8 too: Adam's first step
        # lifts their rounding to ~1e-5 on a handful of entries (measured 7.9e-6 on 2 of 129,600); a
        # step out of schedule would move every entry by ~1e-3.
        chex.assert_trees_all_close(many, one, rtol=1e-5, atol=5e-5)
    assert metrics["counts"]["actor_loss"].tolist() == [0, 1, 0, 1]
    assert metrics["counts"]["style_infonce"].tolist() == ([0, 0, 1, 0] if every == 3 else [0, 0, 0, 0])
    # Inside blocks of two the actor/target parts are static: fewer conds than one update each.
    conds_many = str(jax.make_jaxpr(cibc.update_many)(s0, batches, keys)).count("cond[")
    conds_one = str(jax.make_jaxpr(cibc.update)(s0, batch, keys[0])).count("cond[")
    assert conds_many < 2 * conds_one


def test_update_traces_once(state, batch):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(s, b, k):
        return CIBC.update(s, b, k)

    s = state
    for i in range(3):
        s, metrics = step(s, batch, jax.random.PRNGKey(i))
    assert int(s.step) == 3 and int(s.base.step) == 3
    assert np.isfinite(float(metrics["critic_loss"]))


@pytest.mark.slow
def test_schedule_runs_each_part_when_due(batch):
    cibc = make_cibc(transfer_every=3, encoder_adv_every=2)
    s0 = cibc.init(jax.random.PRNGKey(1), OBS, A)
    step = jax.jit(cibc.update)
    s1, m1 = step(s0, batch, jax.random.PRNGKey(1))   # update 1: critic only
    chex.assert_trees_all_close(s1.base.actor, s0.base.actor)
    chex.assert_trees_all_close(s1.style, s0.style)
    assert float(m1["adv_total"]) == 0 and float(m1["actor_loss"]) == 0
    s2, m2 = step(s1, batch, jax.random.PRNGKey(2))   # update 2: + actor, targets, adversarial
    assert float(m2["adv_total"]) > 0
    with pytest.raises(AssertionError):
        chex.assert_trees_all_close(s2.base.actor, s1.base.actor)
    with pytest.raises(AssertionError):
        chex.assert_trees_all_close(s2.base.critic_target, s1.base.critic_target)
    chex.assert_trees_all_close(s2.content, s0.content)
    s3, m3 = step(s2, batch, jax.random.PRNGKey(3))   # update 3: + transfer nets
    assert float(m3["style_infonce"]) > 0 and float(m3["content_infonce"]) > 0
    with pytest.raises(AssertionError):
        chex.assert_trees_all_close(s3.style, s2.style)
    chex.assert_trees_all_close(s3.base.actor, s2.base.actor)


def _conv_count(ag, batch):
    s = ag.init(jax.random.PRNGKey(0), OBS, A)
    return str(jax.make_jaxpr(ag.update)(s, batch, jax.random.PRNGKey(0))).count("conv_general_dilated"), s


@pytest.mark.parametrize("style, content", [(None, None), pytest.param(True, False, marks=pytest.mark.slow),
                                            pytest.param(False, True, marks=pytest.mark.slow)])
def test_ablations_remove_networks_and_compute(batch, style, content):
    full_convs, full = _conv_count(CIBC, batch)
    ag = CIBC.base if style is None else make_cibc(style=style, content=content)
    convs, s = _conv_count(ag, batch)
    if style is not None:
        assert (s.style is None) == (not style) and (s.content is None) == (not content)
        assert (s.w_style is not None) == style
    assert agent.count_params(s) < agent.count_params(full)
    assert convs < full_convs
    _, metrics = jax.jit(ag.update)(s, batch, jax.random.PRNGKey(0))
    assert ("style_infonce" in metrics) == bool(style) and ("content_infonce" in metrics) == bool(content)
    assert ("adv_total" in metrics) == (style is not None)


@pytest.mark.slow
def test_bf16_compute_keeps_fp32_params_and_losses(batch):
    cibc = make_cibc(sac=dict(compute_dtype="bfloat16"))
    s = cibc.init(jax.random.PRNGKey(0), OBS, A)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(s.base.critic))
    s2, metrics = jax.jit(cibc.update)(s, batch, jax.random.PRNGKey(0))
    assert metrics["critic_loss"].dtype == jnp.float32 and np.isfinite(float(metrics["critic_loss"]))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(s2.base.critic))
    jaxpr = str(jax.make_jaxpr(cibc.update)(s, batch, jax.random.PRNGKey(0)))
    assert "bf16" in jaxpr


@pytest.mark.slow
def test_shift_augmentation_shifts_obs_and_next_obs_independently_by_at_most_pad(batch):
    pad = 4
    shifted = sac_lib.augment_batch(SACConfig(**SMALL_SAC, augment="shift", shift_pad=pad), batch,
                                    jax.random.PRNGKey(3))
    assert sac_lib.augment_batch(SACConfig(**SMALL_SAC), batch, jax.random.PRNGKey(3)) is batch
    offsets = {}
    for name in ("obs", "next_obs"):
        original, out = np.asarray(batch[name]), np.asarray(shifted[name])
        assert out.shape == original.shape and out.dtype == np.uint8
        padded = np.pad(original, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
        found = []
        for i in range(B):
            hits = [(dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
                    if np.array_equal(padded[i, dy:dy + OBS[0], dx:dx + OBS[1]], out[i])]
            assert hits, f"{name}[{i}] is not a crop of its padded image shifted by at most {pad} px"
            found.append(hits[0])
        offsets[name] = found
        # It moved: most images are not where they were (offset (pad, pad) is the identity).
        assert sum(off != (pad, pad) for off in found) >= B // 2
        assert not np.array_equal(out, original)
    assert offsets["obs"] != offsets["next_obs"]  # independent shifts, as in DrQ
    chex.assert_trees_all_equal(shifted["action"], batch["action"])
    # The update trains on the augmented batch: same key, different result than without.
    shift = agent.SAC(SACConfig(**SMALL_SAC, augment="shift"))
    none = agent.SAC(SACConfig(**SMALL_SAC))
    _, m_shift = jax.jit(shift.update)(shift.init(jax.random.PRNGKey(0), OBS, A), batch, jax.random.PRNGKey(0))
    _, m_none = jax.jit(none.update)(none.init(jax.random.PRNGKey(0), OBS, A), batch, jax.random.PRNGKey(0))
    assert float(m_shift["critic_loss"]) != float(m_none["critic_loss"])


def test_temperature_rises_below_the_target_entropy_and_falls_above(state):
    _, losses = _sac_parts(state)
    log_alpha = state.base.log_alpha
    target = -A
    low_entropy_log_prob = jnp.full((B,), -target + 1.0)   # entropy -log_prob = target - 1
    high_entropy_log_prob = jnp.full((B,), -target - 1.0)
    grad_low = jax.grad(losses.alpha_loss)(log_alpha, low_entropy_log_prob)
    grad_high = jax.grad(losses.alpha_loss)(log_alpha, high_entropy_log_prob)
    assert float(grad_low) < 0 < float(grad_high)  # descent raises alpha when entropy is too low
    # By hand: alpha * (-log_prob - target) = 0.1 * (-(2 + 1) + 2) = -0.1.
    assert float(losses.alpha_loss(log_alpha, low_entropy_log_prob)) == pytest.approx(-0.1, rel=1e-5)


@pytest.mark.slow
def test_update_under_key_reuse_checking(state, batch):
    with jax.debug_key_reuse(True):  # checked as the programs are traced
        s, _ = jax.jit(CIBC.update)(state, batch, jax.random.key(0))
        jax.jit(CIBC.act)(CIBC.policy_params(s), batch["obs"], jax.random.key(1))


@pytest.mark.slow
def test_agent_learns_a_pixel_bandit():
    """An honest learning check on tests/bandit.py's one-step pixel task (random policy: ~0.3)."""
    cibc = make_cibc(sac=dict(actor_update_every=1, init_temperature=0.01), transfer_every=25, encoder_adv_every=25)
    obs = (24, 24, 9)  # smaller frames than the other tests': 300 updates here are the slow lane's longest wait
    s = cibc.init(jax.random.PRNGKey(11), obs, A)
    s, metrics = bandit.train(cibc, s, obs, A, bandit.ends_by_terminal, steps=300)
    assert np.isfinite(np.asarray(metrics["critic_loss"])).all()
    reward, random_reward = bandit.greedy_and_random_reward(cibc, s, obs, A, bandit.ends_by_terminal)
    assert reward > 0.9, f"learned policy reward {reward:.3f}"
    assert reward > random_reward + 0.3
