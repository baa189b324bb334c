"""The reference settings per base agent and task: what `--agent NAME --task TASK` starts from.

The config dataclasses hold the settings every task shares; the references change a few per
task (CURL: a smaller learning rate for cheetah; DrQ-v2: its cfgs/task/*.yaml). `defaults_for`
applies them, the command line starts every new run from it (flags given win), and the
applied values are what config.json records.
"""
from __future__ import annotations

import dataclasses

from cibc_jax.config import AGENT_CONFIGS, CIBCConfig, TrainConfig

# CURL (Laskin et al. 2020), hyperparameter table: learning rate of f_theta, pi_psi, Q_phi 2e-4 for
# cheetah, run; 1e-3 otherwise. SAC here is CIBC's base with CURL's settings.
CURL_SLOW_TASKS = ("cheetah_run",)


def agent_overrides(agent: str, task: str) -> dict:
    """Fields of the base agent's config that differ from its dataclass defaults for `task`."""
    if agent == "sac" and task in CURL_SLOW_TASKS:
        return dict(critic_lr=2e-4, actor_lr=2e-4)
    return {}


def train_overrides(agent: str, task: str) -> dict:
    """Fields of TrainConfig that differ from its dataclass defaults for this agent and task."""
    return {}


def defaults_for(agent: str = "sac", task: str = "walker_walk", cibc: bool | None = None) -> TrainConfig:
    """The reference config of `agent` on `task`; CIBC on or off (None: on for sac, the paper's agent)."""
    if agent not in AGENT_CONFIGS:
        from cibc_jax.config import ConfigError
        raise ConfigError(f"unknown agent {agent!r}; known: {', '.join(AGENT_CONFIGS)}")
    use_cibc = (agent == "sac") if cibc is None else cibc
    base = dataclasses.replace(AGENT_CONFIGS[agent](), **agent_overrides(agent, task))
    return TrainConfig(task=task, agent=base, cibc=CIBCConfig() if use_cibc else None,
                       **train_overrides(agent, task))
