"""The agents by name, and the agent a training config describes."""
from __future__ import annotations

from cibc_jax.agent.cibc import CIBC
from cibc_jax.agent.curl import CURL
from cibc_jax.agent.drqv2 import DrQV2
from cibc_jax.agent.sac import SAC
from cibc_jax.config import TrainConfig

# `--agent NAME` -> the base agent's class (its config class is `config.AGENT_CONFIGS[NAME]`).
BASE_AGENTS = {"sac": SAC, "drqv2": DrQV2, "curl": CURL}


def make_agent(cfg: TrainConfig):
    """The base agent of `cfg.agent`, wrapped in CIBC unless `cfg.cibc` is None."""
    base = BASE_AGENTS[cfg.agent_name](cfg.agent)
    return base if cfg.cibc is None else CIBC(base, cfg.cibc)
