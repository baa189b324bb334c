"""The training program's state: the carry's types, its static layout, and the fresh carry a run starts from.

`Carry` is everything one chunk of `cibc_jax.program.loop` reads and writes, and exactly what a
checkpoint holds. Every leaf has seeds on its leading axis or is a scalar (so the program
`shard_map`s over devices). `fresh_carry` builds a run's first carry (agents, empty buffers holding
their envs' first frames, reset envs, evaluation 0 started); `start_evaluation` is how an
evaluation takes a cohort slot, here for evaluation 0 and in the loop for the rest.
"""
from __future__ import annotations

import dataclasses
from fractions import Fraction
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cibc_jax import envs
from cibc_jax.program import replay, seeds


class Stats(struct.PyTreeNode):
    """Training statistics summed since the host last read them."""
    metric_sums: dict       # name -> (S,) sum of the metric over the updates that computed it
    metric_counts: dict     # name -> (S,) how many updates computed it (see `Agent.update`'s `counts`)
    update_iterations: jax.Array  # () iterations whose updates ran
    updates: jax.Array      # () updates per seed that ran
    return_sum: jax.Array   # (S,) returns of training episodes that ended
    episodes: jax.Array     # (S,) how many ended
    physics_finite: jax.Array  # (S,) every qpos stayed finite


class Evals(struct.PyTreeNode):
    """Evaluation cohorts in flight and the results so far (seeds on every leading axis)."""
    policy: Any             # `agent.policy_params` (S, K, ...): a frozen copy per cohort
    index: jax.Array        # (S, K) evaluation index a cohort runs, -1 = free
    restarting: jax.Array   # (S, K) its envs restart at the next step
    ended: jax.Array        # (S, K, E) the env's episode has ended
    returns: jax.Array      # (S, K, E) return of the env's episode so far
    results: jax.Array      # (S, n_evals) mean return of each evaluation (dm_control's colours)
    done: jax.Array         # (S, n_evals) that evaluation has finished
    video: jax.Array        # (S, T + 1, H, W, 3) frames of the newest cohort's first episode
    video_index: jax.Array  # (S,) the evaluation the video shows, -1 = none yet
    shifted: Any = None     # (S, n_evals, M) its mean return under each of the M colour shifts (`Layout.eval_colors`)


class Carry(struct.PyTreeNode):
    """Everything a chunk reads and writes; a checkpoint is exactly this."""
    agents: Any             # agent states, seeds stacked (shared leaves unbatched)
    buffers: replay.ReplayBuffer  # (S, ...)
    env_state: envs.State   # S * (N + K * C) envs, seed-major: each seed's N training envs, then its eval envs
    key: jax.Array          # (S, key) advanced every iteration
    eval_key: jax.Array     # (S, key) fixed: evaluation i restarts its envs from fold_in(eval_key, i)
    iteration: jax.Array    # () training iterations done (the same for every seed)
    stats: Stats
    evals: Evals


@dataclasses.dataclass(frozen=True)
class Layout:
    """The static shape of the program: counts and the evaluation schedule, in iterations."""
    seeds: int
    num_envs: int             # N, training envs per seed
    eval_episodes: int        # E, episodes per seed, evaluation and colour set
    cohorts: int              # K (`Schedule.cohorts`)
    eval_iterations: tuple    # iteration after which each evaluation starts (sorted; 0: before training)
    episode_steps: int        # agent steps of one episode (T)
    updates: Fraction         # updates per iteration and seed (N x updates per agent step), exactly
    init_steps: int
    batch_size: int
    seed_loop: str
    eval_colors: tuple = ()   # DMC-GB colour sets evaluated beside the default colours (M of them)
    train_colors: str = "none"   # the DMC-GB set the training envs draw each episode's colours from

    @property
    def cohort_envs(self) -> int:
        """C = E (1 + M): a cohort's envs, the default colours' E first, then E per colour shift."""
        return self.eval_episodes * (1 + len(self.eval_colors))

    @property
    def envs_per_seed(self) -> int:
        return self.num_envs + self.cohorts * self.cohort_envs

    def for_seeds(self, seeds_here: int) -> "Layout":
        return dataclasses.replace(self, seeds=seeds_here)


def _empty_stats(metric_shapes: dict, seeds_here: int) -> Stats:
    names = [k for k in metric_shapes if k != "counts"]
    return Stats(metric_sums={k: jnp.zeros((seeds_here,), jnp.float32) for k in names},
                 metric_counts={k: jnp.zeros((seeds_here,), jnp.float32) for k in names},
                 update_iterations=jnp.zeros((), jnp.int32), updates=jnp.zeros((), jnp.int32),
                 return_sum=jnp.zeros((seeds_here,)), episodes=jnp.zeros((seeds_here,), jnp.int32),
                 physics_finite=jnp.ones((seeds_here,), bool))


