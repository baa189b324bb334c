"""What a DMC task supplies to the generic pixel env: model edits, initial states, reward."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from cibc_jax.envs.physics import Simulator

TaskState = dict[str, jax.Array]


class Task:
    """One dm_control task (`domain_task`), expressed as pure functions of MJX data.

    Subclasses set the class attributes and implement `initialize` and `reward`;
    `bind` is called once with the simulator so that names resolve to ids in Python.
    """

    domain: str = ""
    name: str = ""
    control_timestep: float = 0.0   # dm_control's, in seconds
    action_repeat: int = 4          # CURL / PlaNet protocol
    camera_id: int = 0              # the camera DMC pixel RL renders
    reward_terms: tuple[str, ...] = ()
    # MJX solver budget (dm_control: 100/50). Enough Newton iterations for float32 to
    # converge on this domain's contacts; tests/test_parity.py bounds the one-step error.
    solver_iterations: int = 4
    solver_ls_iterations: int = 8

    @property
    def task_name(self) -> str:
        return f"{self.domain}_{self.name}"

    def adjust_model(self, model: mujoco.MjModel) -> None:
        """Model edits that dm_control's `initialize_episode` makes (the same every episode)."""

    def bind(self, sim: Simulator) -> None:
        self.sim = sim

    def default_task_state(self) -> TaskState:
        """Task state that lives outside qpos/qvel (e.g. reacher's target), with neutral values."""
        return {}

    def apply_task_state(self, data: mjx.Data, task_state: TaskState) -> mjx.Data:
        """Write task state into derived quantities after every kinematics pass."""
        return data

    def initialize(self, key: jax.Array) -> tuple[jax.Array, jax.Array, TaskState, Any]:
        """dm_control's `initialize_episode`: (qpos, qvel, task_state, n_settle_steps).

        Settling steps (cheetah: 200) are run by the env after the state is set.
        """
        raise NotImplementedError

    def reward(self, data: mjx.Data) -> tuple[jax.Array, dict[str, jax.Array]]:
        """dm_control's `get_reward` of a post-step state, and its named terms."""
        raise NotImplementedError

    def terminated(self, data: mjx.Data) -> jax.Array:
        """Termination (none of the DMC tasks here terminate early)."""
        return jnp.array(False)

    # helpers shared by tasks
    def qpos0(self) -> jax.Array:
        return jnp.asarray(self.sim.mj_model.qpos0, jnp.float32)

    def zeros_qvel(self) -> jax.Array:
        return jnp.zeros(self.sim.mj_model.nv, jnp.float32)
