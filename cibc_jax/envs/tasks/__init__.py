"""The DMC tasks available on MJX, by `domain_task` name."""
from __future__ import annotations

from typing import Callable

from cibc_jax.envs.tasks.ball_in_cup import BallInCup
from cibc_jax.envs.tasks.base import Task
from cibc_jax.envs.tasks.cartpole import Cartpole
from cibc_jax.envs.tasks.cheetah import Cheetah
from cibc_jax.envs.tasks.finger import Finger
from cibc_jax.envs.tasks.reacher import Reacher
from cibc_jax.envs.tasks.walker import Walker

REGISTRY: dict[str, Callable[[], Task]] = {
    "walker_stand": lambda: Walker("stand"),
    "walker_walk": lambda: Walker("walk"),
    "walker_run": lambda: Walker("run"),
    "cheetah_run": Cheetah,
    "cartpole_balance": lambda: Cartpole("balance"),
    "cartpole_swingup": lambda: Cartpole("swingup"),
    "finger_spin": Finger,
    "reacher_easy": lambda: Reacher("easy"),
    "ball_in_cup_catch": BallInCup,
}
TASKS: tuple[str, ...] = tuple(REGISTRY)

__all__ = ["REGISTRY", "TASKS", "Task"]