def reset_stats(carry: Carry) -> Carry:
    """The carry with its statistics zeroed (after the host has logged them)."""
    zeroed = jax.tree.map(jnp.zeros_like, carry.stats)
    return carry.replace(stats=zeroed.replace(physics_finite=jnp.ones_like(carry.stats.physics_finite)))


def sample_batch(agent, buffer: replay.ReplayBuffer, key: jax.Array, batch_size: int, agent_steps=0) -> dict:
    """One replay batch as `agent.batch_spec` asks for it (its keys, its n-step return), with
    `agent_steps` (the agent steps taken so far) where the spec names it."""
    spec = agent.batch_spec
    batch = replay.sample(buffer, key, batch_size, spec.n_step, spec.discount)
    batch["agent_steps"] = jnp.asarray(agent_steps, jnp.int32)
    return {name: batch[name] for name in spec.keys}


def metric_shapes(agent, states, batch_shapes: dict, key) -> dict:
    """The update's metric names and shapes for one seed (without running it)."""
    return jax.eval_shape(agent.update, seeds.first_seed(states, agent.shared_axes(states)), batch_shapes, key)[1]


def policies(agent, agents, n_seeds: int):
    """Every seed's `policy_params`, all leaves with a seed axis (what acting and evaluation read)."""
    return agent.policy_params(seeds.broadcast_shared(agents, agent.shared_axes(agents), n_seeds))


def init_carry(agent, env: envs.Env, layout: Layout, replay_capacity: int, seed: int) -> Carry:
    """A fresh carry: agents, empty buffers (each holding its envs' first frames), reset envs
    (`init_carry_program`'s, compiled for this call; `runner.fresh_carry` keeps the program)."""
    return init_carry_program(agent, env, layout, replay_capacity, seed)()


def init_carry_program(agent, env: envs.Env, layout: Layout, replay_capacity: int, seed: int):
    """The jitted `() -> Carry` that builds a fresh carry: one compiled program (op by op it compiled
    ~360 small programs: 18 s of a tiny CPU run's start), strongly typed: a weakly typed leaf here
    made the chunk's program differ from a resumed run's (a checkpoint restores strong types), so a
    resume missed the compilation cache."""
    return jax.jit(lambda: strongly_typed(fresh_carry(agent, env, layout, replay_capacity, seed)))


def strongly_typed(tree):
    """Every weakly typed leaf as a strong one of the same dtype (values unchanged)."""
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype) if getattr(x, "weak_type", False) else x,
                        tree)


def _seed_keys(seed: int, n_seeds: int):
    """The run's root key and each seed's four keys (S, 4, key): agent, envs, updates, evaluation."""
    root = jax.random.PRNGKey(seed)
    return root, jax.vmap(lambda k: jax.random.split(k, 4))(jax.random.split(root, n_seeds))


def initial_agents(agent, env: envs.Env, n_seeds: int, seed: int):
    """The agents a fresh carry starts from (what evaluation 0 runs), from the seeds' agent keys."""
    return seeds.init_seeds(agent, _seed_keys(seed, n_seeds)[1][:, 0], env.observation_shape, env.action_size)


