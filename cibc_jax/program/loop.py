"""The compiled training program: one iteration = act -> step -> insert -> update, with evaluation inside.

`make_chunk(...)` returns `chunk(carry, iterations, train)`: a `lax.fori_loop` over a
*traced* number of iterations, so one compiled program runs chunks of any length (the
host sizes them by wall time and cuts them at evaluations, checkpoints and the end).

One iteration, for S seeds with N training envs each:
1. act: uniform random actions for the first `init_steps` agent steps, then the policy;
2. step: one batched `VmapAutoReset` call steps every env of every seed, the training envs
   *and* the evaluation envs (below), so an evaluation costs no extra sequential env steps;
3. insert: each seed's transitions go into its replay buffer;
4. update: N x updates_per_step updates per seed, honoured exactly when fractional (one
   update every other iteration, say), on batches built as `agent.batch_spec` asks (n-step
   returns included); skipped for real, by a `lax.cond` on the unbatched iteration counter,
   until `init_steps` agent steps are in the buffer;
5. evaluation accounting (returns of the cohorts' episodes, results, the video's frames), and
   the start of a new evaluation where one is due.

Evaluation keeps the protocol (E deterministic episodes per seed of the policy as it is at
each evaluation point) but runs alongside training: at an evaluation point the agent state
is copied (its `policy_params` only) into a free *cohort* slot and that cohort's E envs per seed restart from keys
fixed by the evaluation's index; they then act with the frozen copy, deterministically,
until each has finished one episode, and the mean return lands in `Evals.results`. K
cohorts exist so that evaluations whose episodes overlap in time each have envs. The K cohorts
act in one call (folded into the seed axis) and share one traced reset, so the program does not
grow with K.
`train=False` runs iterations that only advance the evaluation envs (to finish the final
evaluation after the last training iteration).

Every leaf of the carry either has seeds on its leading axis or is a scalar, so the same
program `shard_map`s over devices (`cibc_jax.program.seeds`).
"""
from __future__ import annotations

import dataclasses
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np

from cibc_jax import envs
from cibc_jax.program import replay, seeds
# The carry's types and the fresh carry live in carry.py; they are loop's API too (loop.Carry, loop.init_carry).
from cibc_jax.program.carry import (Carry, Evals, Layout, Stats, fresh_carry, init_carry, init_carry_program,  # noqa: F401
                            metric_shapes, policies, reset_stats, sample_batch, start_evaluation, strongly_typed)


def split_keys(key: jax.Array) -> dict[str, jax.Array]:
    """One iteration's keys, by use, and the key carried to the next iteration."""
    next_key, act, explore, update = jax.random.split(key, 4)
    return dict(next=next_key, act=act, explore=explore, update=update)


def updates_this_iteration(updates: Fraction, iteration: jax.Array) -> tuple[int, jax.Array]:
    """(updates every iteration runs, whether this one runs one more): iteration i runs
    floor((i + 1) U) - floor(i U) updates for U = p / q, so any rate is honoured exactly over q
    iterations (U = 1/2: one update every other iteration)."""
    p, q = updates.numerator, updates.denominator
    every = p // q
    if q == 1:
        return every, jnp.zeros((), bool)
    r = iteration % q  # in [0, q): no overflow however long the run
    return every, ((r + 1) * p) // q - (r * p) // q > every


def reset_groups(layout: Layout) -> list[np.ndarray]:
    """The env axis (seed-major: seed s's envs at s * envs_per_seed + j) split into reset groups: every
    seed's training envs (their episodes end together), then each evaluation cohort's envs."""
    per_seed = layout.envs_per_seed
    seed_base = per_seed * np.arange(layout.seeds)[:, None]
    size = layout.cohort_envs
    spans = [(0, layout.num_envs)] + [(layout.num_envs + k * size, layout.num_envs + (k + 1) * size)
                                      for k in range(layout.cohorts)]
    return [(seed_base + np.arange(lo, hi)[None]).ravel() for lo, hi in spans]


