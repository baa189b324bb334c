"""The README's "Add CIBC to your own JAX agent" example, run as written (at a smaller batch), and
what it promises: the encoder moves only on CIBC's steps, by the adversarial step alone."""
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax.agent import portable
from cibc_jax.config import CIBCConfig
from test_agent import assert_equal_but_for_tiny_gradients
from paths import TESTS

README = os.path.join(TESTS, "..", "README.md")


def readme_example() -> str:
    text = open(README).read()
    section = text[text.index("### Add CIBC to your own JAX agent"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_example_runs_and_moves_the_encoder_on_cibcs_steps():
    code = readme_example()
    assert len(code.strip().splitlines()) <= 22
    code = code.replace("jnp.zeros((32, 84, 84, 9), jnp.uint8)", "jax.random.randint(jax.random.key(9), (8, 24, 24, 9), 0, 256).astype(jnp.uint8)")
    code = code.replace("config=CIBCConfig()", "config=CIBCConfig(transfer_channels=8, transfer_every=2, encoder_adv_every=2)")
    space = {}
    exec(compile(code, "README example", "exec"), space)
    update, encoder, aux, obs = space["update"], space["encoder"], space["aux"], space["obs"]
    first, aux1, m1 = update(encoder, aux, obs, jax.random.key(3))       # call 1: not due
    second, aux2, m2 = update(first, aux1, obs, jax.random.key(4))       # call 2: transfer + adversarial
    same = jax.tree.map(lambda a, b: bool(jnp.all(a == b)), encoder, first)
    assert all(jax.tree.leaves(same)) and float(m1["counts"]["adv_total"]) == 0
    moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), first, second)
    assert all(jax.tree.leaves(moved)) and float(m2["counts"]["adv_total"]) == 1
    assert np.isfinite(float(m2["adv_total"])) and int(aux2.step) == 2 and aux2.base is None
    # The encoder moved by CIBC's adversarial step (against the transfer nets as updated first), as
    # computed by hand, but for Adam's first-step magnification of gradients near its epsilon.
    cibc = space["cibc"]
    s = aux1.replace(base=first, step=aux1.step + 1)
    k_adv, k_style, k_content = jax.random.split(jax.random.key(4), 3)
    s, _ = cibc.transfer_step(s, obs / 255.0, k_style, k_content)
    by_hand, _ = cibc.adversarial_step(s, obs / 255.0, k_adv)
    assert_equal_but_for_tiny_gradients(by_hand.base, second)


def test_bad_observation_shape_is_a_clear_error():
    cibc = portable.make(lambda p, x: x.reshape(x.shape[0], -1)[:, :4] * p, feature_dim=4, config=CIBCConfig())
    with pytest.raises(ValueError, match="obs_shape"):
        portable.init(cibc, jax.random.key(0), jnp.ones(()), (24, 24))
