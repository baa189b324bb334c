"""Batched envs with auto-reset."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cibc_jax.envs.env import Env, State


class VmapAutoReset:
    """`num_envs` copies of `env`, stepped together; ended episodes restart at once.

    An env whose episode ended (termination or time limit) is replaced by a fresh
    `env.reset` within the same `step`, so its new observation stack holds only frames
    of the new episode. What the ended episode produced stays available for replay and
    logging in `info`: `terminal_obs` (the last observation before the reset, equal to
    `obs` where nothing ended) and `terminal_return` (its return, 0 where nothing ended).

    Resets run per *reset group* (`groups`: disjoint index sets over the env axis, default one
    group of all envs): a group's `env.reset` runs under its own `lax.cond` on "one of its envs
    ended", over that group's envs only (groups of one size share one traced reset in a loop).
    Envs whose episodes end in phase belong in one group
    (the training envs of a DMC task: no early terminations, fixed episode length); an
    evaluation cohort that starts mid-episode is a group of its own, so its ends do not re-run
    the training envs' reset (cheetah's reset alone is 200 physics steps). Each env's key
    advances only when that env restarts, so an env's episodes do not depend on the others'.
    Under an outer `vmap` the conds turn into selects and every reset would run every step:
    batch seeds into `num_envs` instead.
    """

    def __init__(self, env: Env, num_envs: int, groups=None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env, self.num_envs = env, int(num_envs)
        groups = [np.arange(num_envs)] if groups is None else [np.asarray(g, np.int32).ravel() for g in groups]
        joined = np.sort(np.concatenate(groups))
        if not np.array_equal(joined, np.arange(num_envs)):
            raise ValueError(f"reset groups must split the {num_envs} envs into disjoint sets, each env once")
        self.groups = tuple(groups)

    def __getattr__(self, name):
        return getattr(self.env, name)

    def _annotate(self, state: State, terminal_obs, terminal_return) -> State:
        return state.replace(info={**state.info, "terminal_obs": terminal_obs,
                                   "terminal_return": terminal_return})

    def reset(self, key: jax.Array) -> State:
        return self.reset_from_keys(jax.random.split(key, self.num_envs))

    def reset_from_keys(self, keys: jax.Array, color_sets: jax.Array | None = None) -> State:
        """Reset every env from its own key (`keys` has one row per env), each drawing its colour
        settings from its row of `color_sets` ((N, 2) start and count; envs with a palette only)."""
        if keys.shape[0] != self.num_envs:
            raise ValueError(f"expected {self.num_envs} keys, got {keys.shape[0]}")
        if color_sets is None:
            state = jax.vmap(self.env.reset)(keys)
        else:
            state = jax.vmap(self.env.reset)(keys, jnp.asarray(color_sets, jnp.int32))
        return self._annotate(state, state.obs, jnp.zeros(self.num_envs))

    def step(self, state: State, action: jax.Array, restart: jax.Array | None = None) -> State:
        """Step every env; where an episode ended, or where `restart` (bool (N,)) is set, start a
        new episode from `env.reset(split(info["rng"])[1])`.

        A forced restart discards what that env's step produced and is not an episode end:
        its `terminal_return` is 0 and `done`/`truncated` keep the stepped values.
        """
        if action.shape != (self.num_envs, self.env.action_size):
            raise ValueError(f"expected actions of shape ({self.num_envs}, {self.env.action_size}), "
                             f"got {action.shape}")
        inner = state.replace(info={k: v for k, v in state.info.items()
                                    if k not in ("terminal_obs", "terminal_return")})
        stepped = jax.vmap(self.env.step)(inner, action)
        ended = stepped.done | stepped.truncated
        renew = ended if restart is None else ended | restart
        terminal_obs = stepped.obs
        terminal_return = jnp.where(ended, stepped.metrics["episode_return"], 0.0)

        def pick(mask, new, old):
            return jnp.where(mask.reshape(mask.shape + (1,) * (new.ndim - 1)), new, old)

        def reset_group(s: State, idx) -> State:
            """Fresh episodes for the envs of group `idx` that renew; the group's others keep theirs."""
            whole = len(idx) == self.num_envs
            part = s if whole else jax.tree.map(lambda x: x[idx], s)
            mask = renew[idx]
            keys = jax.vmap(jax.random.split)(part.info["rng"])           # (n, 2, key)
            if "color_set" in part.info:   # each env keeps its colour set across episodes
                fresh = jax.vmap(self.env.reset)(keys[:, 1], part.info["color_set"])
            else:
                fresh = jax.vmap(self.env.reset)(keys[:, 1])
            fresh = fresh.replace(done=part.done, truncated=part.truncated, reward=part.reward)
            # The fresh state reports this step's flags (callers see the episode ended).
            merged = jax.tree.map(lambda new, old: pick(mask, new, old), fresh, part)
            return merged if whole else jax.tree.map(lambda full, sub: full.at[idx].set(sub), s, merged)

        def maybe_reset(s: State, idx) -> State:
            return jax.lax.cond(jnp.any(renew[idx]), lambda s: reset_group(s, idx), lambda s: s, s)

        for size in sorted({len(idx) for idx in self.groups}):
            same = [idx for idx in self.groups if len(idx) == size]
            if len(same) == 1:
                stepped = maybe_reset(stepped, same[0])
            else:
                # Groups of one size (the evaluation cohorts) share one traced reset, a loop over
                # their index sets: one copy of `env.reset` in the program, however many groups.
                stepped, _ = jax.lax.scan(lambda s, idx: (maybe_reset(s, idx), None), stepped,
                                          jnp.asarray(np.stack(same)))
        return self._annotate(stepped, terminal_obs, terminal_return)
