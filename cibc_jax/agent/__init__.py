"""The CIBC agent as pure functions: `init`, `update`, `act` (reusable by other JAX agents)."""
from cibc_jax.agent.state import AgentState, count_params, init, init_seeds
from cibc_jax.agent.updates import act, act_seeds, map_seeds, seed_axes, seed_loop, update, vmap_seeds
from cibc_jax.config import AgentConfig

__all__ = ["AgentConfig", "AgentState", "act", "act_seeds", "count_params", "init", "init_seeds", "map_seeds",
           "seed_axes", "seed_loop", "update", "vmap_seeds"]