@dataclasses.dataclass(frozen=True)
class Parts:
    """What every stage of an iteration reads: the agent, the env and its batched form, the layout,
    and the seed-looped act and update functions (`make_chunk` builds it once)."""
    agent: object
    env: envs.Env
    layout: Layout
    batched: envs.VmapAutoReset
    act_policy: object
    act_greedy: object
    learn: object
    every: int     # whole updates every iteration runs
    block: int     # updates per scanned block (the agent's static schedule, where it fits)

    @property
    def n_seeds(self) -> int:
        return self.layout.seeds

    @property
    def n_train(self) -> int:
        return self.layout.num_envs

    @property
    def n_cohorts(self) -> int:
        return self.layout.cohorts

    @property
    def n_eval(self) -> int:
        """A cohort's envs: E per colour set (the default colours', then each shift's)."""
        return self.layout.cohort_envs

    def by_seed(self, x):
        return x.reshape((self.n_seeds, self.layout.envs_per_seed) + x.shape[1:])

    def flat(self, x):
        return x.reshape((self.n_seeds * self.layout.envs_per_seed,) + x.shape[2:])


def make_parts(agent, env: envs.Env, layout: Layout) -> Parts:
    every, _ = updates_this_iteration(layout.updates, jnp.zeros((), jnp.int32))
    # Blocks with a static schedule need the agent's counter at a multiple of the block at their start.
    block = agent.update_block if layout.updates.denominator == 1 and every % agent.update_block == 0 else 1
    return Parts(agent=agent, env=env, layout=layout,
                 batched=envs.VmapAutoReset(env, layout.seeds * layout.envs_per_seed, reset_groups(layout)),
                 act_policy=seeds.act_seeds(layout.seed_loop, agent),
                 act_greedy=seeds.act_seeds(layout.seed_loop, agent, deterministic=True),
                 learn=seeds.update_many_seeds(layout.seed_loop, agent), every=every, block=block)


def make_chunk(agent, env: envs.Env, layout: Layout):
    """`chunk(carry, iterations, train) -> carry` for `layout.seeds` seeds (see the module docstring)."""
    parts = make_parts(agent, env, layout)

    def chunk(carry: Carry, iterations: jax.Array, train: jax.Array) -> Carry:
        return jax.lax.fori_loop(0, iterations, lambda _, c: iteration(parts, c, train), carry)

    return chunk


def iteration(p: Parts, carry: Carry, train: jax.Array) -> Carry:
    """One iteration: act, step, (train: insert and update), evaluation accounting, a new evaluation."""
    keys = jax.vmap(split_keys)(carry.key)
    actions = act(p, carry, keys)
    stepped, env_state = step(p, carry, actions, train)
    ended = p.by_seed(stepped.done | stepped.truncated)
    agents, buffers, stats = jax.lax.cond(train, train_part(p, carry, actions, stepped, ended, keys),
                                          lambda args: args, (carry.agents, carry.buffers, carry.stats))
    iteration_count = carry.iteration + train.astype(jnp.int32)
    evals = account_evaluations(p, carry.evals, stepped, ended)
    evals, env_state = maybe_start_evaluation(p, carry, agents, evals, env_state, iteration_count, train)
    return carry.replace(agents=agents, buffers=buffers, env_state=env_state, key=keys["next"],
                         iteration=iteration_count, stats=stats, evals=evals)


