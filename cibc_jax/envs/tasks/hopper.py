"""Hopper: stand, hop (dm_control.suite.hopper)."""
from __future__ import annotations


from cibc_jax.envs.randomizers import randomize_limited_and_rotational_joints
from cibc_jax.envs.rewards import tolerance
from cibc_jax.envs.tasks.base import Task

_STAND_HEIGHT = 0.6
_HOP_SPEED = 2.0


class Hopper(Task):
    domain = "hopper"
    control_timestep = 0.02
    # One control step from 64 contact states of 4 seeds: max |dqpos| 3.9e-4 at 4/8, 8.8e-7 at 5/10.
    solver_iterations, solver_ls_iterations = 5, 10

    def __init__(self, name: str):
        if name not in ("stand", "hop"):
            raise ValueError(f"unknown hopper task {name!r}")
        self.name = name
        self.hopping = name == "hop"
        self.reward_terms = ("standing", "hopping") if self.hopping else ("standing", "small_control")

    def bind(self, sim):
        super().bind(sim)
        self.torso, self.foot = sim.body_id("torso"), sim.body_id("foot")

    def initialize(self, key):
        qpos = randomize_limited_and_rotational_joints(self.sim.mj_model, self.qpos0(), key)
        return qpos, self.zeros_qvel(), {}, 0

    def reward(self, data):
        # dm_control: height of the torso's centre of mass over the foot's; speed from a
        # subtreelinvel sensor on the torso (data.subtree_linvel here).
        height = data.xipos[self.torso, 2] - data.xipos[self.foot, 2]
        standing = tolerance(height, (_STAND_HEIGHT, 2.0))
        if self.hopping:
            hopping = tolerance(data.subtree_linvel[self.torso, 0], bounds=(_HOP_SPEED, float("inf")),
                                margin=_HOP_SPEED / 2, value_at_margin=0.5, sigmoid="linear")
            return standing * hopping, {"standing": standing, "hopping": hopping}
        small_control = tolerance(data.ctrl, margin=1, value_at_margin=0, sigmoid="quadratic").mean()
        small_control = (small_control + 4) / 5
        return standing * small_control, {"standing": standing, "small_control": small_control}
