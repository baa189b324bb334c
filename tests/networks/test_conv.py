"""networks.conv: SeedwiseConv computes nn.Conv's function, and under vmap stays plain convs; Conv
computes it too, with its gradients in canonical layout inside loops (XLA:CPU's fast path)."""
import re

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax.networks.conv import Conv, SeedwiseConv, canonical_grad_conv, make_conv, seedwise_conv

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


# Input sizes that the strides do not divide (the last rows no output reads) and SAME's uneven pads.
@pytest.mark.parametrize("shape,strides,padding", [((3, 11, 11, 9), (2, 2), "VALID"), ((2, 12, 10, 9), (2, 2), "VALID"),
                                                   ((3, 9, 9, 5), (1, 1), "VALID"), ((2, 8, 8, 4), (1, 1), "SAME"),
                                                   ((2, 10, 9, 3), (2, 2), "SAME")])
def test_canonical_grad_conv_is_nn_conv_in_values_and_gradients(shape, strides, padding):
    x = jax.random.uniform(jax.random.PRNGKey(0), shape)
    ref = nn.Conv(6, (3, 3), strides=strides, padding=padding)
    ours = Conv(6, (3, 3), strides, padding)
    params = ref.init(jax.random.PRNGKey(1), x)
    ours_params = ours.init(jax.random.PRNGKey(1), x)
    chex.assert_trees_all_equal(ours_params, params)  # the same names, shapes and initial values
    params = jax.tree.map(lambda p: p + 0.1, params)
    chex.assert_trees_all_close(ours.apply(params, x), ref.apply(params, x), rtol=1e-6, atol=1e-6)

    def loss(module):
        return lambda p, x: jnp.sum(jnp.sin(3 * module.apply(p, x)))
    chex.assert_trees_all_close(jax.grad(loss(ours), argnums=(0, 1))(params, x),
                                jax.grad(loss(ref), argnums=(0, 1))(params, x), rtol=1e-5, atol=1e-5)


def test_canonical_gradients_by_hand_on_a_one_channel_conv():
    # y[i] = sum_k x[i + k] w[k] (a 1-D 3-tap VALID conv as a 1x3 window): dL/dw[k] = sum_i g[i] x[i + k],
    # dL/dx[j] = sum_k g[j - k] w[k], here with g = 1 everywhere (L = sum y).
    x = jnp.arange(1.0, 7.0).reshape(1, 1, 6, 1)
    w = jnp.array([1.0, -2.0, 3.0]).reshape(1, 3, 1, 1)
    conv = canonical_grad_conv((1, 1), "VALID")
    dx, dw = jax.grad(lambda x, w: jnp.sum(conv(x, w)), argnums=(0, 1))(x, w)
    np.testing.assert_allclose(dw.ravel(), [1 + 2 + 3 + 4, 2 + 3 + 4 + 5, 3 + 4 + 5 + 6])
    np.testing.assert_allclose(dx.ravel(), [1, 1 - 2, 1 - 2 + 3, 1 - 2 + 3, -2 + 3, 3])


def test_inside_a_loop_the_gradient_convs_stay_in_canonical_layout():
    """What makes it fast on XLA:CPU: under lax.map nn.Conv's gradients compile to convolutions in
    other layouts (01oi kernels, f01b inputs), Conv's to NHWC/HWIO ones only (dim_labels b01f_01io)."""
    x = jax.random.uniform(jax.random.PRNGKey(0), (2, 4, 11, 11, 9))
    params = nn.Conv(8, (3, 3), strides=(2, 2)).init(jax.random.PRNGKey(1), x[0])

    def program(module):
        grad = jax.grad(lambda p, x: jnp.sum(jnp.sin(module.apply(p, x))), argnums=(0, 1))
        return jax.jit(lambda p, x: jax.lax.map(lambda xi: grad(p, xi), x)).lower(params, x).compile().as_text()

    def layouts(text):
        return set(re.findall(r"convolution\(.*?dim_labels=(\S+?)[,\s]", text))
    assert layouts(program(Conv(8, (3, 3), (2, 2)))) == {"b01f_01io->b01f"}
    assert layouts(program(nn.Conv(8, (3, 3), strides=(2, 2)))) - {"b01f_01io->b01f"}  # (why Conv exists)


def test_make_conv_gives_conv_on_the_cpu_with_init_arguments():
    assert jax.default_backend() == "cpu"
    made = make_conv("xla", 4, (1, 1), "VALID", kernel_init=nn.initializers.ones)
    assert isinstance(made, Conv) and isinstance(make_conv("seedwise", 4), SeedwiseConv)
    params = made.init(jax.random.PRNGKey(0), jnp.ones((1, 5, 5, 2)))
    assert float(params["params"]["kernel"].min()) == 1.0
