"""Extending a run (`--resume RUN --frames N`, N larger): the shorter run's carry as the longer run's.

The longer run keeps everything the shorter one learned and logged (agents, buffers, envs, keys,
counters, the results of its evaluations) and gains room for the evaluations to come. Where the
longer run's evaluations overlap differently it needs more cohorts K of evaluation envs
(`Schedule.cohorts`; adding points never needs fewer); the cohort slots are then rebuilt: an
evaluation in flight moves, with its frozen policy, its envs and its returns so far, from slot
index % K_old to slot index % K_new (the slot the longer run's schedule gives it), and the other
slots start free with freshly reset envs (each evaluation restarts its envs from keys fixed by
its index, so those states never reach a result).

A shorter run's replay buffers hold only its own transitions (`TrainConfig.replay_size`); the
longer run's may hold more, and then grow (`grown_buffers`): the transitions keep their slots (a
buffer that small never wrapped), the new slots are empty, and each episode's start frame moves
to the slot its episode number gives in the larger table of starts.
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from cibc_jax.program import loop
from cibc_jax.config import ConfigError, TrainConfig
from cibc_jax.program.schedule import make_schedule


def extends(saved: TrainConfig, cfg: TrainConfig) -> bool:
    """`cfg` is `saved` with more frames and nothing else changed (`--resume RUN --frames N`)."""
    return cfg.frames > saved.frames and dataclasses.replace(saved, frames=cfg.frames) == cfg


def check_extension(saved: TrainConfig, cfg: TrainConfig) -> None:
    """The longer run must keep the shorter one's evaluation grid; ConfigError saying why not otherwise."""
    problem = make_schedule(saved).extension_problem(make_schedule(cfg))
    if problem:
        raise ConfigError(f"cannot extend the run to {cfg.frames} frames: {problem}")


def carry_shapes(agent, env, layout: loop.Layout, replay_capacity: int, seed: int):
    """The shapes and dtypes of a fresh carry of `layout`, computed without running anything."""
    return jax.eval_shape(lambda: loop.init_carry(agent, env, layout, replay_capacity, seed))


def grown_buffers(old, fresh):
    """The replay buffers `old` (batched over seeds) in the shape of `fresh`'s, which hold at least as
    many transitions per env; `old` itself where the shapes agree."""
    cap_old, cap_new = old.frames.shape[2], fresh.frames.shape[2]
    if cap_old == cap_new:
        return old
    if cap_old > cap_new or int(np.max(np.asarray(old.inserted))) > cap_old:
        raise ConfigError(f"cannot grow a replay buffer of {cap_old} transitions per env that has wrapped "
                          f"into one of {cap_new}")

    def slots(new_leaf, old_leaf):   # (S, N, C, ...): the old slots first, the rest as a fresh buffer's
        new = np.array(new_leaf)
        new[:, :, :cap_old] = np.asarray(old_leaf)
        return new
    grown = {name: slots(getattr(fresh, name), getattr(old, name))
             for name in ("frames", "action", "reward", "terminal", "episode_time", "episode")}
    starts_old, starts = np.asarray(old.starts), np.array(fresh.starts)
    e_old, e_new = starts_old.shape[2], starts.shape[2]
    current = np.asarray(old.current_episode)
    for s, n in np.ndindex(current.shape):   # the episodes whose start frames the old table still holds
        for episode in range(max(0, int(current[s, n]) - e_old + 1), int(current[s, n]) + 1):
            starts[s, n, episode % e_new] = starts_old[s, n, episode % e_old]
    return old.replace(**grown, starts=starts)


def extended_carry(old: loop.Carry, old_layout: loop.Layout, new_layout: loop.Layout, fresh: loop.Carry) -> loop.Carry:
    """`old` (a checkpoint of the shorter run) as a carry of the longer run, whose fresh carry is `fresh`."""
    if old.buffers is not None and fresh.buffers is not None:
        old = old.replace(buffers=grown_buffers(old.buffers, fresh.buffers))
    n_evals = len(new_layout.eval_iterations)
    pad = n_evals - np.shape(old.evals.results)[1]
    results = np.pad(np.asarray(old.evals.results), ((0, 0), (0, pad)), constant_values=np.nan)
    done = np.pad(np.asarray(old.evals.done), ((0, 0), (0, pad)))
    shifted = None if old.evals.shifted is None else np.pad(np.asarray(old.evals.shifted), ((0, 0), (0, pad), (0, 0)),
                                                             constant_values=np.nan)
    if new_layout.cohorts == old_layout.cohorts:
        return old.replace(evals=old.evals.replace(results=results, done=done, shifted=shifted))
    n_seeds, n_train, n_eval = old_layout.seeds, old_layout.num_envs, old_layout.cohort_envs
    k_old, k_new = old_layout.cohorts, new_layout.cohorts
    index = np.asarray(old.evals.index)
    moves = [(s, k, int(index[s, k]) % k_new) for s in range(n_seeds) for k in range(k_old) if index[s, k] >= 0]

    def by_seed(leaf, layout):
        return np.array(leaf).reshape((n_seeds, layout.envs_per_seed) + np.shape(leaf)[1:])

    def env_leaf(new_leaf, old_leaf):
        new, was = by_seed(new_leaf, new_layout), by_seed(old_leaf, old_layout)
        new[:, :n_train] = was[:, :n_train]
        for s, k, j in moves:
            new[s, n_train + j * n_eval:n_train + (j + 1) * n_eval] = was[s, n_train + k * n_eval:n_train + (k + 1) * n_eval]
        return new.reshape(np.shape(new_leaf))

    def slot_leaf(new_leaf, old_leaf):  # (S, K, ...) per cohort slot
        new = np.array(new_leaf)
        for s, k, j in moves:
            new[s, j] = np.asarray(old_leaf)[s, k]
        return new

    fields = {name: jax.tree.map(slot_leaf, getattr(fresh.evals, name), getattr(old.evals, name))
              for name in ("policy", "index", "restarting", "ended", "returns")}
    evals = fresh.evals.replace(**fields, results=results, done=done, shifted=shifted, video=old.evals.video,
                                video_index=old.evals.video_index)
    return old.replace(env_state=jax.tree.map(env_leaf, fresh.env_state, old.env_state), evals=evals)
