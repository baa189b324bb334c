"""networks.tensor_cores: the padded and space-to-depth forms compute the plain conv's values and
gradients (float32, <= 1e-5), keep the parameters' shapes, and leave no conv operand off a multiple of 8."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax.networks import Encoder, TransferNet
from cibc_jax.networks.conv import Conv, SeedwiseConv, make_conv
from cibc_jax.networks.curl import CURLConvs
from cibc_jax.networks.drqv2 import DrQEncoder
from cibc_jax.networks.tensor_cores import (conv_channels, conv_in_layout, off_multiple, pad_channels, resolve,
                                            space_to_depth, space_to_depth_kernel)

TOL = dict(rtol=1e-5, atol=1e-5)
# Whole networks: the first conv's float32 rounding (another summation order) passes through three more
# convs, a Dense and LayerNorm's division by a small std before reaching the gradients.
NETWORK_TOL = dict(rtol=1e-4, atol=1e-4)


def plain_conv(strides, padding):
    return lambda x, k: jax.lax.conv_general_dilated(x, k, strides, padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))


def test_space_to_depth_by_hand():
    x = jnp.arange(2 * 4 * 6 * 3).reshape(2, 4, 6, 3)
    y = space_to_depth(x)
    chex.assert_shape(y, (2, 2, 3, 12))
    for p, q, r, s, c in [(0, 0, 0, 0, 0), (1, 2, 1, 0, 2), (0, 1, 1, 1, 1), (1, 1, 0, 1, 0)]:
        assert y[1, p, q, (2 * r + s) * 3 + c] == x[1, 2 * p + r, 2 * q + s, c]
    odd = space_to_depth(jnp.ones((1, 5, 3, 1)))      # a zero row and column first
    chex.assert_shape(odd, (1, 3, 2, 4))
    assert float(odd.sum()) == 15.0


def test_space_to_depth_kernel_by_hand():
    k = jnp.arange(1, 3 * 3 * 2 * 1 + 1, dtype=jnp.float32).reshape(3, 3, 2, 1)
    k2 = space_to_depth_kernel(k)
    chex.assert_shape(k2, (2, 2, 8, 1))
    for u, v, r, s, c in np.ndindex(2, 2, 2, 2, 2):
        expected = k[2 * u + r, 2 * v + s, c, 0] if (2 * u + r < 3 and 2 * v + s < 3) else 0.0
        assert k2[u, v, (2 * r + s) * 2 + c, 0] == expected
    # 9 of the 16 tap positions hold the kernel; the zeros are where the 3x3 kernel has none.
    assert int(jnp.count_nonzero(k2)) == 3 * 3 * 2


def test_pad_channels():
    x = jnp.ones((2, 3, 9))
    chex.assert_shape(pad_channels(x, -1), (2, 3, 16))
    assert float(pad_channels(x, -1)[..., 9:].sum()) == 0.0
    assert pad_channels(jnp.ones((2, 16)), -1).shape == (2, 16)
    chex.assert_shape(pad_channels(jnp.ones((36,)), 0), (40,))


@pytest.mark.parametrize("layout", ["pad", "s2d"])
@pytest.mark.parametrize("shape,kernel,strides,padding", [
    ((3, 84, 84, 9), (3, 3, 9, 32), (2, 2), "VALID"),   # the encoders' first conv
    ((2, 13, 11, 9), (3, 3, 9, 8), (2, 2), "VALID"),    # odd sides
    ((2, 12, 10, 9), (3, 3, 9, 8), (2, 2), "SAME"),
    ((2, 12, 12, 5), (2, 2, 5, 8), (2, 2), "VALID"),    # an even kernel
    ((2, 10, 10, 9), (3, 3, 9, 32), (1, 1), "SAME"),    # the transfer nets' first conv
    ((2, 10, 10, 32), (3, 3, 32, 9), (1, 1), "SAME"),   # and their last
    ((2, 9, 9, 32), (3, 3, 32, 32), (1, 1), "VALID"),   # already a multiple of 8: unchanged
])
def test_layouts_equal_the_plain_conv_in_values_and_gradients(layout, shape, kernel, strides, padding):
    kx, kk, kg = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.uniform(kx, shape)
    w = jax.random.normal(kk, kernel) / np.sqrt(np.prod(kernel[:3]))
    ref = plain_conv(strides, padding)(x, w)
    g = jax.random.normal(kg, ref.shape)

    def loss(fn):
        return lambda x, w: jnp.sum(fn(x, w) * g)
    ours = lambda x, w: conv_in_layout(plain_conv, x, w, strides, padding, layout)  # noqa: E731
    chex.assert_shape(ours(x, w), ref.shape)
    chex.assert_trees_all_close(ours(x, w), ref, **TOL)
    chex.assert_trees_all_close(jax.grad(loss(ours), argnums=(0, 1))(x, w),
                                jax.grad(loss(plain_conv(strides, padding)), argnums=(0, 1))(x, w), **TOL)


def _values_and_grads(fn, x, w, g):
    """fn(x, w) and the gradients of sum(fn(x, w) * g) in x and w, in one compiled program."""
    return jax.jit(lambda x, w: (fn(x, w), jax.grad(lambda x, w: jnp.sum(fn(x, w) * g), argnums=(0, 1))(x, w)))(x, w)


CASES_EXACT = [((2, 14, 12, 9), (3, 3, 9, 8), (2, 2), "VALID"), ((2, 13, 11, 9), (3, 3, 9, 8), (2, 2), "SAME"),
               ((2, 10, 10, 32), (3, 3, 32, 9), (1, 1), "SAME")]


@pytest.mark.parametrize("layout", ["pad", "s2d"])
@pytest.mark.parametrize("shape,kernel,strides,padding", CASES_EXACT)
def test_layouts_are_exact_on_integer_values(layout, shape, kernel, strides, padding):
    """Integer-valued inputs, kernels and cotangents small enough that every sum is exact in float32:
    the layouts' values and gradients equal the plain conv's with tolerance 0 (a wrong tap, a
    shifted block or a padded channel that leaks shows here, not only beyond 1e-5)."""
    kx, kk, kg = jax.random.split(jax.random.PRNGKey(7), 3)
    x = jax.random.randint(kx, shape, -3, 4).astype(jnp.float32)
    w = jax.random.randint(kk, kernel, -3, 4).astype(jnp.float32)
    plain = plain_conv(strides, padding)
    g = jax.random.randint(kg, plain(x, w).shape, -3, 4).astype(jnp.float32)
    ours = lambda x, w: conv_in_layout(plain_conv, x, w, strides, padding, layout)  # noqa: E731
    chex.assert_trees_all_equal(_values_and_grads(ours, x, w, g), _values_and_grads(plain, x, w, g))


def _bf16_ulps(a, b):
    """How many bfloat16 values lie between a and b, elementwise: their bit patterns as ordered
    integers (sign and magnitude to one line; -0 and +0 the same), so a power of two is no exception."""
    def ordered(x):
        bits = np.asarray(x).astype(jnp.bfloat16).view(np.uint16).astype(np.int32)
        return np.where(bits & 0x8000, -(bits & 0x7FFF), bits)
    return np.abs(ordered(a) - ordered(b))


def test_bf16_ulps_counts_representable_steps():
    one = jnp.array([1.0, 2.0, 0.0, -1.0], jnp.bfloat16)
    below = jnp.array([0.99609375, 1.984375, -0.0, -1.0078125], jnp.bfloat16)   # one step below 1, two below 2
    np.testing.assert_array_equal(_bf16_ulps(one, below), [1, 2, 0, 1])


@pytest.mark.parametrize("layout", ["pad", "s2d"])
@pytest.mark.parametrize("shape,kernel,strides,padding", CASES_EXACT)
def test_layouts_in_bfloat16_are_within_one_ulp(layout, shape, kernel, strides, padding):
    """bf16, what runs on a GPU: each output and gradient of a layout is within one bf16 ulp of the
    plain conv's (both accumulate in float32 and round once; only the order of the sum differs)."""
    kx, kk, kg = jax.random.split(jax.random.PRNGKey(8), 3)
    x = jax.random.uniform(kx, shape).astype(jnp.bfloat16)
    w = (jax.random.normal(kk, kernel) / np.sqrt(np.prod(kernel[:3]))).astype(jnp.bfloat16)
    plain = plain_conv(strides, padding)
    g = jax.random.normal(kg, plain(x, w).shape).astype(jnp.bfloat16)
    ours = lambda x, w: conv_in_layout(plain_conv, x, w, strides, padding, layout)  # noqa: E731
    ours, plain = _values_and_grads(ours, x, w, g), _values_and_grads(plain, x, w, g)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(plain)):
        assert a.dtype == jnp.bfloat16 and _bf16_ulps(a, b).max() <= 1


