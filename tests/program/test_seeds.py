"""Seeds on one device (map / vmap) and over devices: independence, equality with one seed alone."""
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax import agent
from cibc_jax.program import seeds
from cibc_jax.config import ConfigError
from cibc_jax.program import loop
from test_agent import OBS, A, make_batch, make_cibc

CIBC = make_cibc(transfer_every=2, encoder_adv_every=2)


@pytest.fixture(scope="module")
def states():
    # One compiled program: op by op, the vmapped init compiles ~150 small ones (~40 s cold).
    return jax.jit(lambda keys: seeds.init_seeds(CIBC, keys, OBS, A))(jax.random.split(jax.random.PRNGKey(3), 2))


@pytest.fixture(scope="module")
def batches():
    batch = make_batch()
    return jax.tree.map(lambda x: jnp.stack([x, x[::-1]]), batch)


@pytest.mark.slow
def test_init_seeds_stacks_independent_agents_with_one_counter(states):
    assert states.step.shape == () and states.base.step.shape == ()
    kernel = states.base.critic["encoder"]["conv0"]["kernel"]
    chex.assert_shape(kernel, (2, 3, 3, 9, 32))
    assert not np.allclose(kernel[0], kernel[1])


@pytest.mark.slow
def test_vmap_gives_independent_agents_and_keeps_conds(states, batches):
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    update = seeds.update_seeds("vmap", CIBC)
    new, metrics = jax.jit(update)(states, batches, keys)
    chex.assert_shape(metrics["critic_loss"], (2,))
    assert new.step.shape == () and int(new.step) == 1
    kernel = new.base.critic["encoder"]["conv0"]["kernel"]
    assert not np.allclose(kernel[0], kernel[1])
    # Unscheduled parts stay real conditionals under vmap (no select that runs them anyway).
    assert str(jax.make_jaxpr(update)(states, batches, keys)).count("cond[") >= 4


@pytest.mark.slow
@pytest.mark.parametrize("kind,conv", [("map", "xla"), ("vmap", "seedwise")])
def test_seed_loop_equals_each_seed_alone(states, batches, kind, conv):
    # CIBC's steps after update 5: within these 3 updates the comparison is to float rounding (an
    # adversarial step's first Adam step would magnify that: test_agent's update_many test).
    # vmap with seedwise convs is the seed-batched program: every seed's update is the one-seed
    # program's (the parameters are the same modules', so the states are shared).
    late = make_cibc(sac=dict(conv_impl=conv), transfer_every=5, encoder_adv_every=5)
    mapped = jax.jit(seeds.update_seeds(kind, late))
    alone_update = jax.jit(make_cibc(transfer_every=5, encoder_adv_every=5).update)
    new = states
    for i in range(3):
        new, metrics = mapped(new, batches, jax.random.split(jax.random.PRNGKey(10 + i), 2))
    assert new.step.shape == () and int(new.step) == 3
    for seed in range(2):
        alone = seeds.first_seed(jax.tree.map(lambda x: x[seed:seed + 1], states.replace(
            step=None, base=states.base.replace(step=None))), CIBC.shared_axes(states))
        alone = alone.replace(step=states.step, base=alone.base.replace(step=states.base.step))
        for i in range(3):
            keys = jax.random.split(jax.random.PRNGKey(10 + i), 2)
            alone, _ = alone_update(alone, jax.tree.map(lambda x: x[seed], batches), keys[seed])
        # To rounding (Adam's first steps, g / (|g| + 1e-8), turn 1e-9 noise in tiny gradients into ~1e-6).
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[seed], new.base.critic), alone.base.critic,
                                    rtol=1e-4, atol=1e-5)
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[seed], new.style), alone.style, rtol=1e-4, atol=1e-5)
        other = jax.tree.map(lambda x: x[1 - seed], new.base.critic["encoder"])
        assert max(jax.tree.leaves(jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))),
                                                other, alone.base.critic["encoder"]))) > 0.05
    if kind == "vmap":
        hlo = mapped.lower(states, batches, jax.random.split(jax.random.PRNGKey(4), 2)).as_text()
        assert "batch_group_count = 1" in hlo and not re.search(r"(feature|batch)_group_count = [2-9]", hlo)
        return
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    mapped_jaxpr = str(jax.make_jaxpr(seeds.update_seeds("map", CIBC))(states, batches, keys))
    vmapped_jaxpr = str(jax.make_jaxpr(seeds.update_seeds("vmap", CIBC))(states, batches, keys))
    # vmap turns every conv into a grouped one (one group per seed); map keeps plain convs.
    assert "feature_group_count=2" in vmapped_jaxpr
    assert "feature_group_count=2" not in mapped_jaxpr and "feature_group_count=1" in mapped_jaxpr
    assert mapped_jaxpr.count("cond[") >= 4
    with pytest.raises(ValueError, match="'vmap' or 'map'"):
        seeds.over_seeds("pmap", CIBC.update, CIBC.shared_axes)


@pytest.mark.slow
@pytest.mark.parametrize("kind", seeds.KINDS)
def test_act_over_seeds_uses_each_seeds_agent(states, batches, kind):
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    policies = loop.policies(CIBC, states, 2)
    actions = seeds.act_seeds(kind, CIBC, deterministic=True)(policies, batches["obs"], keys)
    chex.assert_shape(actions, (2, batches["obs"].shape[1], A))
    for seed in range(2):
        alone = jax.tree.map(lambda x: x[seed], policies)
        chex.assert_trees_all_close(actions[seed], CIBC.act(alone, batches["obs"][seed], keys[seed], True),
                                    rtol=1e-5, atol=1e-6)


def test_device_counts_and_uneven_seeds():
    four = ["d0", "d1", "d2", "d3"]
    assert seeds.resolve_devices("all", 4, four) == four
    assert seeds.resolve_devices("all", 6, four) == four[:3]   # the most devices that divide 6 seeds
    assert seeds.resolve_devices("all", 1, four) == four[:1]
    assert seeds.resolve_devices(2, 6, four) == four[:2]
    with pytest.raises(ConfigError, match="do not divide"):
        seeds.resolve_devices(4, 6, four)
    with pytest.raises(ConfigError, match="4 device"):
        seeds.resolve_devices(8, 8, four)


def test_seed_specs_split_leading_axes_and_replicate_scalars():
    from jax.sharding import PartitionSpec
    specs = seeds.seed_specs({"per_seed": jnp.zeros((4, 3)), "counter": jnp.zeros(())})
    assert specs == {"per_seed": PartitionSpec("seed"), "counter": PartitionSpec()}
