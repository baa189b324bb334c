"""Quadruped: walk, run (dm_control.suite.quadruped).

dm_control builds the model with `quadruped.make_model(floor_size=...)`: walls, ball, target,
height-field terrain and rangefinders removed, so every visible geom is a primitive the
renderer draws (the height field stays an asset that no geom uses).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from cibc_jax.envs.rewards import tolerance
from cibc_jax.envs.tasks.base import Task

_TIME_LIMIT = 20.0  # seconds (dm_control's _DEFAULT_TIME_LIMIT): 1000 control steps of 0.02 s
_SPEEDS = {"walk": 0.5, "run": 5.0}
_HEIGHT_STEP = 0.01   # dm_control raises the body by 1 cm until nothing touches
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = 0, 2, 3, 4, 5, 6


def _lowest_points(types: np.ndarray, sizes: jax.Array, xpos: jax.Array, xmat: jax.Array) -> jax.Array:
    """The lowest world z of each primitive geom (the support point in -z), (G,)."""
    rot = xmat.reshape(-1, 3, 3)
    up = rot[:, 2, :]                     # world z in each geom's frame: row 2 of R
    r, h = sizes[:, 0], sizes[:, 1]
    axis_z = jnp.abs(up[:, 2])            # |cos| between the geom's z axis and the world's
    radial = jnp.sqrt(jnp.maximum(1 - axis_z ** 2, 0.0))
    reach = jnp.select(
        [types == _SPHERE, types == _CAPSULE, types == _ELLIPSOID, types == _CYLINDER, types == _BOX],
        [r, r + h * axis_z, jnp.linalg.norm(up * sizes, axis=-1), h * axis_z + r * radial,
         jnp.sum(jnp.abs(up) * sizes, axis=-1)], default=0.0)
    return xpos[:, 2] - reach


class Quadruped(Task):
    domain = "quadruped"
    control_timestep = 0.02
    camera_id = 2  # the pixel camera DrQ-v2 uses for the quadruped ('y', tracking the body)
    reward_terms = ("upright", "move", "torso_velocity")
    # One control step from 64 contact states of 4 seeds' random rollouts: max |dqpos| 3.8e-2 at 4
    # iterations, 6.3e-3 at 5, 8.3e-5 at 6, 9.6e-7 at 8 (the parity bar is 1e-4): 6 is the smallest.
    solver_iterations, solver_ls_iterations = 6, 12

    def __init__(self, name: str):
        if name not in _SPEEDS:
            raise ValueError(f"unknown quadruped task {name!r}")
        self.name = name
        self.speed = _SPEEDS[name]

    def xml_and_assets(self):
        from dm_control.suite import common, quadruped
        return quadruped.make_model(floor_size=_TIME_LIMIT * self.speed), dict(common.ASSETS)

    def bind(self, sim):
        super().bind(sim)
        m = sim.mj_model
        self.torso = sim.body_id("torso")
        self.site = sim.site_id("torso")  # the velocimeter's site
        self.site_body = int(m.site_bodyid[self.site])
        self.site_root = int(m.body_rootid[self.site_body])
        self.root_qpos = sim.joint_qpos_adr("root")
        floor = sim.geom_id("floor")
        body_geoms = [g for g in range(m.ngeom) if g != floor and m.geom_contype[g] & m.geom_conaffinity[floor]
                      or g != floor and m.geom_conaffinity[g] & m.geom_contype[floor]]
        unsupported = [g for g in body_geoms if m.geom_type[g] not in (_SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX)]
        if unsupported:
            raise ValueError(f"quadruped geoms {unsupported} are not primitives; the reset height cannot be found")
        self.body_geoms = np.asarray(body_geoms, np.int32)
        self.body_geom_types = np.asarray(m.geom_type[body_geoms], np.int32)
        self.floor_z = float(m.geom_pos[floor, 2])
        if any(m.geom_margin[body_geoms]) or m.geom_margin[floor]:
            raise ValueError("the reset height assumes zero contact margins, as dm_control's model has")

    def initialize(self, key):
        """dm_control's Move.initialize_episode: a uniformly random orientation, joints at rest,
        and the body raised in 1 cm steps from z = 0 until no geom touches the floor.

        The height is found in closed form: the first multiple of 1 cm at which every geom's
        lowest point is above the floor (MuJoCo reports a contact at distance <= margin = 0).
        With the joints at rest the body's own geoms never touch each other, so the floor is
        the only contact there is (dm_control's loop would never end otherwise).
        """
        m = self.sim.mj_model
        orientation = jax.random.normal(key, (4,))
        orientation = orientation / jnp.linalg.norm(orientation)
        qpos = self.qpos0().at[self.root_qpos:self.root_qpos + 3].set(0.0)
        qpos = qpos.at[self.root_qpos + 3:self.root_qpos + 7].set(orientation)
        data = mjx.kinematics(self.sim.model, mjx.make_data(self.sim.model).replace(qpos=qpos))
        lowest = jnp.min(_lowest_points(self.body_geom_types, jnp.asarray(m.geom_size[self.body_geoms]),
                                        data.geom_xpos[self.body_geoms], data.geom_xmat[self.body_geoms]))
        steps = jnp.maximum(jnp.floor((self.floor_z - lowest) / _HEIGHT_STEP) + 1, 0.0)
        qpos = qpos.at[self.root_qpos + 2].set(steps * _HEIGHT_STEP)
        return qpos, self.zeros_qvel(), {}, 0

    def torso_velocity(self, data) -> jax.Array:
        """The velocimeter: the torso site's linear velocity in the site's frame.

        `cvel` is each body's spatial velocity (angular, linear) at its tree's centre of mass
        `subtree_com[root]`; the linear velocity at the site is lin + ang x (site - com).
        """
        ang, lin = data.cvel[self.site_body, :3], data.cvel[self.site_body, 3:]
        offset = data.site_xpos[self.site] - data.subtree_com[self.site_root]
        world = lin + jnp.cross(ang, offset)
        return data.site_xmat[self.site].reshape(3, 3).T @ world

    def reward(self, data):
        upright = data.xmat[self.torso].reshape(3, 3)[2, 2]
        # dm_control's _upright_reward(deviation_angle=0): linear from 0 upside down to 1 upright.
        upright_reward = tolerance(upright, bounds=(1.0, float("inf")), sigmoid="linear", margin=2.0,
                                   value_at_margin=0)
        velocity = self.torso_velocity(data)[0]
        move = tolerance(velocity, bounds=(self.speed, float("inf")), margin=self.speed, value_at_margin=0.5,
                         sigmoid="linear")
        return upright_reward * move, {"upright": upright_reward, "move": move, "torso_velocity": velocity}
