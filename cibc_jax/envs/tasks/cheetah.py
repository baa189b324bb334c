"""Cheetah: run (dm_control.suite.cheetah)."""
from __future__ import annotations

import jax
import numpy as np

from cibc_jax.envs.rewards import tolerance
from cibc_jax.envs.tasks.base import Task

_RUN_SPEED = 10.0


class Cheetah(Task):
    domain = "cheetah"
    name = "run"
    control_timestep = 0.01
    reward_terms = ("speed",)
    # One control step from 64 contact states of 4 seeds: max |dqpos| 4.8e-3 at 4/8, 2.2e-7 at 5/10.
    solver_iterations, solver_ls_iterations = 5, 10

    def bind(self, sim):
        super().bind(sim)
        self.torso = sim.body_id("torso")

    def initialize(self, key):
        m = self.sim.mj_model
        limited = np.flatnonzero(m.jnt_limited == 1)
        lo, hi = m.jnt_range[limited].T
        qpos = self.qpos0().at[m.jnt_qposadr[limited]].set(
            jax.random.uniform(key, (len(limited),), minval=lo, maxval=hi))
        # dm_control then lets the cheetah settle for 200 physics steps.
        return qpos, self.zeros_qvel(), {}, 200

    def reward(self, data):
        speed = data.subtree_linvel[self.torso, 0]
        r = tolerance(speed, bounds=(_RUN_SPEED, float("inf")), margin=_RUN_SPEED,
                      value_at_margin=0, sigmoid="linear")
        return r, {"speed": speed}
