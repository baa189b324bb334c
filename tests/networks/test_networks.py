"""Networks: the patch-matmul conv equals flax's conv with the same parameters."""
import chex
import jax
import jax.numpy as jnp
import pytest

from cibc_jax.networks import Encoder


@pytest.mark.parametrize("dtype, tol", [(jnp.float32, 1e-5), (jnp.bfloat16, 3e-2)])
def test_patch_convs_equal_xla_convs(dtype, tol):
    obs = jax.random.randint(jax.random.PRNGKey(0), (3, 32, 32, 9), 0, 256).astype(jnp.uint8)
    xla, patches = Encoder(dtype=dtype), Encoder(dtype=dtype, conv="patches")
    params = xla.init(jax.random.PRNGKey(1), obs)
    chex.assert_trees_all_equal_shapes(params, patches.init(jax.random.PRNGKey(1), obs))
    chex.assert_trees_all_close(patches.apply(params, obs), xla.apply(params, obs), atol=tol, rtol=tol)
    # ... and under vmap over seeds the patch version has no grouped conv.
    stacked = jax.tree.map(lambda x: jnp.stack([x, 2 * x]), params)
    jaxpr = str(jax.make_jaxpr(jax.vmap(patches.apply, in_axes=(0, None)))(stacked, obs))
    assert "feature_group_count=2" not in jaxpr
    assert "feature_group_count=2" in str(jax.make_jaxpr(jax.vmap(xla.apply, in_axes=(0, None)))(stacked, obs))


def test_uint8_and_unit_float_inputs_agree():
    obs = jax.random.randint(jax.random.PRNGKey(2), (2, 16, 16, 3), 0, 256).astype(jnp.uint8)
    enc = Encoder()
    params = enc.init(jax.random.PRNGKey(3), obs)
    chex.assert_trees_all_close(enc.apply(params, obs), enc.apply(params, obs.astype(jnp.float32) / 255), atol=1e-6)


def _q_values(module, features, action):
    params = module.init(jax.random.PRNGKey(0), features, action)
    # Scale the last layers up so that Q sits near 25, where a bf16 grid step is 1/8.
    params = jax.tree_util.tree_map_with_path(
        lambda path, p: p * 300.0 if any(getattr(k, "key", "") in ("out", "linear2", "q1_2", "q2_2") for k in path)
        else p, params)
    return module.apply(params, features, action)


@pytest.mark.parametrize("which", ["sac", "drqv2", "curl"])
def test_bf16_q_heads_end_in_float32(which):
    from cibc_jax.networks import Critic
    from cibc_jax.networks.curl import CURLQ
    from cibc_jax.networks.drqv2 import DrQCritic
    module = {"sac": Critic(64, 2, jnp.bfloat16), "drqv2": DrQCritic(50, 64, jnp.bfloat16),
              "curl": CURLQ(64, jnp.bfloat16)}[which]
    k = jax.random.split(jax.random.PRNGKey(1), 2)
    features = jax.random.normal(k[0], (256, 288 if which == "drqv2" else 50))
    action = jax.random.uniform(k[1], (256, 6), minval=-1, maxval=1)
    for q in _q_values(module, features, action):
        assert q.dtype == jnp.float32 and float(jnp.std(q)) > 1.0
        on_grid = q == q.astype(jnp.bfloat16).astype(jnp.float32)
        assert float(jnp.mean(on_grid)) < 0.1      # a bf16 output layer would put every value on it