def fresh_carry(agent, env: envs.Env, layout: Layout, replay_capacity: int, seed: int) -> Carry:
    """`init_carry`'s computation, untraced (what `init_carry_program` jits)."""
    n_seeds, n_train, per_seed_envs = layout.seeds, layout.num_envs, layout.envs_per_seed
    root, per_seed = _seed_keys(seed, n_seeds)
    agents = initial_agents(agent, env, n_seeds, seed)
    batched = envs.VmapAutoReset(env, n_seeds * per_seed_envs)
    env_keys = jax.vmap(lambda k: jax.random.split(k, per_seed_envs))(per_seed[:, 1]).reshape(
        (n_seeds * per_seed_envs,) + root.shape)
    env_state = jax.jit(batched.reset_from_keys)(env_keys, color_sets(layout, env))
    buffer = replay.init(replay_capacity, n_train, env.observation_shape[:2] + (3,), env.action_size,
                         env.frame_stack, env.max_agent_steps)
    obs = env_state.obs.reshape((n_seeds, per_seed_envs) + env.observation_shape)
    buffers = jax.vmap(lambda f: replay.start_episodes(buffer, f))(obs[:, :n_train, ..., -3:])

    frames = env.observation_shape[:2] + (3,)
    # The batch `update` will see: the replay sampler's output, shapes only.
    batch = jax.eval_shape(lambda b, k: sample_batch(agent, b, k, layout.batch_size), buffer, root)
    names = metric_shapes(agent, agents, batch, root)
    n_cohorts, n_eval, n_evals = layout.cohorts, layout.cohort_envs, len(layout.eval_iterations)
    evals = Evals(policy=jax.tree.map(lambda x: jnp.repeat(x[:, None], n_cohorts, axis=1),
                                      policies(agent, agents, n_seeds)),
                  index=jnp.full((n_seeds, n_cohorts), -1, jnp.int32), restarting=jnp.zeros((n_seeds, n_cohorts), bool),
                  ended=jnp.ones((n_seeds, n_cohorts, n_eval), bool), returns=jnp.zeros((n_seeds, n_cohorts, n_eval)),
                  results=jnp.full((n_seeds, n_evals), jnp.nan, jnp.float32), done=jnp.zeros((n_seeds, n_evals), bool),
                  video=jnp.zeros((n_seeds, layout.episode_steps + 1) + frames, jnp.uint8),
                  video_index=jnp.full((n_seeds,), -1, jnp.int32),
                  shifted=jnp.full((n_seeds, n_evals, len(layout.eval_colors)), jnp.nan, jnp.float32)
                  if layout.eval_colors else None)
    if layout.eval_iterations and layout.eval_iterations[0] == 0:  # evaluation 0 runs the initial policy
        evals, rng = start_evaluation(layout, evals, env_state.info["rng"], policies(agent, agents, n_seeds),
                                      jnp.int32(0), per_seed[:, 3])
        env_state = env_state.replace(info={**env_state.info, "rng": rng})
    return Carry(agents=agents, buffers=buffers, env_state=env_state, key=per_seed[:, 2], eval_key=per_seed[:, 3],
                 iteration=jnp.zeros((), jnp.int32), stats=_empty_stats(names, n_seeds), evals=evals)


def color_sets(layout: Layout, env: envs.Env):
    """Each env's colour rows (start, count), seed-major as the env axis: the training envs draw the
    default colours (or each episode a setting of `train_colors`), each cohort's first E envs the
    default colours, its next E each colour shift's settings in turn (None without a palette)."""
    if not layout.eval_colors and layout.train_colors == "none":
        return None
    ranges = env.color_ranges
    cohort = [ranges["default"]] * layout.eval_episodes + [ranges[c] for c in layout.eval_colors
                                                             for _ in range(layout.eval_episodes)]
    train = ranges["default"] if layout.train_colors == "none" else ranges[layout.train_colors]
    per_seed = [train] * layout.num_envs + cohort * layout.cohorts
    return jnp.asarray(per_seed * layout.seeds, jnp.int32)


def start_evaluation(layout: Layout, evals: Evals, env_rng: jax.Array, frozen, position: jax.Array, eval_key):
    """Evaluation `position` starts: `frozen` (every seed's policy_params) goes into cohort slot
    `position % K`, whose envs restart at the next step from keys fixed by the evaluation's index.
    Every colour set's E envs get the same E keys: the shifted episodes start where the default
    ones do (their colours are drawn from the key apart from the physics), a paired comparison."""
    n_seeds, n_train, n_eval = layout.seeds, layout.num_envs, layout.eval_episodes
    slot = position % layout.cohorts
    policy = jax.tree.map(lambda store, x: store.at[:, slot].set(x), evals.policy, frozen)
    rngs = jax.vmap(lambda kk: jax.random.split(jax.random.fold_in(kk, position), n_eval))(eval_key)
    rngs = jnp.tile(rngs, (1, 1 + len(layout.eval_colors)) + (1,) * (rngs.ndim - 2))
    rng_by_seed = env_rng.reshape((n_seeds, layout.envs_per_seed) + env_rng.shape[1:])
    rng_by_seed = jax.lax.dynamic_update_slice_in_dim(rng_by_seed, rngs, n_train + slot * layout.cohort_envs,
                                                      axis=1)
    evals = evals.replace(
        policy=policy, index=evals.index.at[:, slot].set(position),
        restarting=evals.restarting.at[:, slot].set(True),
        ended=evals.ended.at[:, slot].set(False), returns=evals.returns.at[:, slot].set(0.0),
        video_index=jnp.full((n_seeds,), position, jnp.int32), video=jnp.zeros_like(evals.video))
    return evals, rng_by_seed.reshape(env_rng.shape)
