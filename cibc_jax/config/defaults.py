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
# cheetah, run, 1e-3 otherwise; observations rendered at 100x100 and cropped to 84x84. The table's
# batch (512 for cheetah, 128 otherwise) is not what its final runs used: its author says they ran
# batch 512 (MishaLaskin/curl issue #15), so 512 throughout. SAC here is CIBC's base with CURL's settings (batch 512 throughout,
# no crop: the CIBC paper's setting as this project read it, docs/DESIGN.md).
CURL_SLOW_TASKS = ("cheetah_run",)

# DrQ-v2's cfgs/task/*.yaml: each task is `easy` (std schedule over 100k agent steps), `medium`
# (500k) or `hard` (2M; none here), and the walker tasks use 1-step returns and batch 512;
# quadruped_run a 100k replay buffer (cfgs/config.yaml: 1M, batch 256, 3-step returns).
DRQV2_EASY = ("cartpole_balance", "cartpole_balance_sparse", "cartpole_swingup", "ball_in_cup_catch", "finger_spin",
              "hopper_stand", "pendulum_swingup", "walker_stand", "walker_walk")
DRQV2_MEDIUM = ("cartpole_swingup_sparse", "cheetah_run", "finger_turn_easy", "finger_turn_hard", "hopper_hop",
                "quadruped_run", "quadruped_walk", "reacher_easy", "reacher_hard", "walker_run")


def agent_overrides(agent: str, task: str) -> dict:
    """Fields of the base agent's config that differ from its dataclass defaults for `task`."""
    if agent == "sac" and task in CURL_SLOW_TASKS:
        return dict(critic_lr=2e-4, actor_lr=2e-4)
    if agent == "curl" and task in CURL_SLOW_TASKS:
        return dict(critic_lr=2e-4, actor_lr=2e-4, encoder_lr=2e-4)
    if agent == "drqv2":
        return dict(std_steps=100_000 if task in DRQV2_EASY else 500_000,
                    n_step=1 if task.startswith("walker_") else 3)
    return {}


def train_overrides(agent: str, task: str) -> dict:
    """Fields of TrainConfig that differ from its dataclass defaults for this agent and task."""
    if agent == "curl":
        return dict(batch_size=512, height=100, width=100)
    if agent == "drqv2":
        # 4000 seed frames at action repeat 2 (uniform actions, no updates); one update every 2 agent steps.
        return dict(batch_size=512 if task.startswith("walker_") else 256,
                    replay_capacity=100_000 if task == "quadruped_run" else 1_000_000,
                    init_steps=2000, updates_per_step=0.5, action_repeat=2)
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