def test_resolve():
    assert resolve("auto", "cpu") == "plain" and resolve("auto", "gpu") == "s2d"
    assert resolve("pad", "cpu") == "pad"
    with pytest.raises(ValueError, match="conv layout"):
        resolve("fast")


MODULES = {
    "sac encoder": lambda layout: Encoder(num_filters=8, feature_dim=6, conv_layout=layout),
    "sac encoder, seedwise": lambda layout: Encoder(num_filters=8, feature_dim=6, conv="seedwise", conv_layout=layout),
    "drqv2 encoder": lambda layout: DrQEncoder(num_filters=8, conv_layout=layout),
    "curl convs": lambda layout: CURLConvs(num_filters=8, conv_layout=layout),
    "transfer net": lambda layout: TransferNet(channels=8, conv_layout=layout),
}


@pytest.mark.parametrize("name", list(MODULES))
@pytest.mark.parametrize("layout", ["pad", "s2d"])
def test_every_network_keeps_its_parameters_and_function(name, layout):
    x = jax.random.uniform(jax.random.PRNGKey(1), (3, 32, 32, 9))
    plain, ours = MODULES[name]("plain"), MODULES[name](layout)
    params = plain.init(jax.random.PRNGKey(2), x)
    chex.assert_trees_all_equal_shapes(params, ours.init(jax.random.PRNGKey(2), x))
    params = jax.tree.map(lambda p: p + 0.01, params)     # a non-zero bias too
    chex.assert_trees_all_close(ours.apply(params, x), plain.apply(params, x), **TOL)

    def loss(module):
        return lambda p, x: jnp.sum(jnp.sin(module.apply(p, x)))
    chex.assert_trees_all_close(jax.grad(loss(ours), argnums=(0, 1))(params, x),
                                jax.grad(loss(plain), argnums=(0, 1))(params, x), **NETWORK_TOL)


