"""Finger: spin (dm_control.suite.finger)."""
from __future__ import annotations

import jax.numpy as jnp

from cibc_jax.envs.physics import first_valid
from cibc_jax.envs.randomizers import randomize_limited_and_rotational_joints
from cibc_jax.envs.tasks.base import Task

_SPIN_VELOCITY = 15.0
_TRIES = 16  # collision-free candidates drawn at once (dm_control retries up to 1000 times)


class Finger(Task):
    domain = "finger"
    name = "spin"
    control_timestep = 0.02
    action_repeat = 2
    reward_terms = ("hinge_velocity",)

    def adjust_model(self, model):
        # dm_control's Spin.initialize_episode: hide target and tip sites, damp the hinge.
        import mujoco
        for site in ("target", "tip"):
            model.site_rgba[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site), 3] = 0
        hinge = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "hinge")
        model.dof_damping[model.jnt_dofadr[hinge]] = 0.03

    def bind(self, sim):
        super().bind(sim)
        self.hinge_dof = sim.joint_dof_adr("hinge")

    def initialize(self, key):
        m, qvel = self.sim.mj_model, self.zeros_qvel()
        qpos, _ = first_valid(
            lambda k: randomize_limited_and_rotational_joints(m, self.qpos0(), k),
            lambda q: ~self.sim.penetrating(self.sim.make_data(q, qvel)), key, _TRIES)
        return qpos, qvel, {}, 0

    def reward(self, data):
        velocity = data.qvel[self.hinge_dof]
        return (velocity <= -_SPIN_VELOCITY).astype(jnp.float32), {"hinge_velocity": velocity}
