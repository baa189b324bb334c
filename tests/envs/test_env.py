"""The env API: jit/vmap, determinism, retracing, action handling, rewards, truncation, auto-reset."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax import envs
from conftest import cached_env

H = W = 32
TASK = "cartpole_balance"  # the cheapest task to compile; at action repeat 8, 125 agent steps per episode


@pytest.fixture(scope="module")
def env():
    return cached_env(TASK, height=H, width=W, action_repeat=8)


@pytest.fixture(scope="module")
def short_env():
    # 4 agent steps per episode, to reach the time limit and auto-reset quickly.
    return cached_env(TASK, height=H, width=W, episode_length=32, action_repeat=8)


@pytest.fixture(scope="module")
def jit_reset(env):
    return jax.jit(env.reset)


@pytest.fixture(scope="module")
def jit_step(env):
    return jax.jit(env.step)


def test_properties(env):
    assert env.task == TASK
    assert env.action_size == 1
    assert env.observation_shape == (H, W, 9)
    assert env.control_timestep == pytest.approx(0.01)
    assert env.action_repeat == 8 and env.max_agent_steps == 125
    assert envs.TASKS[:3] == ("walker_stand", "walker_walk", "walker_run")


def test_default_action_repeats():
    """PlaNet's values for CURL's six tasks, 2 (DrQ-v2's) for every other."""
    from cibc_jax.envs.tasks import REGISTRY
    planet = {"cartpole_swingup": 8, "finger_spin": 2, "reacher_easy": 4, "cheetah_run": 4, "walker_walk": 2,
              "ball_in_cup_catch": 4}
    assert set(planet) <= set(envs.TASKS)
    for name, factory in REGISTRY.items():
        assert factory().action_repeat == planet.get(name, 2), name
        assert factory().task_name == name


def test_reset_shapes_and_dtypes(env, jit_reset):
    state = jit_reset(jax.random.PRNGKey(0))
    chex.assert_shape(state.obs, (H, W, 9))
    assert state.obs.dtype == jnp.uint8
    chex.assert_shape([state.reward, state.done, state.truncated], [(), (), ()])
    # The first observation is the first frame, stacked.
    np.testing.assert_array_equal(state.obs[..., :3], state.obs[..., 6:])
    assert set(state.metrics) >= {"episode_return", "episode_length", "upright", "centered"}


@pytest.mark.slow
def test_same_key_same_observation(jit_reset, jit_step, env):
    a = jit_reset(jax.random.PRNGKey(3))
    b = jit_reset(jax.random.PRNGKey(3))
    c = jit_reset(jax.random.PRNGKey(4))
    chex.assert_trees_all_equal(a.obs, b.obs)
    chex.assert_trees_all_equal(a.data.qpos, b.data.qpos)
    assert not np.array_equal(np.asarray(a.data.qpos), np.asarray(c.data.qpos))
    action = jnp.array([0.3])
    chex.assert_trees_all_equal(jit_step(a, action).obs, jit_step(b, action).obs)
    # reset's physics is initial_physics' draw (the reset-distribution parity test samples that).
    data, task_state, key = jax.jit(env.initial_physics)(jax.random.PRNGKey(3))
    chex.assert_trees_all_equal((data.qpos, data.qvel, task_state, key),
                                (a.data.qpos, a.data.qvel, a.info["task"], a.info["rng"]))


@pytest.mark.slow
def test_vmap_reset_and_step(env):
    # The env API under a plain vmap, as a user batches it (VmapAutoReset is tested below).
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    states = jax.jit(jax.vmap(env.reset))(keys)
    chex.assert_shape(states.obs, (2, H, W, 9))
    stepped = jax.jit(jax.vmap(env.step))(states, jnp.zeros((2, 1)))
    chex.assert_shape([stepped.obs, stepped.reward], [(2, H, W, 9), (2,)])
    # Independent initial states per key.
    assert len({tuple(np.asarray(q).round(6)) for q in states.data.qpos}) == 2


@pytest.mark.slow
def test_step_does_not_retrace(env):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(state, action):
        return env.step(state, action)

    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    for i in range(4):
        state = step(state, jnp.array([0.1 * i]))
    assert int(state.info["step"]) == 4


@pytest.mark.slow
def test_reward_is_summed_over_action_repeats(env, jit_reset, jit_step):
    state = jit_reset(jax.random.PRNGKey(5))
    action = jnp.array([0.7])
    stepped = jit_step(state, action)

    @jax.jit
    def by_hand(data):
        def control_step(d, _):
            d = env.sim.control_step(d, action)
            return d, env.reward(d)
        data, rewards = jax.lax.scan(control_step, data, length=env.action_repeat)
        return jnp.sum(rewards), data, env.render(data)

    total, data, frame = by_hand(state.data)
    np.testing.assert_allclose(stepped.reward, total, rtol=1e-6)
    np.testing.assert_allclose(stepped.data.qpos, data.qpos, atol=1e-6)
    assert float(stepped.metrics["episode_return"]) == pytest.approx(float(total), rel=1e-6)
    assert int(stepped.metrics["episode_length"]) == 1
    # The newest frame is the render of the post-step state.
    np.testing.assert_array_equal(stepped.obs[..., -3:], frame)
    np.testing.assert_array_equal(stepped.obs[..., :6], state.obs[..., 3:])


def test_actions_are_clipped_to_the_spec(jit_reset, jit_step, env):
    low, high = env.action_spec
    np.testing.assert_array_equal(low, [-1.0])
    np.testing.assert_array_equal(high, [1.0])
    state = jit_reset(jax.random.PRNGKey(2))
    clipped = jit_step(state, jnp.array([5.0]))
    at_bound = jit_step(state, jnp.array([1.0]))
    chex.assert_trees_all_close(clipped.data.qpos, at_bound.data.qpos)
    assert float(clipped.data.ctrl[0]) == 1.0


def test_wrong_action_shape_is_a_clear_error(env, jit_reset):
    state = jit_reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"expects an action of shape \(1,\)"):
        jax.jit(env.step)(state, jnp.zeros(3))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(state, jnp.array([jnp.nan]))


