"""What a DMC task supplies to the generic pixel env: model edits, initial states, reward."""
from __future__ import annotations

import importlib
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from cibc_jax.envs.physics import Simulator

TaskState = dict[str, jax.Array]

# Action repeats of the PlaNet benchmark (the six tasks of CURL's Table 1); every other
# task uses 2, as DrQ-v2 does for all of them.
PLANET_ACTION_REPEAT = {"cartpole_swingup": 8, "finger_spin": 2, "reacher_easy": 4, "cheetah_run": 4,
                        "walker_walk": 2, "ball_in_cup_catch": 4}
DEFAULT_ACTION_REPEAT = 2


class Task:
    """One dm_control task (`domain_task`), expressed as pure functions of MJX data.

    Subclasses set the class attributes and implement `initialize` and `reward`;
    `bind` is called once with the simulator so that names resolve to ids in Python.
    """

    domain: str = ""
    name: str = ""
    control_timestep: float = 0.0   # dm_control's, in seconds
    camera_id: int = 0              # the camera DMC pixel RL renders
    reward_terms: tuple[str, ...] = ()
    # MJX solver budget (dm_control: 100/50). Enough Newton iterations for float32 to
    # converge on this domain's contacts; tests/test_parity.py bounds the one-step error.
    solver_iterations: int = 4
    solver_ls_iterations: int = 8
    # Where dm_control keeps each task-state entry (`default_task_state`'s keys): a model field
    # and an element name, e.g. reacher's target is `physics.named.model.geom_pos["target"]`.
    task_state_source: dict[str, tuple[str, str]] = {}

    @property
    def task_name(self) -> str:
        return f"{self.domain}_{self.name}"

    @property
    def action_repeat(self) -> int:
        """The default agent step, in control steps: PlaNet's value for its six tasks, else 2."""
        return PLANET_ACTION_REPEAT.get(self.task_name, DEFAULT_ACTION_REPEAT)

    def xml_and_assets(self) -> tuple[str, dict]:
        """dm_control's model XML and assets of this domain (`get_model_and_assets()`, unless the task
        builds its own)."""
        module = importlib.import_module(f"dm_control.suite.{self.domain}")
        xml, assets = module.get_model_and_assets()
        return xml, dict(assets)

    def load_model(self, edit_assets=None) -> mujoco.MjModel:
        """dm_control's model of this domain, compiled, with `edit_assets` (dict -> dict) applied to
        its assets first where given (DMC-GB's colour edit; the colour probes)."""
        xml, assets = self.xml_and_assets()
        return mujoco.MjModel.from_xml_string(xml, edit_assets(assets) if edit_assets else assets)

    def common_assets(self) -> dict:
        """dm_control's common assets (materials, skybox, visual), which the colour settings edit."""
        return self.xml_and_assets()[1]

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