def test_make_conv_passes_the_layout():
    assert make_conv("xla", 4, layout="s2d").layout == "s2d"
    assert isinstance(make_conv("seedwise", 4, layout="pad"), SeedwiseConv)
    assert Conv(4).layout == "plain"


def test_vmapped_seedwise_conv_in_s2d_equals_each_seed_alone():
    x = jax.random.uniform(jax.random.PRNGKey(3), (2, 4, 16, 16, 9))
    module = Encoder(num_filters=8, feature_dim=6, conv="seedwise", conv_layout="s2d")
    params = jax.vmap(module.init, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(4), 2), x[0])
    together = jax.vmap(module.apply)(params, x)
    for s in range(2):
        alone = Encoder(num_filters=8, feature_dim=6, conv_layout="plain").apply(
            jax.tree.map(lambda p: p[s], params), x[s])
        chex.assert_trees_all_close(together[s], alone, **TOL)


def test_conv_channels_reads_the_compiled_program():
    x, w = jnp.ones((8, 12, 12, 9)), jnp.ones((3, 3, 9, 32))

    def program(layout):
        f = lambda x, w: jnp.sum(conv_in_layout(Conv.conv, x, w, (2, 2), "VALID", layout) ** 2)  # noqa: E731
        return jax.jit(jax.grad(f, argnums=(0, 1))).lower(x, w).compile().as_text()
    plain = conv_channels(program("plain"))
    assert len(plain) == 3      # forward, the input's and the kernel's gradient
    assert {c["channels"][0] for c in plain} >= {9} and len(off_multiple(plain)) == 3
    s2d = conv_channels(program("s2d"))
    assert len(s2d) == 3 and off_multiple(s2d) == []
    assert any(c["kernel"][:3] == (2, 2, 40) for c in s2d)


def _agent_and_batches(agent_name: str, layout: str, transfer_every: int, n: int):
    """A small CIBC agent over `agent_name` (its walker config) in `layout`, its fresh state, and `n`
    replay-like batches of 16 with their keys."""
    import dataclasses

    from cibc_jax.agent import make_agent
    from cibc_jax.config import CIBCConfig
    from cibc_jax.config.defaults import defaults_for

    cfg = defaults_for(agent_name, "walker_walk", cibc=True)
    size = 40 if agent_name == "curl" else 32
    base = dict(hidden_dim=32, conv_layout=layout, **({"image_size": 32} if agent_name == "curl" else {}))
    agent = make_agent(dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, **base), cibc=CIBCConfig(
        transfer_channels=8, transfer_every=transfer_every, encoder_adv_every=transfer_every)))
    obs_shape, b = (size, size, 9), 16
    k = jax.random.split(jax.random.PRNGKey(5), 5)
    batches = dict(obs=jax.random.randint(k[0], (n, b) + obs_shape, 0, 256).astype(jnp.uint8),
                   next_obs=jax.random.randint(k[1], (n, b) + obs_shape, 0, 256).astype(jnp.uint8),
                   action=jax.random.uniform(k[2], (n, b, 6), minval=-1, maxval=1),
                   reward=jax.random.uniform(k[3], (n, b)), terminal=jnp.zeros((n, b)),
                   discount=jnp.full((n, b), 0.99), agent_steps=jnp.arange(n) * 2)
    batches = {key: batches[key] for key in agent.batch_spec.keys}
    return agent, agent.init(jax.random.PRNGKey(6), obs_shape, 6), batches, jax.random.split(k[4], n)


