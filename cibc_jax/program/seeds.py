"""How seeds run: one after another or vmapped on a device, and split over devices.

Seeds are independent agents stacked on a leading axis. Leaves that an agent marks as
shared (`Agent.shared_axes`: None, e.g. CIBC's schedule counter) are not stacked: the
seeds update in lockstep, so the counter stays unbatched and `lax.cond`s on it stay conds.

On one device (`kind`):
* `map`: `lax.map` runs the single-seed program once per seed (shared leaves broadcast in
  and taken back out). Each seed's update is exactly the unbatched program.
* `vmap`: one batched program. Every conv of a seed-batched network becomes a grouped conv
  (`feature_group_count` = seeds), whose gradient kernels are slow on GPUs.

Over devices: a 1-D `("seed",)` mesh splits every per-seed leaf along its leading axis, and
`per_device` `shard_map`s a program so that each device runs the single-device program on
its seeds; nothing crosses devices.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cibc_jax.config import ConfigError

KINDS = ("map", "vmap")


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"seed loop must be 'vmap' or 'map', got {kind!r}")


def init_seeds(agent, keys: jax.Array, obs_shape, action_size: int):
    """One independent agent per key, stacked on a leading axis; shared leaves unbatched."""
    states = jax.vmap(lambda k: agent.init(k, obs_shape, action_size))(keys)
    return unshare(states, agent.shared_axes(states))


def unshare(states, axes):
    """Take one copy (seed 0) of every leaf that `axes` marks shared (None)."""
    return jax.tree.map(lambda a, x: x if a == 0 or x is None else x[0], axes, states, is_leaf=lambda a: a is None)


def broadcast_shared(states, axes, seeds: int):
    """Every leaf with a seed axis: the shared (None) leaves of `axes` broadcast to `seeds` copies."""
    return jax.tree.map(lambda a, x: x if a == 0 or x is None else jnp.broadcast_to(x, (seeds,) + jnp.shape(x)),
                        axes, states, is_leaf=lambda a: a is None)


def seed_at(states, axes, seed: int):
    """One seed's state alone: per-seed leaves indexed at `seed`, shared leaves as they are."""
    return jax.tree.map(lambda a, x: x[seed] if a == 0 and x is not None else x, axes, states,
                        is_leaf=lambda a: a is None)


def first_seed(states, axes):
    """Seed 0's state alone (`seed_at(states, axes, 0)`)."""
    return seed_at(states, axes, 0)


def over_seeds(kind: str, fn: Callable, shared_axes: Callable) -> Callable:
    """`fn(state, *args)` run for every seed: `(states, *args stacked by seed) -> outputs stacked by seed`.

    `states` has its shared leaves unbatched (see `init_seeds`); every output gains a
    leading seed axis, shared ones too (take them back with `unshare`).
    """
    _check_kind(kind)

    def wrapped(states, *args):
        axes = shared_axes(states)
        if kind == "vmap":
            return jax.vmap(fn, in_axes=(axes,) + (0,) * len(args), out_axes=0)(states, *args)
        seeds = jax.tree.leaves(args)[0].shape[0]
        return jax.lax.map(lambda xs: fn(*xs), (broadcast_shared(states, axes, seeds),) + tuple(args))
    return wrapped


def _learning_over_seeds(kind: str, agent, fn: Callable) -> Callable:
    """`fn(state, batches, keys) -> (state, metrics)` over seeds, shared leaves kept unbatched."""
    run = over_seeds(kind, fn, agent.shared_axes)

    def wrapped(states, batches, keys):
        new, metrics = run(states, batches, keys)
        return unshare(new, agent.shared_axes(states)), metrics
    return wrapped


def update_seeds(kind: str, agent) -> Callable:
    """`agent.update` over seeds: `(states, batches, keys) -> (states, metrics per seed)`."""
    return _learning_over_seeds(kind, agent, agent.update)


def update_many_seeds(kind: str, agent) -> Callable:
    """`agent.update_many` per seed: `(states, batches (S, n, ...), keys (S, n)) -> (states, metrics (S, n))`."""
    return _learning_over_seeds(kind, agent, agent.update_many)