# ---- 1. act ----------------------------------------------------------------------------------------
def act(p: Parts, carry: Carry, keys: dict) -> list:
    """[training actions (S, N, A), then every cohort's greedy actions, cohort by cohort (S, K C, A)]."""
    n_seeds, n_train, n_cohorts, n_eval = p.n_seeds, p.n_train, p.n_cohorts, p.n_eval
    lo, hi = p.env.action_spec
    obs = p.by_seed(carry.env_state.obs)                               # (S, N + K C, H, W, C)
    policy = p.act_policy(policies(p.agent, carry.agents, n_seeds), obs[:, :n_train], keys["act"])
    uniform = jax.vmap(lambda kk: jax.random.uniform(kk, (n_train, p.env.action_size), minval=lo, maxval=hi))(
        keys["explore"])
    warm = carry.iteration * n_train < p.layout.init_steps
    actions = [jnp.where(warm, uniform, policy)]
    if n_cohorts:
        # Every cohort's greedy actions in one call, cohorts folded into the seed axis (S K): one
        # traced policy whatever K is (K unrolled calls cost ~5 s of CPU compile each).
        cohort_obs = obs[:, n_train:].reshape((n_seeds * n_cohorts, n_eval) + obs.shape[2:])
        cohorts = jax.tree.map(lambda x: x.reshape((n_seeds * n_cohorts,) + x.shape[2:]), carry.evals.policy)
        unused = jax.random.split(jax.random.PRNGKey(0), n_seeds * n_cohorts)  # greedy actions draw nothing
        greedy = p.act_greedy(cohorts, cohort_obs, unused)                 # (S K, C, A)
        actions.append(greedy.reshape((n_seeds, n_cohorts * n_eval) + greedy.shape[2:]))
    return actions


