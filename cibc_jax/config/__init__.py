"""Frozen configuration dataclasses, validated in `__post_init__`. Derived values are computed, never stored.

Every invalid value raises `ConfigError` (a `ValueError`) naming the field, so that a library user
gets a typed exception and the CLI can print it as one line. `fields`: a field with its help text
and the checks; `agents`: the base agents' and CIBC's configs; `train`: a run's; `defaults`: the
reference settings a new run starts from, per agent and task.

May import: `envs` (the task registry and the colour sets, to check names). Nothing above it.
"""
from cibc_jax.config.agents import AGENT_CONFIGS, CIBCConfig, CURLConfig, DrQV2Config, SACConfig, agent_name  # noqa: F401
from cibc_jax.config.fields import ConfigError, ConvLayout  # noqa: F401
from cibc_jax.config.train import TrainConfig, differences  # noqa: F401
