"""Waste the compiled update had and no longer has, each with the function and gradients unchanged:
CIBC's images made only in the branches of the steps that read them, AdaIN's statistics computed
once per batch, and a ReLU whose backward pass reads its output (one use of a conv's result)."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax import agent
from cibc_jax.agent.contrastive import (content_randomize, content_randomize_within, style_randomize,
                                        style_randomize_within)
from cibc_jax.config import CIBCConfig, SACConfig
from cibc_jax.networks.activations import relu

OBS, A, B = (32, 32, 9), 2, 8


@dataclasses.dataclass(frozen=True)
class MarkedSAC(agent.SAC):
    """SAC whose `encoder_view` leaves a mark in the program: a shift by 0 bits (the identity)."""

    def encoder_view(self, obs, key):
        view = agent.SAC.encoder_view(self, obs, key)
        return jax.lax.shift_left(view, jnp.zeros_like(view))


def _sub_jaxprs(params):
    for value in params.values():
        for v in value if isinstance(value, (tuple, list)) else (value,):
            if hasattr(v, "eqns"):
                yield v
            elif hasattr(v, "jaxpr") and hasattr(v.jaxpr, "eqns"):
                yield v.jaxpr


def places(jaxpr, primitive: str, path=()) -> list[tuple]:
    """Where `primitive` is bound in `jaxpr`: for each binding, the primitives of the sub-programs
    (cond, pjit, ...) it sits in, outermost first."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == primitive:
            found.append(path)
        for sub in _sub_jaxprs(eqn.params):
            found += places(sub, primitive, path + (eqn.primitive.name,))
    return found


def _batch():
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    return dict(obs=jax.random.randint(k[0], (B,) + OBS, 0, 256).astype(jnp.uint8),
                next_obs=jax.random.randint(k[1], (B,) + OBS, 0, 256).astype(jnp.uint8),
                action=jax.random.uniform(k[2], (B, A), minval=-1, maxval=1),
                reward=jax.random.uniform(k[3], (B,)), terminal=jnp.zeros((B,)))


@pytest.mark.parametrize("every", [(100, 100), (3, 5)])
def test_cibc_images_are_made_only_inside_the_branches_of_its_steps(every):
    """The images G_f trains on (the base's view of the batch, in [0, 1]) are made in the conds'
    branches that run CIBC's steps (1 update in `transfer_every`), never on every update."""
    transfer_every, adversary_every = every
    cibc = agent.CIBC(MarkedSAC(SACConfig(hidden_dim=32)),
                      CIBCConfig(transfer_channels=8, transfer_every=transfer_every, encoder_adv_every=adversary_every))
    state = jax.eval_shape(lambda: cibc.init(jax.random.PRNGKey(0), OBS, A))
    program = lambda base: jax.make_jaxpr(dataclasses.replace(cibc, base=base).update)(  # noqa: E731
        state, _batch(), jax.random.PRNGKey(1)).jaxpr
    assert places(program(agent.SAC(cibc.base.config)), "shift_left") == []   # the mark is the view's alone
    found = places(program(cibc.base), "shift_left")
    assert found, "the marked view is in the program"
    assert all("cond" in path for path in found), found
    # one cond for both steps when they fall together (the view made once there), one each otherwise
    assert len(found) == (1 if transfer_every == adversary_every else 2)


@pytest.mark.parametrize("every", [(1, 1), (1, 2)])
def test_cibc_update_is_the_update_with_the_images_made_first(every):
    """The whole update, views made in the branches, equals (bit for bit) the update written the old
    way: the base's view made first from the same key, then CIBC's steps on that array, then the base."""
    from cibc_jax.agent.sac_losses import to_unit
    cibc = agent.CIBC(agent.SAC(SACConfig(hidden_dim=32, augment="shift")),
                      CIBCConfig(transfer_channels=8, transfer_every=every[0], encoder_adv_every=every[1]))
    state, batch, key = cibc.init(jax.random.PRNGKey(0), OBS, A), _batch(), jax.random.PRNGKey(3)

    def made_first(state, batch, key):
        k_base, k_view, k_adversary, k_style, k_content = jax.random.split(key, 5)
        images = to_unit(cibc.base.encoder_view(batch["obs"], k_view))
        s, _ = cibc.cibc_update(state, images, k_adversary, k_style, k_content)
        base, _ = cibc.base.update_at(s.base, batch, k_base, None)
        return s.replace(base=base)
    new, _ = jax.jit(cibc.update)(state, batch, key)
    chex.assert_trees_all_equal(new, jax.jit(made_first)(state, batch, key))


def _maps():
    k = jax.random.split(jax.random.PRNGKey(4), 3)
    y = jax.random.normal(k[0], (6, 5, 4, 3)) * 2 + 1
    source = jnp.array([3, 3, 0, 3, 3, 3])
    return y, source, jax.random.uniform(k[1], (6, 1, 1, 1)), jax.random.normal(k[2], y.shape)


