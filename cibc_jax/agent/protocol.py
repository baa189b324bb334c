"""The agent protocol: what the training loop needs of an agent (SAC, DrQ-v2, CURL, CIBC on any).

An agent is a small static object (a frozen dataclass) whose methods are pure, jittable
functions of an explicit state pytree. The loop never looks inside that state: it batches it
over seeds (`cibc_jax.program.seeds`), donates it to the compiled chunk and checkpoints it by name.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

AgentStateTree = Any

# What a batch can hold: replay's entries, and `agent_steps` (the agent steps taken so far, from the
# loop: schedules such as DrQ-v2's exploration std read it). An agent's `batch_spec.keys` is a subset.
REPLAY_KEYS = ("obs", "next_obs", "action", "reward", "terminal", "discount", "agent_steps")


@dataclasses.dataclass(frozen=True)
class BatchSpec:
    """The replay batch an agent's `update` reads.

    `reward` is the n-step return sum_{j<n} gamma^j r_{t+j}, `next_obs` the observation n steps
    on, `terminal` 1.0 where the window ends in a true termination, and `discount` the factor
    for bootstrapping: gamma^n, 0 after a termination. Windows never cross an episode
    boundary (a time limit inside a window makes the window invalid, as in DrQ-v2's replay)."""
    keys: tuple[str, ...] = ("obs", "next_obs", "action", "reward", "terminal")
    n_step: int = 1
    discount: float = 0.99


@runtime_checkable
class Agent(Protocol):
    """Pure functions over an agent state. Implementations are frozen dataclasses (hashable, static)."""

    #: The base agent's (or wrapper's) hyperparameters, a frozen dataclass.
    config: Any

    @property
    def batch_spec(self) -> BatchSpec:
        """The replay batch `update` reads."""

    @property
    def update_block(self) -> int:
        """`update_many` takes counts that are multiples of this (its static schedule period, >= 1)."""

    def init(self, key: jax.Array, obs_shape: tuple[int, int, int], action_size: int) -> AgentStateTree:
        """Fresh parameters and optimiser states for uint8 observations of `obs_shape` (H, W, C)."""

    def policy_params(self, state: AgentStateTree) -> Any:
        """What `act` reads, selected from `state` (a pure selection, so it applies to trees of
        axes too): evaluation keeps frozen copies of this only."""

    def act(self, policy: Any, obs: jax.Array, key: jax.Array, deterministic: bool = False) -> jax.Array:
        """Actions in [-1, 1] for uint8 observations (..., H, W, C), from `policy_params(state)`."""

    def update(self, state: AgentStateTree, batch: dict, key: jax.Array) -> tuple[AgentStateTree, dict]:
        """One learning step on a replay batch: (new state, scalar metrics). `metrics["counts"]`
        may say, per metric, whether the part that computes it ran (1) or left a placeholder (0)."""

    def update_many(self, state: AgentStateTree, batches: dict, keys: jax.Array) -> tuple[AgentStateTree, dict]:
        """`len(keys)` updates in a row (batches stacked on a leading axis): equal to `update`
        called that many times; metrics stacked likewise."""

    def shared_axes(self, state: AgentStateTree) -> AgentStateTree:
        """A tree like `state` of 0 (per seed) or None (shared by seeds that update in lockstep,
        e.g. a schedule counter that must stay unbatched so `lax.cond`s stay conds)."""


# Optional: `policy_features(policy, obs) -> (..., D) float32`, the encoder's conv features of uint8
# observations that acting reads. Not `features`: base agents already have `features(encoder_params,
# images)`, G_f on float images, which CIBC calls. `probe_layers(state, obs) -> {"conv", "representation",
# "action", "q"}`, float32 (B, D) each: what `cibc_jax.probe` measures (the conv features, G_f's output,
# the policy's mean action and the critics' Q of it).
OPTIONAL_NAMES = ("policy_features", "probe_layers", "pictures")

PROTOCOL_NAMES = ("config", "batch_spec", "update_block", "init", "policy_params", "act", "update",
                  "update_many", "shared_axes")


def check_agent(agent: Any) -> None:
    """Raise TypeError/ValueError, naming what is missing, unless `agent` follows the protocol."""
    missing = [name for name in PROTOCOL_NAMES if not hasattr(agent, name)]
    if missing:
        raise TypeError(f"{type(agent).__name__} is not an Agent: it lacks {', '.join(missing)}")
    unknown = sorted(set(agent.batch_spec.keys) - set(REPLAY_KEYS))
    if unknown:
        raise ValueError(f"{type(agent).__name__}.batch_spec asks for {unknown}, which replay does not "
                         f"provide ({', '.join(REPLAY_KEYS)})")
    if agent.batch_spec.n_step < 1 or int(agent.update_block) < 1:
        raise ValueError(f"{type(agent).__name__}: n_step and update_block must be >= 1")


def scan_updates(update: Callable, state, batches: dict, keys: jax.Array):
    """`update` applied `len(keys)` times in a `lax.scan`: the plain `update_many`."""
    return jax.lax.scan(lambda s, xs: update(s, *xs), state, (batches, keys))


def blocked_updates(update_at: Callable, block: int, state, batches: dict, keys: jax.Array):
    """`update_many` in blocks of `block` updates whose schedule is static inside the block.

    `update_at(state, batch, key, position)` is one update; `position` is the update's place in
    its block (0..block-1, a Python int) or None (the schedule read off the state's counter).
    Valid where the counter is a multiple of `block` at the start (the loop keeps it so); counts
    that are not multiples of `block` fall back to `update_at(..., None)` one by one.
    """
    count = keys.shape[0]
    if block == 1 or count % block:
        return jax.lax.scan(lambda s, xs: update_at(s, *xs, None), state, (batches, keys))

    def run_block(s, xs):
        block_batches, block_keys = xs
        out = []
        for j in range(block):
            s, m = update_at(s, jax.tree.map(lambda x: x[j], block_batches), block_keys[j], j)
            out.append(m)
        return s, jax.tree.map(lambda *ms: jnp.stack(ms), *out)

    reshape = lambda x: x.reshape((count // block, block) + x.shape[1:])  # noqa: E731
    state, metrics = jax.lax.scan(run_block, state, (jax.tree.map(reshape, batches), reshape(keys)))
    return state, jax.tree.map(lambda m: m.reshape((count,) + m.shape[2:]), metrics)
