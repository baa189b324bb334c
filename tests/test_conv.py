"""networks.conv: SeedwiseConv computes nn.Conv's function, and under vmap stays plain convs."""
import re

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import pytest

from cibc_jax.networks.conv import SeedwiseConv, seedwise_conv

GROUPED = re.compile(r"(feature|batch)_group_count=([2-9]|\d\d+)")


@pytest.mark.parametrize("strides,padding", [((2, 2), "VALID"), ((1, 1), "SAME")])
def test_seedwise_conv_is_nn_conv(strides, padding):
    x = jax.random.uniform(jax.random.PRNGKey(0), (3, 11, 11, 9))
    ref = nn.Conv(8, (3, 3), strides=strides, padding=padding)
    ours = SeedwiseConv(8, (3, 3), strides, padding)
    params = ref.init(jax.random.PRNGKey(1), x)
    params = jax.tree.map(lambda p: p + 0.1, params)      # a non-zero bias too
    assert jax.tree.structure(params) == jax.tree.structure(ours.init(jax.random.PRNGKey(1), x))
    chex.assert_trees_all_close(ours.apply(params, x), ref.apply(params, x), rtol=1e-5, atol=1e-5)

    def loss(module):
        return lambda p, x: jnp.sum(jnp.sin(module.apply(p, x)))
    chex.assert_trees_all_close(jax.grad(loss(ours), argnums=(0, 1))(params, x),
                                jax.grad(loss(ref), argnums=(0, 1))(params, x), rtol=1e-4, atol=1e-5)


def test_vmapped_seedwise_conv_has_no_grouped_convs_and_each_seeds_gradient():
    seeds, conv = 3, seedwise_conv((2, 2), "VALID")
    k = jax.random.split(jax.random.PRNGKey(2), 2)
    x = jax.random.normal(k[0], (seeds, 4, 9, 9, 5))
    w = jax.random.normal(k[1], (seeds, 3, 3, 5, 6))

    def plain(x, w):
        return jax.lax.conv_general_dilated(x, w, (2, 2), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    def grads(f):
        return jax.vmap(jax.grad(lambda w, x: jnp.sum(jnp.cos(f(x, w))), argnums=(0, 1)))
    ours = grads(conv)(w, x)
    # The grouped conv vmap makes of a plain one is the reference; seed by seed, unbatched, too.
    chex.assert_trees_all_close(ours, grads(plain)(w, x), rtol=1e-4, atol=1e-4)
    for s in range(seeds):
        alone = jax.grad(lambda w, x: jnp.sum(jnp.cos(plain(x, w))), argnums=(0, 1))(w[s], x[s])
        chex.assert_trees_all_close(jax.tree.map(lambda g: g[s], ours), alone, rtol=1e-4, atol=1e-4)
    text = str(jax.make_jaxpr(grads(conv))(w, x))
    assert not GROUPED.search(text)
    assert GROUPED.search(str(jax.make_jaxpr(grads(plain))(w, x)))
    # One plain conv per seed: forward plus both cotangents (the input's and the kernel's).
    # (the compiled program: the vjp's unused primal is gone)
    hlo = jax.jit(grads(conv)).lower(w, x).compile().as_text()
    assert len(re.findall(r"= \S+ convolution\(", hlo)) == 3 * seeds
    assert not re.search(r"(feature|batch)_group_count=([2-9]|\d\d)", hlo)


def test_seedwise_conv_with_shared_weights_or_inputs():
    conv = seedwise_conv((1, 1), "SAME")
    x = jax.random.normal(jax.random.PRNGKey(3), (2, 4, 6, 6, 3))
    w = jax.random.normal(jax.random.PRNGKey(4), (3, 3, 3, 4))
    ref = jax.vmap(lambda x: jax.lax.conv_general_dilated(x, w, (1, 1), "SAME",
                                                          dimension_numbers=("NHWC", "HWIO", "NHWC")))(x)
    chex.assert_trees_all_close(jax.vmap(conv, in_axes=(0, None))(x, w), ref, rtol=1e-5, atol=1e-5)
    ws = jnp.stack([w, 2 * w])
    out = jax.vmap(conv, in_axes=(None, 0))(x[0], ws)
    chex.assert_trees_all_close(out[1], 2 * out[0], rtol=1e-5, atol=1e-5)
