"""The CIBC agent as pure functions: `init`, `update`, `act` (reusable by other JAX agents)."""
from cibc_jax.agent.state import AgentState, count_params, init, init_seeds
from cibc_jax.agent.updates import act, seed_axes, update, vmap_seeds
from cibc_jax.config import AgentConfig

__all__ = ["AgentConfig", "AgentState", "act", "count_params", "init", "init_seeds", "seed_axes",
           "update", "vmap_seeds"]
