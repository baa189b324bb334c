"""Parity with dm_control itself, for every task: rewards, one-step dynamics, pixels, resets.

dm_control runs its own physics (MuJoCo C, default solver settings) and its own
OpenGL renderer (OSMesa); our env runs MJX with its adjusted solver and the ray-cast
renderer. States come from dm_control rollouts with uniformly random actions.
"""
from __future__ import annotations

import functools
import json
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control import suite

from cibc_jax import envs
from conftest import cached_env

# Reward, segmentation and timestep checks are cheap (forward kinematics); one-step dynamics
# and the reset distribution compile physics steps and resets per task: those are `slow`.

N_STATES = 60        # reward parity: >= 50 states per task
N_DYNAMICS = 24      # dynamics parity: one control step from this many states
N_CONTACT_STATES = 64  # ... and from up to this many states with contacts,
CONTACT_SEEDS = 4      # drawn from rollouts of this many seeds (16 each),
CONTACT_EVERY = 5      # at least this many control steps apart
CONTACT_SEARCH_STEPS = 2000  # per seed
PIXEL_STEPS = (0, 9, 19, 29, 44)  # segmentation parity states (two episodes)
N_RESETS = 256
SEG_SIZE = 84


def _split(task: str) -> tuple[str, str]:
    """dm_control's (domain, task) names of one of ours (e.g. finger_turn_easy -> finger, turn_easy)."""
    from cibc_jax.envs.tasks import REGISTRY
    t = REGISTRY[task]()
    return t.domain, t.name


def _dm_env(task: str, seed: int = 0):
    domain, name = _split(task)
    return suite.load(domain, name, task_kwargs={"random": seed})


def _random_rollout(task: str, segment: bool):
    """dm_control's env after two episodes of N_STATES // 2 random actions, the action stream and
    what was recorded on the way (segmentations at PIXEL_STEPS where `segment`)."""
    env = _dm_env(task)
    spec = env.action_spec()
    rng = np.random.default_rng(0)
    physics = env.physics
    rec = {k: [] for k in ("qpos", "qvel", "ctrl", "act", "reward", "task_state", "seg")}
    sources = ours(task).task_state_source
    env.reset()
    steps_per_episode = N_STATES // 2
    for i in range(N_STATES + 1):
        if i == steps_per_episode:
            env.reset()
        action = rng.uniform(spec.minimum, spec.maximum).astype(np.float64)
        ts = env.step(action)
        if i == N_STATES:
            break
        rec["qpos"].append(physics.data.qpos.copy())
        rec["qvel"].append(physics.data.qvel.copy())
        rec["ctrl"].append(physics.data.ctrl.copy())
        rec["act"].append(physics.data.act.copy())  # actuator activations (quadruped's filters)
        rec["reward"].append(float(ts.reward))
        rec["task_state"].append(_dm_task_state(physics, sources))
        if segment and i in PIXEL_STEPS:
            seg = physics.render(SEG_SIZE, SEG_SIZE, camera_id=ours(task).renderer.camera_id, segmentation=True)
            ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
            rec["seg"].append((i, ids))
    return env, rng, rec


@functools.lru_cache(maxsize=None)
def dm_rollout(task: str):
    """States, actions, rewards and segmentations of dm_control rollouts with random actions (what
    the fast lane's reward, segmentation and timestep checks read). The one-step dynamics and the
    reset distribution (slow lane) come from `dm_dynamics` and `dm_resets`, on demand."""
    env, _, rec = _random_rollout(task, segment=True)
    sources = ours(task).task_state_source
    out = {k: np.asarray(v) for k, v in rec.items() if k not in ("seg", "task_state")}
    out["seg"] = rec["seg"]
    out["task_state"] = {key: np.asarray([s[key] for s in rec["task_state"]]) for key in sources}
    out["control_timestep"] = env.control_timestep()
    return out


