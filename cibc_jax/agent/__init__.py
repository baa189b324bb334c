"""Agents as composable parts: base algorithms (SAC, DrQ-v2, CURL) and CIBC as a wrapper over any of them.

Every agent follows `cibc_jax.agent.Agent` (pure `init` / `act` / `update` over an explicit
state pytree); `make_agent(train_config)` builds the one a run describes.
"""
from cibc_jax.agent.cibc import CIBC, CIBCState, transfer_images
from cibc_jax.agent.curl import CURL, CURLState
from cibc_jax.agent.drqv2 import DrQV2, DrQV2State
from cibc_jax.agent.protocol import REPLAY_KEYS, Agent, BatchSpec, check_agent
from cibc_jax.agent.registry import BASE_AGENTS, make_agent
from cibc_jax.agent.sac import SAC, SACState
from cibc_jax.config import CIBCConfig, CURLConfig, DrQV2Config, SACConfig


def count_params(tree) -> int:
    """The number of scalars in a pytree (parameters, say)."""
    import jax
    return int(sum(x.size for x in jax.tree.leaves(tree)))


__all__ = ["Agent", "BASE_AGENTS", "BatchSpec", "CIBC", "CIBCConfig", "CIBCState", "CURL", "CURLConfig", "CURLState",
           "DrQV2", "DrQV2Config", "DrQV2State", "REPLAY_KEYS", "SAC", "SACConfig", "SACState", "check_agent",
           "count_params", "make_agent", "transfer_images"]