def test_unknown_task_lists_valid_tasks():
    with pytest.raises(ValueError, match="walker_walk") as err:
        envs.make("walker_fly")
    assert "unknown task 'walker_fly'" in str(err.value)


def test_bad_task_state_and_shapes_are_clear_errors(env):
    with pytest.raises(ValueError, match="unknown task state"):
        env.reset_to(jnp.zeros(2), jnp.zeros(2), target_pos=jnp.zeros(3))
    with pytest.raises(ValueError, match=r"expects qpos \(2,\)"):
        env.reset_to(jnp.zeros(5), jnp.zeros(2))


def test_truncation_at_the_time_limit_not_termination(env, jit_reset, jit_step):
    """1000 control steps = 125 agent steps at action repeat 8: truncated exactly then. (Stepped by
    the module's step program, one agent step per call: a scanned rollout would compile another,
    and this check is then cheap enough for the fast lane.)"""
    state, truncated, done = jit_reset(jax.random.PRNGKey(0)), [], []
    for _ in range(env.max_agent_steps):
        state = jit_step(state, jnp.zeros(1))
        truncated.append(bool(state.truncated))
        done.append(bool(state.done))
    assert not any(truncated[:-1]) and truncated[-1]
    assert not any(done)
    assert int(state.info["step"]) * env.action_repeat == envs.EPISODE_CONTROL_STEPS
    # A DMC return is bounded by the number of control steps.
    assert 0 < float(state.metrics["episode_return"]) <= envs.EPISODE_CONTROL_STEPS


class CountingResets:
    """An env that counts its resets as they are traced."""

    def __init__(self, env):
        self.env, self.traced = env, 0

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key):
        self.traced += 1
        return self.env.reset(key)


@pytest.fixture(scope="module")
def grouped(short_env):
    """4 envs of 4-step episodes in reset groups 0-1 and 2-3, as the training loop batches them, and
    its two compiled programs (MJX compiles slowly on CPU): the resets from given keys and the
    grouped step (for which no restart is an all-False one). Resets are counted as they are traced."""
    counting = CountingResets(short_env)
    batched = envs.VmapAutoReset(counting, num_envs=4, groups=[[0, 1], [2, 3]])
    reset, step = jax.jit(batched.reset_from_keys), jax.jit(batched.step)
    state = reset(jax.random.split(jax.random.PRNGKey(3), 4))
    traced_by_reset = counting.traced
    step(state, jnp.zeros((4, 1)), jnp.zeros((4,), bool))
    return dict(reset=reset, step=step, start=state, resets_in_step=counting.traced - traced_by_reset)