def act_seeds(kind: str, agent, deterministic: bool = False) -> Callable:
    """`agent.act` over seeds: `(policies (S, ...), obs (S, ..., H, W, C), keys (S,)) -> actions (S, ..., A)`.

    `policies` are `agent.policy_params` with every leaf stacked by seed (`loop.policies`)."""
    return over_seeds(kind, lambda p, o, k: agent.act(p, o, k, deterministic),
                      lambda policy: jax.tree.map(lambda _: 0, policy))


# ------------------------------------------------------------------------------------ devices

def resolve_devices(devices: str | int, seeds: int, available: Sequence | None = None) -> list:
    """The devices to shard seeds over: 'all' (the most that divide the seeds) or a count,
    which must divide the seeds (no padding: a padded seed would cost a device for nothing)."""
    available = list(jax.devices() if available is None else available)
    if jax.process_count() > 1:   # one program over every process's devices: each process steps its own seeds
        if devices not in ("all", None) and str(devices) != str(len(available)):
            raise ConfigError(f"--devices {devices}: a run of {jax.process_count()} processes uses all their "
                              f"{len(available)} devices (--devices all)")
        if seeds % len(available):
            raise ConfigError(f"seeds {seeds} do not divide over the {len(available)} devices of the "
                              f"{jax.process_count()} processes; use a multiple of {len(available)} seeds")
        return available
    if devices not in ("all", None):
        count = int(devices) if str(devices).isdigit() else 0
        if count < 1:
            raise ConfigError(f"--devices must be 'all' or a positive count, got {devices!r}")
        devices = count
        if devices > len(available):
            raise ConfigError(f"devices {devices}: {len(available)} device(s) available")
        if seeds % devices:
            raise ConfigError(f"seeds {seeds} do not divide over {devices} devices; "
                              f"use a multiple of {devices} seeds or fewer devices")
        return available[:devices]
    n = min(len(available), seeds)
    while seeds % n:  # the largest count that divides the seeds
        n -= 1
    return available[:n]


def to_host(tree):
    """Device values -> numpy; with several processes every process gets every seed (a collective:
    every process must call it at the same point)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def seed_mesh(devices: Sequence):
    """The 1-D 'seed' mesh over `devices` that seeds are split along."""
    from jax.sharding import Mesh
    return Mesh(np.asarray(devices), ("seed",))


def seed_specs(tree: Any):
    """PartitionSpecs splitting every leaf with a leading axis along it; scalars replicate.

    Every array the loop carries with a leading axis is indexed by seed (agents, buffers,
    keys) or seed-major (env states: seeds x envs), so splitting that axis keeps each
    seed's data, and its gradients, on one device.
    """
    from jax.sharding import PartitionSpec
    return jax.tree.map(lambda leaf: PartitionSpec("seed") if jnp.ndim(leaf) else PartitionSpec(), tree)


def seed_shardings(tree: Any, devices: Sequence):
    """`seed_specs` as NamedShardings over the `seed_mesh` of `devices`."""
    from jax.sharding import NamedSharding
    mesh = seed_mesh(devices)
    return jax.tree.map(lambda spec: NamedSharding(mesh, spec), seed_specs(tree))


def per_device(make: Callable[[int], Callable], seeds: int, devices: Sequence, in_specs, out_specs,
               donate: tuple = (), static_argnums: tuple = ()) -> Callable:
    """jit `make(seeds)` on one device, or `shard_map` `make(seeds / devices)` over a 'seed' mesh.

    Under `shard_map` each device runs exactly the single-device program on its seeds:
    nothing crosses devices, so gradients never mix.
    """
    if len(devices) == 1:
        return jax.jit(make(seeds), donate_argnums=donate, static_argnums=static_argnums)
    local = make(seeds // len(devices))
    mesh = seed_mesh(devices)
    from jax.sharding import NamedSharding
    # Explicit output shardings: left to XLA, zero-size leaves come back replicated, and the
    # next call (which wants them split like every other leaf) refuses them.
    out_shardings = jax.tree.map(lambda spec: NamedSharding(mesh, spec), out_specs)
    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False),
                   donate_argnums=donate, static_argnums=static_argnums, out_shardings=out_shardings)