@functools.lru_cache(maxsize=None)
def dm_dynamics(task: str):
    """The rollout and, from recorded states, one control step each, stepped by dm_control from
    exactly that state: N_DYNAMICS states of the rollout, and up to N_CONTACT_STATES more in which
    something touches, from random rollouts of CONTACT_SEEDS seeds (a random rollout of some tasks,
    finger's, rarely makes contact, and without contacts the solver budget is never exercised; one
    seed's states missed errors that other seeds' quadruped states showed)."""
    out = dict(dm_rollout(task))
    # The rollout again, without renders: dm_control's physics continues from where it ended (the
    # solver's warm start included) and the actions from the same stream.
    env, rng, _ = _random_rollout(task, segment=False)
    spec, physics = env.action_spec(), env.physics
    starts = [((j * N_STATES) // N_DYNAMICS) for j in range(N_DYNAMICS)]
    states = [(out["qpos"][k], out["qvel"][k], out["act"][k]) for k in starts]
    for seed in range(CONTACT_SEEDS):
        search = _dm_env(task, 100 + seed)
        search_rng, found, last = np.random.default_rng(100 + seed), 0, -CONTACT_EVERY
        search.reset()
        for t in range(CONTACT_SEARCH_STEPS):
            if found >= N_CONTACT_STATES // CONTACT_SEEDS:
                break
            ts = search.step(search_rng.uniform(spec.minimum, spec.maximum))
            if ts.last():
                search.reset()
            p = search.physics
            if p.data.ncon > 0 and t - last >= CONTACT_EVERY:
                states.append((p.data.qpos.copy(), p.data.qvel.copy(), p.data.act.copy()))
                found, last = found + 1, t
    actions, nexts, contacts = [], [], []
    n_sub = int(round(env.control_timestep() / physics.model.opt.timestep))
    for qpos, qvel, act in states:
        physics.data.qpos[:], physics.data.qvel[:], physics.data.act[:] = qpos, qvel, act
        physics.forward()
        contacts.append(int(physics.data.ncon))
        a = rng.uniform(spec.minimum, spec.maximum)
        physics.set_control(a)
        physics.step(n_sub)
        actions.append(a), nexts.append(physics.data.qpos.copy())
    for name, i in (("dyn_qpos", 0), ("dyn_qvel", 1), ("dyn_act", 2)):
        out[name] = np.asarray([state[i] for state in states])
    out["dyn_action"], out["dyn_next"], out["dyn_contacts"] = np.asarray(actions), np.asarray(nexts), contacts
    return out


@functools.lru_cache(maxsize=None)
def dm_resets(task: str):
    """dm_control's initial-state distribution: N_RESETS resets of the rollouts' env (its two
    episodes' resets first, so that the draws are the ones that followed the rollout)."""
    env, sources = _dm_env(task), ours(task).task_state_source
    env.reset(), env.reset()
    resets, reset_states = [], []
    for _ in range(N_RESETS):
        env.reset()
        resets.append(env.physics.data.qpos.copy())
        reset_states.append(_dm_task_state(env.physics, sources))
    return {"reset_qpos": np.asarray(resets),
            "reset_task_state": {key: np.asarray([s[key] for s in reset_states]) for key in sources}}


def _dm_task_state(physics, sources):
    """Our task state, read where dm_control keeps it (`Env.task_state_source`)."""
    return {key: np.array(getattr(physics.named.model, field)[name], np.float64)
            for key, (field, name) in sources.items()}


def ours(task: str):
    return cached_env(task)


FIGURES: dict = {}  # measured parity figures, written where PARITY_REPORT points (for docs/DESIGN.md)


@pytest.fixture(scope="module", autouse=True)
def _report_figures():
    yield
    target = os.environ.get("PARITY_REPORT")
    if target and FIGURES:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(f"{target}.{worker}.json", "w") as f:
            json.dump(FIGURES, f, indent=1, sort_keys=True)


def _figure(task: str, name: str, value: float) -> None:
    FIGURES.setdefault(task, {})[name] = float(value)


def test_every_task_state_key_has_a_dm_control_source():
    for task in envs.TASKS:
        env = ours(task)
        assert set(env.task_state_source) == set(env.task_state_keys), task


@pytest.mark.parametrize("task", envs.TASKS)
def test_control_timestep_matches(task):
    assert ours(task).control_timestep == pytest.approx(dm_rollout(task)["control_timestep"])


def _domain_tasks(task: str) -> tuple[str, ...]:
    """The tasks of `task`'s dm_control domain (walker's stand, walk and run share one model)."""
    return tuple(t for t in envs.TASKS if _split(t)[0] == _split(task)[0])


@functools.lru_cache(maxsize=None)
def our_forward_outputs(task: str):
    """Our rewards at every recorded state and our segmentations at the PIXEL_STEPS states, from one
    compiled program per task: physics data from (qpos, qvel, ctrl, task state), then the reward and
    the render (mj_forward traced and compiled once for both checks: the fast lane's largest cost).

    The program computes the reward of every task of the domain on this task's data, so that the
    tasks of one domain with the same model and task state (walker's three, hopper's two, ...) build
    the same program and the second one loads it from the compilation cache; each task's check reads
    its own reward."""
    env, ref = ours(task), dm_rollout(task)
    pixel_steps = [i for i, _ in ref["seg"]]
    domain = _domain_tasks(task)
    rewards_of = [ours(t).reward for t in domain]

    @jax.jit
    def outputs(qpos, qvel, ctrl, task_state, rendered):
        # State by state (lax.map: a third cheaper to trace and compile than vmap here), the render
        # only where `rendered`.
        def one(state):
            q, v, c, t, render = state
            data = env.data_from_state(q, v, c, **t)
            blank = jax.eval_shape(env.render_segmentation, data)
            segmentation = jax.lax.cond(render, env.render_segmentation,
                                        lambda _: jnp.zeros(blank.shape, blank.dtype), data)
            return [reward(data) for reward in rewards_of], segmentation
        return jax.lax.map(one, (qpos, qvel, ctrl, task_state, rendered))

    task_state = {key: jnp.asarray(v, jnp.float32) for key, v in ref["task_state"].items()}
    rendered = np.isin(np.arange(len(ref["qpos"])), pixel_steps)
    rewards, segmentation = outputs(*(jnp.asarray(ref[k], jnp.float32) for k in ("qpos", "qvel", "ctrl")),
                                    task_state, jnp.asarray(rendered))
    segmentation = np.asarray(segmentation)
    return np.asarray(rewards[domain.index(task)]), {i: segmentation[i] for i in pixel_steps}


@pytest.mark.parametrize("task", envs.TASKS)
def test_reward_parity(task):
    ref = dm_rollout(task)
    got, _ = our_forward_outputs(task)
    assert len(got) >= 50
    _figure(task, "reward_max_abs_error", np.abs(got - ref["reward"]).max())
    np.testing.assert_allclose(got, ref["reward"], atol=1e-4)


_STEP_PROGRAMS: dict = {}


def _control_step_program(env):
    """`step(qpos, qvel, act, action) -> qpos` over a batch of states, from one jitted program per number of
    substeps that takes the MJX model as an argument: tasks whose models differ only in values
    (walker's three, cartpole's four, hopper's two; quadruped's walk and run and reacher's easy and
    hard differ in a plane's or a contact-free target's size) share a compiled program, as does the
    touch-down test; jit retraces for a model of another structure. Tracing and compiling a step
    costs 10-50 s; a second trace pays its tracing and lowering again (quadruped: ~19 s) even where
    the persistent cache then holds the compiled program, and it may miss that cache (MJX's private
    functions can be named differently in a second lowering). The states go one by one (`lax.map`):
    it traces and compiles a fifth to a third faster than `vmap` (quadruped 34 -> 27 s, finger_spin
    23 -> 17 s) and runs as fast."""
    sim = env.sim
    if sim.n_substeps not in _STEP_PROGRAMS:
        @jax.jit
        def step(model, qpos, qvel, act, action):
            physics = sim.with_model(model)

            def one(q, v, a, u):
                data = physics.make_data(q, v)
                data = data.replace(act=jnp.asarray(a, data.act.dtype).reshape(data.act.shape))
                return physics.control_step(data, u).qpos
            return jax.lax.map(lambda state: one(*state), (qpos, qvel, act, action))
        _STEP_PROGRAMS[sim.n_substeps] = step
    return functools.partial(_STEP_PROGRAMS[sim.n_substeps], sim.model)


def one_step_from_states(env, ref, chunk: int = 8):
    """qpos after one control step from each recorded state, `chunk` states per call (one shape for
    every call of a task; one vmap over all ~90 states of quadruped once deadlocked XLA's CPU runtime,
    twice, with every thread waiting)."""
    step = _control_step_program(env)
    inputs = [np.asarray(ref[name], np.float32) for name in ("dyn_qpos", "dyn_qvel", "dyn_act", "dyn_action")]
    n = len(inputs[0])
    out = []
    for lo in range(0, n, chunk):
        part = [x[lo:lo + chunk] for x in inputs]
        pad = chunk - len(part[0])  # one compiled shape: the last chunk is padded with its first state
        part = [np.concatenate([x, np.repeat(x[:1], pad, 0)]) if pad else x for x in part]
        out.append(np.asarray(step(*map(jnp.asarray, part)))[:chunk - pad])
    return np.concatenate(out)


@pytest.mark.slow
@pytest.mark.parametrize("task", envs.TASKS)
def test_dynamics_parity(task):
    env, ref = ours(task), dm_dynamics(task)
    got = one_step_from_states(env, ref)
    err = np.abs(got - ref["dyn_next"]).max()
    _figure(task, "dynamics_max_abs_dqpos", err)
    _figure(task, "dynamics_states_with_contacts", sum(c > 0 for c in ref["dyn_contacts"]))
    _figure(task, "solver_iterations", env.sim.mj_model.opt.iterations)
    _figure(task, "solver_ls_iterations", env.sim.mj_model.opt.ls_iterations)
    assert err <= 1e-4, f"{task}: max |dqpos| = {err:.2e}"


@pytest.mark.parametrize("task", envs.TASKS)
def test_segmentation_parity(task):
    env, ref = ours(task), dm_rollout(task)
    assert env.renderer.height == SEG_SIZE
    _, ours_by_step = our_forward_outputs(task)
    assert sorted(ours_by_step) == list(PIXEL_STEPS)
    for i, expected in ref["seg"]:
        got = ours_by_step[i]
        agreement = (got == expected).mean()
        FIGURES.setdefault(task, {})["segmentation_min_agreement"] = min(
            agreement, FIGURES.get(task, {}).get("segmentation_min_agreement", 1.0))
        assert agreement >= 0.95, f"{task} state {i}: {agreement:.3f} of pixels agree"
        # Not a trivial pass: the scene shows some of the body, not only floor and sky.
        assert np.isin(expected, np.arange(1, env.sim.mj_model.ngeom)).any()


def _assert_same_distribution(ours_samples, ref_samples, what):
    n = len(ref_samples)
    m_o, m_r = ours_samples.mean(0), ref_samples.mean(0)
    s_o, s_r = ours_samples.std(0), ref_samples.std(0)
    # ~5 standard errors; constant coordinates must agree to float32 precision.
    mean_tol = 5 * np.sqrt((s_o**2 + s_r**2) / n) + 1e-5
    std_tol = 5 * np.sqrt((s_o**2 + s_r**2) / (2 * n)) + 1e-5
    assert (np.abs(m_o - m_r) <= mean_tol).all(), f"{what} means differ: {m_o} vs {m_r}"
    assert (np.abs(s_o - s_r) <= std_tol).all(), f"{what} stds differ: {s_o} vs {s_r}"


@pytest.mark.slow
@pytest.mark.parametrize("task", envs.TASKS)
def test_reset_distribution_parity(task):
    env, ref = ours(task), dm_resets(task)

    @jax.jit
    def initial(keys):  # reset's physics without its first frame (Env.initial_physics), key by key:
        # lax.map traces and compiles a quarter faster than vmap (finger 18 -> 13 s, cheetah 18 -> 14 s)
        def one(key):
            data, task_state, _ = env.initial_physics(key)
            return data.qpos, task_state
        return jax.lax.map(one, keys)

    qpos, task_state = initial(jax.random.split(jax.random.PRNGKey(42), N_RESETS))
    qpos = np.asarray(qpos, np.float64)
    ref_qpos = ref["reset_qpos"]
    if any(np.logical_and(env.sim.mj_model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE, env.sim.mj_model.jnt_limited == 0)):
        # Unlimited hinges are uniform on [-pi, pi]: compare the angle through sin/cos.
        hinge = [j for j in range(env.sim.mj_model.njnt)
                 if env.sim.mj_model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and not env.sim.mj_model.jnt_limited[j]]
        adr = env.sim.mj_model.jnt_qposadr[hinge]
        qpos = np.concatenate([qpos, np.sin(qpos[:, adr]), np.cos(qpos[:, adr])], 1)
        ref_qpos = np.concatenate([ref_qpos, np.sin(ref_qpos[:, adr]), np.cos(ref_qpos[:, adr])], 1)
    _assert_same_distribution(qpos, ref_qpos, f"{task} initial qpos")
    for key, reference in ref["reset_task_state"].items():
        _assert_same_distribution(np.asarray(task_state[key], np.float64), reference, f"{task} initial {key}")


TOUCH_DOWN_SEEDS = (500, 501, 502, 503)  # not the rollouts' seeds above
TOUCH_DOWNS = 6                          # per seed: the first 3 contacts after each of 2 resets


def touch_down_states(task: str):
    """dm_control's first contact states after resets (the body falls to the floor) and one control
    step from each: the state class where MJX's plane-capsule frame differed (envs/mjx_contact.py)."""
    domain, name = _split(task)
    states, actions, nexts = [], [], []
    for seed in TOUCH_DOWN_SEEDS:
        env = suite.load(domain, name, task_kwargs={"random": seed})
        spec, rng, found = env.action_spec(), np.random.default_rng(seed), 0
        while found < TOUCH_DOWNS:
            env.reset()
            taken = 0
            for _ in range(200):
                env.step(rng.uniform(spec.minimum, spec.maximum))
                p = env.physics
                if p.data.ncon > 0:
                    states.append((p.data.qpos.copy(), p.data.qvel.copy(), p.data.act.copy()))
                    found, taken = found + 1, taken + 1
                    if taken == 3 or found == TOUCH_DOWNS:
                        break
    physics = suite.load(domain, name, task_kwargs={"random": 0}).physics
    n_sub = int(round(suite.load(domain, name).control_timestep() / physics.model.opt.timestep))
    rng = np.random.default_rng(7)
    for qpos, qvel, act in states:
        physics.data.qpos[:], physics.data.qvel[:], physics.data.act[:] = qpos, qvel, act
        physics.forward()
        a = rng.uniform(spec.minimum, spec.maximum)
        physics.set_control(a)
        physics.step(n_sub)
        actions.append(a), nexts.append(physics.data.qpos.copy())
    return {"dyn_qpos": np.asarray([s[0] for s in states]), "dyn_qvel": np.asarray([s[1] for s in states]),
            "dyn_act": np.asarray([s[2] for s in states]), "dyn_action": np.asarray(actions),
            "dyn_next": np.asarray(nexts)}


@pytest.mark.slow
@pytest.mark.parametrize("task", ["quadruped_run"])
def test_dynamics_parity_on_touch_downs(task):
    """The first touch-downs after resets, drawn with other seeds than the rollouts above: with
    MJX 3.17's own plane-capsule frame quadruped's one-step qpos error there was 4.4e-4 at any
    solver budget and in float64 too (experiments/quadruped_parity.py --landings); with MuJoCo's frame
    it is within the parity bound."""
    ref = touch_down_states(task)
    err = np.abs(one_step_from_states(ours(task), ref) - ref["dyn_next"]).max()
    _figure(task, "touch_down_max_abs_dqpos", err)
    assert err <= 1e-4, f"{task}: max |dqpos| on touch-downs = {err:.2e}"
