"""The compiled programs take their data as arguments: tracing the training program and every
benchmark's timed function captures almost no constants (a captured array is copied into the
program and slows lowering; at the benchmarks' sizes that was 6.5 GB)."""
import dataclasses
import importlib.util
import os
import sys

import jax
import jax.numpy as jnp
import pytest

from cibc_jax import envs
from cibc_jax.program import loop
from cibc_jax.run import driver as runner
from cibc_jax.run import prepare
from cibc_jax.agent import make_agent
from cibc_jax.program.schedule import make_schedule
from tiny import TINY
from paths import TESTS

HERE = TESTS
EXPERIMENTS = os.path.join(HERE, "..", "experiments")
sys.path.insert(0, EXPERIMENTS)
import timing  # noqa: E402

LIMIT = 4 * 2**20  # the MJX model and the renderer's tables are about 1 MB


def _load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(EXPERIMENTS, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_helper_sees_captured_arrays():
    big = jnp.ones((500, 500))
    assert timing.captured_constant_bytes(lambda x: x + big.sum(), jnp.zeros(())) == big.nbytes
    inside_a_scan = lambda x: jax.lax.scan(lambda c, _: (c + big[0, 0], None), x, length=2)[0]  # noqa: E731
    assert timing.captured_constant_bytes(inside_a_scan, jnp.zeros(())) == big.nbytes
    assert timing.captured_constant_bytes(lambda x, b: x + b.sum(), jnp.zeros(()), big) == 0


@pytest.fixture(scope="module")
def tiny_program():
    cfg = dataclasses.replace(TINY, seeds=1)
    env = envs.make(cfg.task, **cfg.env_kwargs())
    agent = make_agent(cfg)
    layout = prepare.layout_of(cfg, make_schedule(cfg), env)
    # A carry of the fresh carry's shapes and dtypes, all zeros: tracing needs no more, and building
    # the real one compiled its program (~20 s) for nothing.
    shapes = jax.eval_shape(loop.init_carry_program(agent, env, layout, cfg.replay_capacity, cfg.seed))
    carry = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return cfg, env, agent, layout, carry


@pytest.mark.slow
def test_the_training_program_captures_under_a_few_mb(tiny_program):
    cfg, env, agent, layout, carry = tiny_program
    chunk = loop.make_chunk(agent, env, layout)
    assert timing.captured_constant_bytes(chunk, carry, jnp.int32(1), jnp.bool_(True)) < LIMIT


@pytest.mark.slow
def test_bench_train_stages_capture_under_a_few_mb(tiny_program):
    cfg, env, agent, layout, carry = tiny_program
    bench_train = _load("bench_train")
    for name, (fn, init, operands) in bench_train.stage_functions(agent, env, layout, cfg, carry).items():
        assert timing.captured_constant_bytes(bench_train.scanned(fn), init, *operands) < LIMIT, name


@pytest.mark.slow
def test_bench_env_and_bench_seeds_capture_under_a_few_mb(tiny_program):
    cfg, env, agent, layout, carry = tiny_program
    bench_env = _load("bench_env")
    # Shapes are all a trace needs: computing these inputs eagerly compiled ~1,100 small programs (~60 s).
    states = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), 2))
    for mode in ("physics", "render"):
        rollout = bench_env.rollout_function(env, mode, 2, 3)
        assert timing.captured_constant_bytes(rollout, states, jax.random.PRNGKey(1)) < LIMIT, mode
    bench_seeds = _load("bench_seeds")
    from cibc_jax.program import seeds
    from test_agent import make_batch, make_cibc
    cibc = make_cibc()
    states = jax.eval_shape(lambda keys: seeds.init_seeds(cibc, keys, (32, 32, 9), 2),
                            jax.random.split(jax.random.PRNGKey(2), 2))
    batches = jax.eval_shape(lambda: jax.tree.map(lambda x: jnp.stack([x, x]), make_batch()))
    run = bench_seeds.update_cycle("map", cibc, 2, 3)
    assert timing.captured_constant_bytes(run, states, batches, jax.random.PRNGKey(3)) < 2**20


@pytest.mark.slow
def test_bench_update_captures_nothing_big():
    bench_update = _load("bench_update")
    from cibc_jax import agent as agent_module
    obs_shape = (32, 32, 9)
    for variant in ("baseline", "full"):
        run, state, cycle = bench_update.cycle_setup(agent_module, variant, "float32", 32, obs_shape, 2)
        batches = jax.eval_shape(lambda: bench_update.random_batches(jax.random.PRNGKey(0), cycle, 16, obs_shape, 2))
        keys = jax.random.split(jax.random.PRNGKey(1), cycle)
        assert timing.captured_constant_bytes(run, state, batches, keys) < 2**20, variant
