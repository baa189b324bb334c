"""The configs' fields and checks: a field with its `--help` text, `ConfigError`, and the checks every
`__post_init__` runs (each names the field and the fix)."""
from __future__ import annotations

import dataclasses
import typing
from typing import Literal


def _f(default, help: str):
    """A dataclass field with its `--help` text (the CLI builds its flags from these)."""
    return dataclasses.field(default=default, metadata={"help": help})


# The convs' operand shapes (cibc_jax.networks.tensor_cores); one help text for every agent's field.
ConvLayout = Literal["auto", "plain", "pad", "s2d"]
_CONV_LAYOUT_HELP = ("the convs' operands in tensor-core shapes, the same function: 'pad' (9 channels -> 16 with zeros), "
                     "'s2d' (the stride-2 first conv as a 2x2 conv over 2x2 blocks, 36 -> 40 channels; others as 'pad'), "
                     "'plain', or 'auto' (plain on the CPU, s2d on GPUs)")


class ConfigError(ValueError):
    """A configuration value that cannot work. The message names the field and the fix."""


def _at_least(obj, minimum, *names):
    for name in names:
        value = getattr(obj, name)
        if value < minimum:
            raise ConfigError(f"{name} must be >= {minimum}, got {value}")


def _positive(obj, *names):
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ConfigError(f"{name} must be > 0, got {value}")


def _choice(obj, name, choices):
    value = getattr(obj, name)
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")


def _literal_choices(obj):
    """Every field typed `Literal[...]` holds one of its values (the type is the one list of choices)."""
    hints = typing.get_type_hints(type(obj))
    for field in dataclasses.fields(obj):
        if typing.get_origin(hints[field.name]) is Literal:
            _choice(obj, field.name, typing.get_args(hints[field.name]))


def _unit_interval(obj, *names):
    for name in names:
        if not 0.0 < getattr(obj, name) <= 1.0:
            raise ConfigError(f"{name} must be in (0, 1], got {getattr(obj, name)}")