@pytest.mark.slow
def test_auto_reset_leaks_no_frames(short_env, grouped):
    reset, step = grouped["reset"], grouped["step"]
    state = reset(jax.random.split(jax.random.PRNGKey(7), 4))
    actions, nobody = jnp.full((4, 1), 0.8, jnp.float32), jnp.zeros((4,), bool)  # strong types: the traced step
    for _ in range(short_env.max_agent_steps - 1):
        state = step(state, actions, nobody)
        assert not np.asarray(state.truncated).any()
    before = state
    state = step(state, actions, nobody)  # the time limit ends every episode here
    assert np.asarray(state.truncated).all()
    # The new episode's stack is one fresh frame repeated: no frame of the old episode.
    np.testing.assert_array_equal(state.obs[..., :3], state.obs[..., 3:6])
    np.testing.assert_array_equal(state.obs[..., :3], state.obs[..., 6:])
    # ... and it is exactly a fresh reset from the env's key.
    fresh = reset(jax.vmap(jax.random.split)(before.info["rng"])[:, 1])
    np.testing.assert_array_equal(state.obs, fresh.obs)
    assert np.asarray(state.info["step"]).tolist() == [0] * 4
    assert np.asarray(state.metrics["episode_return"]).tolist() == [0.0] * 4
    # The ended episode's last observation and return are kept for replay and logging.
    np.testing.assert_array_equal(state.info["terminal_obs"][..., :6], before.obs[..., 3:])
    assert (np.asarray(state.info["terminal_return"]) > 0).all()
    # The next step continues the new episode.
    state = step(state, actions, nobody)
    assert not np.asarray(state.truncated).any() and np.asarray(state.info["step"]).tolist() == [1] * 4


@pytest.mark.slow
def test_reset_groups_restart_only_their_own_envs(short_env, grouped):
    """Envs 0-1 (one group) and 2-3 (another): a forced restart in the second group leaves the
    first group's states bit for bit and resets only the env that restarts (the other env of its
    group keeps its episode and its key); groups of one size share one traced reset."""
    reset, step = grouped["reset"], grouped["step"]
    actions, nobody = jnp.full((4, 1), 0.5, jnp.float32), jnp.zeros((4,), bool)
    state = step(grouped["start"], actions, nobody)
    assert np.asarray(state.info["step"]).tolist() == [1, 1, 1, 1]
    restart = jnp.array([False, False, True, False])
    grouped_step, stepped_only = step(state, actions, restart), step(state, actions, nobody)
    fresh = reset(jax.vmap(jax.random.split)(state.info["rng"])[:, 1])
    # Compared on the host: indexing each of the state's many leaves on the device compiles a
    # gather per leaf shape (~40 s cold).
    grouped_step, stepped_only, fresh = jax.device_get((grouped_step, stepped_only, fresh))
    at = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    for i in (0, 1, 3):  # not restarted: as if nothing restarted anywhere, key included
        chex.assert_trees_all_equal(at(grouped_step, i), at(stepped_only, i))
    # The restarted env: a fresh episode from its own next key, which reports this step's flags and
    # keeps the discarded step's observation as terminal_obs (a forced restart ends no episode: return 0).
    expected = at(fresh, 2).replace(done=stepped_only.done[2], truncated=stepped_only.truncated[2],
                                    reward=stepped_only.reward[2],
                                    info={**at(fresh.info, 2), "terminal_obs": stepped_only.obs[2],
                                          "terminal_return": np.zeros((), np.float32)})
    chex.assert_trees_all_equal(at(grouped_step, 2), expected)
    assert not np.array_equal(np.asarray(grouped_step.info["rng"][2]), np.asarray(state.info["rng"][2]))
    assert np.asarray(grouped_step.info["step"]).tolist() == [2, 2, 0, 2]
    # Groups of one size share one traced reset in a loop (the evaluation cohorts: one copy of the
    # reset in the program however many there are); a group of another size has one of its own
    # (traced only).
    assert grouped["resets_in_step"] == 1
    counting = CountingResets(short_env)
    jax.make_jaxpr(envs.VmapAutoReset(counting, num_envs=4, groups=[[0, 1], [2], [3]]).step)(state, actions, restart)
    assert counting.traced == 2
    with pytest.raises(ValueError, match="disjoint"):
        envs.VmapAutoReset(short_env, num_envs=4, groups=[[0, 1], [1, 2, 3]])
