"""Cartpole: balance, swingup (dm_control.suite.cartpole), smooth rewards."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from cibc_jax.envs.rewards import tolerance
from cibc_jax.envs.tasks.base import Task


class Cartpole(Task):
    domain = "cartpole"
    control_timestep = 0.01
    action_repeat = 8
    reward_terms = ("upright", "centered", "small_control", "small_velocity")

    def __init__(self, name: str):
        self.name = name
        self.swing_up = name == "swingup"

    def bind(self, sim):
        super().bind(sim)
        self.slider = sim.joint_qpos_adr("slider")
        self.poles = list(range(2, sim.mj_model.nbody))  # bodies after world and cart

    def initialize(self, key):
        nv = self.sim.mj_model.nv
        k_slide, k_hinge, k_extra, k_vel = jax.random.split(key, 4)
        qpos = self.qpos0()
        if self.swing_up:
            qpos = qpos.at[0].set(0.01 * jax.random.normal(k_slide, ()))
            qpos = qpos.at[1].set(jnp.pi + 0.01 * jax.random.normal(k_hinge, ()))
            qpos = qpos.at[2:].set(0.1 * jax.random.normal(k_extra, (nv - 2,)))
        else:
            qpos = qpos.at[0].set(jax.random.uniform(k_slide, (), minval=-0.1, maxval=0.1))
            qpos = qpos.at[1:].set(jax.random.uniform(k_hinge, (nv - 1,), minval=-0.034, maxval=0.034))
        qvel = 0.01 * jax.random.normal(k_vel, (nv,))
        return qpos, qvel, {}, 0

    def reward(self, data):
        pole_cos = data.xmat[jnp.array(self.poles)].reshape(-1, 9)[:, 8]
        upright = (pole_cos + 1) / 2
        centered = (1 + tolerance(data.qpos[self.slider], margin=2)) / 2
        small_control = (4 + tolerance(data.ctrl, margin=1, value_at_margin=0, sigmoid="quadratic")[0]) / 5
        small_velocity = (1 + jnp.min(tolerance(data.qvel[1:], margin=5))) / 2
        r = jnp.mean(upright) * small_control * small_velocity * centered
        return r, {"upright": jnp.mean(upright), "centered": centered,
                   "small_control": small_control, "small_velocity": small_velocity}