# ---- 2. step every env (training and evaluation envs in one batched call) ----------------------------
def step(p: Parts, carry: Carry, actions: list, train: jax.Array):
    """(every env stepped, the carry's envs: the training envs stand still without training)."""
    n_seeds, n_train, n_cohorts, n_eval = p.n_seeds, p.n_train, p.n_cohorts, p.n_eval
    restart = jnp.concatenate([jnp.zeros((n_seeds, n_train), bool),
                               jnp.repeat(carry.evals.restarting, n_eval, axis=1)], axis=1)
    stepped = p.batched.step(carry.env_state, p.flat(jnp.concatenate(actions, axis=1)), p.flat(restart))
    keep = jnp.concatenate([jnp.full((n_seeds, n_train), train),
                            jnp.ones((n_seeds, n_cohorts * n_eval), bool)], axis=1)
    env_state = jax.tree.map(
        lambda new, old: jnp.where(p.flat(keep).reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
        stepped, carry.env_state)
    return stepped, env_state


# ---- 3. insert ---------------------------------------------------------------------------------------
def insert(p: Parts, buffers, actions, stepped, ended):
    """Each seed's training transitions into its replay buffer."""
    tr = slice(0, p.n_train)
    return jax.vmap(replay.insert)(
        buffers, actions[0], p.by_seed(stepped.reward)[:, tr],
        p.by_seed(stepped.info["terminal_obs"][..., -3:])[:, tr], p.by_seed(stepped.done)[:, tr],
        ended[:, tr], p.by_seed(stepped.obs[..., -3:])[:, tr])


# ---- 4. update ---------------------------------------------------------------------------------------
def learn_block(p: Parts, agents, buffers, block_keys, size: int, agent_steps):
    """`size` updates per seed on fresh batches: (agents, (metric sums, counts) per seed)."""
    keys_per_update = jax.vmap(lambda kk: jax.random.split(kk, 2 * size))(block_keys)
    sample_keys, learn_keys = keys_per_update[:, :size], keys_per_update[:, size:]
    batches = jax.vmap(jax.vmap(lambda b, kk: sample_batch(p.agent, b, kk, p.layout.batch_size, agent_steps),
                                in_axes=(None, 0)))(buffers, sample_keys)  # (S, size, B, ...)
    agents, metrics = p.learn(agents, batches, learn_keys)   # metrics (S, size)
    counts = metrics.pop("counts", {})
    sums = {k: jnp.sum(v.astype(jnp.float32), 1) for k, v in metrics.items()}
    made = {k: jnp.sum(counts[k], 1) if k in counts else jnp.full((p.n_seeds,), float(size)) for k in metrics}
    return agents, (sums, made)


def update(p: Parts, carry: Carry, agents, buffers, key: jax.Array):
    """This iteration's updates: (agents, (metric sums, counts), iterations that updated, updates)."""
    layout, every, block = p.layout, p.every, p.block
    extra_due = updates_this_iteration(layout.updates, carry.iteration)[1]
    agent_steps = carry.iteration * p.n_train  # taken before this iteration's (DrQ-v2's global_step)

    def static_updates(agents):
        if every == 0:
            template = jax.eval_shape(lambda a: learn_block(p, a, buffers, key, 1, agent_steps), agents)[1]
            return agents, jax.tree.map(lambda t: jnp.zeros(t.shape, t.dtype), template)
        block_keys = jax.vmap(lambda kk: jax.random.split(kk, every // block), out_axes=1)(key)
        agents, (sums, made) = jax.lax.scan(lambda a, kk: learn_block(p, a, buffers, kk, block, agent_steps),
                                            agents, block_keys)
        return agents, jax.tree.map(lambda m: jnp.sum(m, 0), (sums, made))

    def do_updates(agents):
        agents, totals = static_updates(agents)
        if layout.updates.denominator == 1:
            return agents, totals, jnp.ones((), jnp.int32), jnp.asarray(every, jnp.int32)
        extra_keys = jax.vmap(lambda kk: jax.random.fold_in(kk, every))(key)

        def one_more(agents):
            agents, more = learn_block(p, agents, buffers, extra_keys, 1, agent_steps)
            return agents, jax.tree.map(jnp.add, totals, more)

        agents, totals = jax.lax.cond(extra_due, one_more, lambda a: (a, totals), agents)
        count = every + extra_due.astype(jnp.int32)
        return agents, totals, (count > 0).astype(jnp.int32), count

    def no_updates(agents):
        template = jax.eval_shape(do_updates, agents)[1]
        zeros = jax.tree.map(lambda t: jnp.zeros(t.shape, t.dtype), template)
        return agents, zeros, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32)

    # `iteration` is unbatched, so this cond skips the updates during warm-up for real.
    ready = (carry.iteration + 1) * p.n_train >= layout.init_steps
    return jax.lax.cond(ready, do_updates, no_updates, agents)


def train_part(p: Parts, carry: Carry, actions, stepped, ended, keys):
    """The training half of an iteration (insert, update, statistics), as a function of (agents,
    buffers, stats) for the iteration's `lax.cond` on `train`."""
    def run(args):
        agents, buffers, stats = args
        buffers = insert(p, buffers, actions, stepped, ended)
        agents, (sums, made), ran, count = update(p, carry, agents, buffers, keys["update"])
        tr = slice(0, p.n_train)
        episode_return = p.by_seed(stepped.info["terminal_return"])[:, tr]
        stats = stats.replace(
            metric_sums={name: stats.metric_sums[name] + sums[name] for name in stats.metric_sums},
            metric_counts={name: stats.metric_counts[name] + made[name] for name in stats.metric_counts},
            update_iterations=stats.update_iterations + ran, updates=stats.updates + count,
            return_sum=stats.return_sum + jnp.sum(jnp.where(ended[:, tr], episode_return, 0.0), 1),
            episodes=stats.episodes + jnp.sum(ended[:, tr], 1).astype(jnp.int32),
            physics_finite=stats.physics_finite & jnp.all(
                jnp.isfinite(p.by_seed(stepped.data.qpos)[:, tr]), axis=(1, 2)))
        return agents, buffers, stats
    return run


# ---- 5. evaluation accounting --------------------------------------------------------------------------
def account_evaluations(p: Parts, evals: Evals, stepped, ended) -> Evals:
    """Returns of the cohorts' episodes, finished evaluations' results (per colour set), the video's next frame."""
    n_seeds, n_train, n_cohorts, n_eval = p.n_seeds, p.n_train, p.n_cohorts, p.n_eval
    layout, n_shifts = p.layout, len(p.layout.eval_colors)
    eval_reward = p.by_seed(stepped.reward)[:, n_train:].reshape(n_seeds, n_cohorts, n_eval)
    eval_ended = ended[:, n_train:].reshape(n_seeds, n_cohorts, n_eval)
    counting = (~evals.ended) & (~evals.restarting[..., None])   # a restarting step earns nothing
    returns = evals.returns + jnp.where(counting, eval_reward, 0.0)
    now_ended = evals.ended | (counting & eval_ended)
    finished = (evals.index >= 0) & jnp.all(now_ended, -1) & ~evals.restarting       # (S, K)
    seed_rows = jnp.arange(n_seeds)[:, None]
    slot_of_eval = jnp.where(finished, evals.index, len(layout.eval_iterations))  # out of range: dropped
    by_set = returns.reshape(n_seeds, n_cohorts, 1 + n_shifts, layout.eval_episodes).mean(-1)   # (S, K, 1 + M)
    results = evals.results.at[seed_rows, slot_of_eval].set(by_set[..., 0], mode="drop")
    shifted = None if not n_shifts else evals.shifted.at[seed_rows, slot_of_eval].set(by_set[..., 1:], mode="drop")
    done = evals.done.at[seed_rows, slot_of_eval].set(True, mode="drop")
    video = film(p, evals, stepped, eval_ended)
    return evals.replace(index=jnp.where(finished, -1, evals.index), restarting=jnp.zeros_like(evals.restarting),
                         ended=now_ended, returns=returns, results=results, done=done, video=video,
                         shifted=shifted)


def film(p: Parts, evals: Evals, stepped, eval_ended):
    """The newest cohort's first env of each seed (default colours) is filmed: frame t of its
    episode at index t."""
    n_seeds, n_train, n_cohorts, n_eval = p.n_seeds, p.n_train, p.n_cohorts, p.n_eval
    filmed = (evals.index >= 0) & (evals.index == evals.video_index[:, None])          # (S, K)
    env0_ended = eval_ended[..., 0] & ~evals.restarting
    record = filmed & (evals.restarting | ~evals.ended[..., 0])
    shape = (n_seeds, n_cohorts, n_eval) + p.env.observation_shape[:2] + (3,)
    shown = p.by_seed(stepped.obs[..., -3:])[:, n_train:].reshape(shape)[:, :, 0]
    last = p.by_seed(stepped.info["terminal_obs"][..., -3:])[:, n_train:].reshape(shape)[:, :, 0]
    shown = jnp.where(env0_ended[..., None, None, None], last, shown)
    step_in_episode = p.by_seed(stepped.info["step"])[:, n_train:].reshape(n_seeds, n_cohorts, n_eval)[:, :, 0]
    t = jnp.where(evals.restarting, 0, jnp.where(env0_ended, p.layout.episode_steps, step_in_episode))
    frame = jnp.sum(jnp.where(record[..., None, None, None], shown, 0), axis=1).astype(jnp.uint8)
    t = jnp.sum(jnp.where(record, t, 0), axis=1)
    return jnp.where(jnp.any(record, 1)[:, None, None, None, None],
                     jax.vmap(lambda v, f, tt: v.at[tt].set(f))(evals.video, frame, t), evals.video)


# ---- 6. a new evaluation starts after this iteration? ------------------------------------------------
def maybe_start_evaluation(p: Parts, carry: Carry, agents, evals: Evals, env_state, iteration_count, train):
    """Where the iteration count reaches an evaluation point, that evaluation takes its cohort slot."""
    eval_points = jnp.asarray(p.layout.eval_iterations, jnp.int32)
    position = jnp.searchsorted(eval_points, iteration_count)
    due = train & (position < eval_points.shape[0]) & (eval_points[jnp.minimum(position, eval_points.shape[0] - 1)]
                                                        == iteration_count)

    def start(args):
        evals, env_rng = args
        return start_evaluation(p.layout, evals, env_rng, policies(p.agent, agents, p.n_seeds), position,
                                carry.eval_key)

    evals, env_rng = jax.lax.cond(due, start, lambda args: args, (evals, env_state.info["rng"]))
    return evals, env_state.replace(info={**env_state.info, "rng": env_rng})


def evaluations_in_flight(carry: Carry) -> bool:
    """Whether some cohort is still running (host side)."""
    return bool(np.any(np.asarray(seeds.to_host(carry.evals.index)) >= 0))
