"""Finger: spin, turn_easy, turn_hard (dm_control.suite.finger)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cibc_jax.envs.physics import first_valid
from cibc_jax.envs.randomizers import randomize_limited_and_rotational_joints
from cibc_jax.envs.tasks.base import Task

_SPIN_VELOCITY = 15.0
_TARGET_RADIUS = {"turn_easy": 0.07, "turn_hard": 0.03}
_TRIES = 16  # collision-free candidates drawn at once (dm_control retries up to 1000 times)


class Finger(Task):
    domain = "finger"
    control_timestep = 0.02

    def __init__(self, name: str = "spin"):
        if name != "spin" and name not in _TARGET_RADIUS:
            raise ValueError(f"unknown finger task {name!r}")
        self.name = name
        self.turn = name != "spin"
        # The smallest budget that passes dynamics parity from 64 contact states of 4 seeds: 4/8 (the
        # default; max |dqpos| turn 3.1e-5, spin 5.5e-5). 3/6 passed 8 states of one seed (8.4e-6,
        # 1.7e-5) but not the wider set (turn 3.9e-3, spin 1.6e-3).
        self.reward_terms = ("distance_to_target",) if self.turn else ("hinge_velocity",)
        # Turn keeps its target in the model (site_pos), drawn anew every episode.
        self.task_state_source = {"target_pos": ("site_pos", "target")} if self.turn else {}

    def adjust_model(self, model):
        site = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)  # noqa: E731
        if self.turn:
            # dm_control's Turn.initialize_episode sets the target's size every episode.
            model.site_size[site("target"), 0] = _TARGET_RADIUS[self.name]
            return
        # dm_control's Spin.initialize_episode: hide target and tip sites, damp the hinge.
        for name in ("target", "tip"):
            model.site_rgba[site(name), 3] = 0
        hinge = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "hinge")
        model.dof_damping[model.jnt_dofadr[hinge]] = 0.03

    def bind(self, sim):
        super().bind(sim)
        m = sim.mj_model
        self.hinge_dof = sim.joint_dof_adr("hinge")
        self.target, self.tip = sim.site_id("target"), sim.site_id("tip")
        self.target_radius = float(m.site_size[self.target, 0])
        # The spinner's hinge is fixed in the world: its anchor is a constant of the model.
        data = mujoco.MjData(m)
        mujoco.mj_kinematics(m, data)
        hinge = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hinge")
        self.hinge_xz = np.asarray(data.xanchor[hinge, [0, 2]], np.float32)
        cap1 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "cap1")
        self.turn_radius = float(m.geom_size[cap1].sum())  # dm_control: geom_size['cap1'].sum()
        self.target_y = float(m.site_pos[self.target, 1])

    def default_task_state(self):
        if not self.turn:
            return {}
        return {"target_pos": jnp.asarray(self.sim.mj_model.site_pos[self.target], jnp.float32)}

    def apply_task_state(self, data, task_state):
        if not self.turn:
            return data
        # The target site hangs off the world body, so its world position is its site_pos.
        return data.replace(site_xpos=data.site_xpos.at[self.target].set(task_state["target_pos"]))

    def initialize(self, key):
        m, qvel = self.sim.mj_model, self.zeros_qvel()
        k_target, k_joints = jax.random.split(key)
        task_state = {}
        if self.turn:
            angle = jax.random.uniform(k_target, (), minval=-jnp.pi, maxval=jnp.pi)
            x = self.hinge_xz[0] + self.turn_radius * jnp.sin(angle)
            z = self.hinge_xz[1] + self.turn_radius * jnp.cos(angle)
            task_state = {"target_pos": jnp.stack([x, jnp.float32(self.target_y), z])}
        qpos, _ = first_valid(
            lambda k: randomize_limited_and_rotational_joints(m, self.qpos0(), k),
            lambda q: ~self.sim.penetrating(self.sim.make_data(q, qvel)), k_joints, _TRIES)
        return qpos, qvel, task_state, 0

    def reward(self, data):
        if self.turn:
            # dm_control's dist_to_target: the tip's distance to the target in the x-z plane, minus its radius.
            offset = data.site_xpos[self.target, jnp.array([0, 2])] - data.site_xpos[self.tip, jnp.array([0, 2])]
            distance = jnp.linalg.norm(offset) - self.target_radius
            return (distance <= 0).astype(jnp.float32), {"distance_to_target": distance}
        velocity = data.qvel[self.hinge_dof]
        return (velocity <= -_SPIN_VELOCITY).astype(jnp.float32), {"hinge_velocity": velocity}