def test_adain_statistics_once_is_the_same_function_and_gradient():
    y, source, alpha, g = _maps()
    pairs = [(lambda y: style_randomize(y, y[source], alpha), lambda y: style_randomize_within(y, source, alpha)),
             (lambda y: content_randomize(y, y[source]), lambda y: content_randomize_within(y, source))]
    for gathered, once in pairs:
        chex.assert_trees_all_close(once(y), gathered(y), rtol=1e-6, atol=1e-6)
        grad = lambda f: jax.grad(lambda y: jnp.sum(f(y) * g))(y)  # noqa: E731
        chex.assert_trees_all_close(grad(once), grad(gathered), rtol=1e-5, atol=1e-5)
        # the statistics of the batch once (a mean and a variance: two sums), not also of its gather
        assert len(places(jax.make_jaxpr(gathered)(y).jaxpr, "reduce_sum")) == 4
        assert len(places(jax.make_jaxpr(once)(y).jaxpr, "reduce_sum")) == 2


def test_relu_is_jax_relu_in_value_and_gradient():
    x = jnp.array([-2.0, -0.0, 0.0, 1e-30, 3.0, jnp.nan, -jnp.inf, jnp.inf])
    chex.assert_trees_all_equal(relu(x), jax.nn.relu(x))
    chex.assert_trees_all_equal(jax.grad(lambda x: jnp.sum(relu(x) * 3))(x),
                                jax.grad(lambda x: jnp.sum(jax.nn.relu(x) * 3))(x))
    np.testing.assert_array_equal(jax.jvp(relu, (x,), (jnp.ones_like(x),))[1], [0, 0, 0, 1, 1, 0, 0, 1])
    assert relu(jnp.ones(2, jnp.bfloat16)).dtype == jnp.bfloat16


def _uses(jaxpr, var) -> int:
    return sum(v is var for eqn in jaxpr.eqns for v in eqn.invars)


@pytest.mark.parametrize("activation,uses", [(jax.nn.relu, 2), (relu, 1)])
def test_a_convs_result_has_one_use_in_the_gradient(activation, uses):
    """In the backward pass of conv -> ReLU, the conv's result feeds the ReLU only (XLA:GPU fuses a
    cuDNN conv with its bias and ReLU only then); `jax.nn.relu` reads it a second time for its mask."""
    x, w = jnp.ones((2, 8, 8, 3)), jnp.ones((3, 3, 3, 4))
    conv = lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), "VALID",  # noqa: E731
                                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    jaxpr = jax.make_jaxpr(jax.grad(lambda w: jnp.sum(activation(conv(x, w)) ** 2)))(w).jaxpr
    flat = [e for e in jaxpr.eqns if e.primitive.name == "conv_general_dilated"]
    forward = flat[0].outvars[0]
    assert _uses(jaxpr, forward) == uses   # the ReLU (a custom_jvp call), and jax.nn.relu's mask `gt`


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("activation,reads_output", [(jax.nn.relu, False), (relu, True)])
def test_the_compiled_backward_pass_reads_the_relus_output(activation, reads_output, dtype):
    """After XLA's simplifier (which turns `max(a, 0) > 0` back into `a > 0`), every mask of the
    compiled gradient of conv + bias -> ReLU still compares the ReLU's output, never the conv's."""
    import re
    x, w, b = jnp.ones((2, 8, 8, 3), dtype), jnp.ones((3, 3, 3, 4), dtype), jnp.ones((4,), dtype)
    conv = lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), "VALID",  # noqa: E731
                                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    loss = lambda w, b: jnp.sum(activation(conv(x, w) + b).astype(jnp.float32) ** 2)  # noqa: E731
    text = re.sub(r", metadata=\{[^}]*\}", "", jax.jit(jax.grad(loss, argnums=(0, 1))).lower(w, b).compile().as_text())
    made_by = dict(re.findall(r"(%[\w.-]+) = \S+ ([\w-]+)\(", text))
    compared = [made_by.get(name, "parameter") for name in re.findall(r" compare\((%[\w.-]+),", text)]
    assert compared, text
    assert (set(compared) == {"maximum"}) == reads_output, compared


@pytest.mark.parametrize("every", [(100, 100), (3, 5)])
def test_the_views_made_in_two_conds_pass_key_reuse_checking(every):
    """With a random view (SAC's shift) and the transfer and adversarial steps in conds of their own,
    each cond makes the view; the second from a clone of the key, so JAX's key-reuse checker passes."""
    cibc = agent.CIBC(agent.SAC(SACConfig(hidden_dim=32, augment="shift")),
                      CIBCConfig(transfer_channels=8, transfer_every=every[0], encoder_adv_every=every[1]))
    state = jax.eval_shape(lambda: cibc.init(jax.random.PRNGKey(0), OBS, A))
    with jax.debug_key_reuse(True):
        jax.jit(cibc.update).lower(state, _batch(), jax.random.key(0))