@pytest.mark.slow
@pytest.mark.parametrize("agent_name", ["sac"])   # DrQ-v2's and CURL's encoders: the network tests above
def test_one_update_is_the_same_in_every_layout(agent_name):
    """Learning unchanged, step by step: one full update (critic, actor, temperature, both transfer
    nets, the encoder's adversarial step) from the same state, batch and key gives the plain
    layout's losses in `s2d` and `pad` (float32). (Its new parameters are no test: Adam's first
    step is lr * g / (|g| + eps), which rounding flips where a gradient is near zero; the networks'
    gradients are compared directly above.)"""
    def step(layout):
        agent, state, batches, keys = _agent_and_batches(agent_name, layout, 1, 1)
        _, metrics = jax.jit(agent.update)(state, jax.tree.map(lambda x: x[0], batches), keys[0])
        return {name: v for name, v in metrics.items() if name != "counts"}
    plain = step("plain")
    assert float(plain["style_infonce"]) != 0.0 and float(plain["adv_total"]) != 0.0
    for layout in ("s2d", "pad"):
        chex.assert_trees_all_close(step(layout), plain, rtol=1e-4, atol=1e-5)


def _gpu_fixture(name: str) -> str:
    import os
    with open(os.path.join(os.path.dirname(__file__), "hlo", f"{name}.hlo")) as f:
        return f.read()


def test_conv_channels_reads_cudnn_calls_of_a_gpu_program():
    """On a GPU every convolution is a cuDNN custom-call (no `convolution` op is left): each is read
    with the forward convolution's shapes, whichever of them its operands and result are."""
    text = _gpu_fixture("s2d")
    assert " convolution(" not in text
    convs = conv_channels(text)
    assert [c["kind"] for c in convs] == ["__cudnn$convBiasActivationForward", "__cudnn$convForward",
                                          "__cudnn$convBackwardInput", "__cudnn$convBackwardFilter"]
    backward_input, backward_filter = convs[2], convs[3]
    assert (backward_input["x"], backward_input["y"]) == ((512, 41, 41, 32), (512, 39, 39, 32))
    assert (backward_filter["x"], backward_filter["kernel"]) == ((512, 42, 42, 40), (32, 2, 2, 40))
    assert backward_filter["channels"] == (40, 40, 32, 32) and backward_filter["batch"] == 512
    assert off_multiple(convs) == []          # cuBLAS's gemm beside them is not a convolution
    plain = conv_channels(_gpu_fixture("plain"))
    assert [c["channels"][0] for c in off_multiple(plain)] == [9, 9]


def test_conv_channels_refuses_a_cudnn_call_it_cannot_read():
    text = _gpu_fixture("plain").replace("dim_labels=", "labels=", 1)
    with pytest.raises(ValueError, match="cudnn-conv-bias-activation.1"):
        conv_channels(text)


def test_conv_channels_reads_names_without_percent_and_refuses_what_it_does_not_know():
    text = _gpu_fixture("s2d")
    assert [c["channels"] for c in conv_channels(text.replace("%", ""))] == [c["channels"] for c in conv_channels(text)]
    with pytest.raises(ValueError, match="convForwardGraph"):      # a cuDNN conv target not in its table
        conv_channels(text.replace('convForward"', 'convForwardGraph"'))
    with pytest.raises(ValueError, match="read 3 of the module's 4"):  # a call its line pattern misses
        conv_channels("\n".join(line.replace("custom-call(", "custom-call (") if "%cudnn-conv.2 =" in line else line
                                 for line in text.splitlines()))


def test_conv_channels_reads_a_whole_gpu_compiled_update():
    """The real thing, not an excerpt: the SAC base's update (B=512, bf16, s2d; 100 updates of
    `update_many`) as XLA compiled it on an H100 (`experiments/hlo_dump.py`, jax 0.11.2, commit
    2dc61bc). Every convolution is read, none is off a multiple of 8, and every forward one is
    cuDNN's fused conv+bias+ReLU (`networks.activations.relu` leaves a conv's output one use, which
    that fusion needs). A frozen module: it tests the reading of a real GPU program, not today's agent."""
    import gzip
    import os
    path = os.path.join(os.path.dirname(__file__), "hlo", "update_sac_s2d_bf16_h100.hlo.gz")
    with gzip.open(path, "rt") as f:
        text = f.read()
    assert " convolution(" not in text
    convs = conv_channels(text)
    kinds = [c["kind"] for c in convs]
    assert len(convs) == 38 and off_multiple(convs) == []
    assert kinds.count("__cudnn$convBiasActivationForward") == 24 and "__cudnn$convForward" not in kinds
    assert text.count('"activation_mode":"kRelu"') == 24
