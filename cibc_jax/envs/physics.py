"""Loading DMC models onto MJX, and the physics step with dm_control's semantics.

Every model comes from dm_control's own package
(`dm_control.suite.<domain>.get_model_and_assets()`, through `Task.load_model`); the only changes are the MJX
adjustments listed in `MJX_ADJUSTMENTS` (and documented in docs/DESIGN.md) plus the
model edits dm_control's own tasks make in `initialize_episode`.
"""
from __future__ import annotations

import copy
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from cibc_jax.envs.mjx_contact import use_mujoco_capsule_frames

MJX_ADJUSTMENTS = {
    "energy flag off": "MJX does not implement mjENBL_ENERGY (cartpole enables it); it only "
                       "fills data.energy, which no DMC task reads, so dynamics are unchanged.",
    "solver iterations": "iterations/ls_iterations default to 4/8 (walker: 8/8) instead of dm_control's 100/50: "
                         "in float32 the solver never reaches dm_control's 1e-8 tolerance, so every "
                         "step would run all iterations (46 ms vs 12 ms per walker control step on an "
                         "H100); the parity tests bound the one-step qpos error at these values.",
    "capsule contact frame": "plane-capsule contacts take MuJoCo's tangent (the capsule axis projected on the "
                             "plane) also where the axis is within 30 degrees of the normal, where MJX 3.17 "
                             "falls back to a fixed tangent and turns the pyramidal friction cone "
                             "(envs/mjx_contact.py).",
}
use_mujoco_capsule_frames()  # before anything is traced


def adjust_for_mjx(model: mujoco.MjModel, iterations: int, ls_iterations: int) -> None:
    """Apply `MJX_ADJUSTMENTS` in place."""
    model.opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_ENERGY)
    model.opt.iterations = int(iterations)
    model.opt.ls_iterations = int(ls_iterations)


class Simulator:
    """An MJX model plus dm_control's control-step semantics.

    A control step sets `ctrl`, runs `n_substeps` physics steps and then brings every
    position- and velocity-derived quantity in line with the new qpos/qvel, as
    dm_control's `Physics.step` does (its mj_step2 + mj_step1 "legacy step"), so that
    rewards and pixels of the post-step state match `task.get_reward(physics)`.
    """

    def __init__(self, model: mujoco.MjModel, control_timestep: float):
        self.mj_model = model
        # On this process's first device: MJX's default, jax.devices()[0], is process 0's in a run of several.
        self.model = mjx.put_model(model, device=jax.local_devices()[0])
        n = control_timestep / model.opt.timestep
        if abs(n - round(n)) > 1e-6:
            raise ValueError(f"control timestep {control_timestep} is not a multiple of the "
                             f"physics timestep {model.opt.timestep}")
        self.n_substeps = int(round(n))
        self.control_timestep = float(control_timestep)
        # dm_control's action_spec: the actuator's ctrlrange where ctrllimited, unbounded otherwise.
        limited = np.asarray(model.actuator_ctrllimited, bool)
        low, high = np.asarray(model.actuator_ctrlrange, np.float32).T
        self.ctrl_range = (np.where(limited, low, -np.inf).astype(np.float32),
                           np.where(limited, high, np.inf).astype(np.float32))

    # ------------------------------------------------------------------ names
    def body_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_BODY, name)

    def geom_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_GEOM, name)

    def site_id(self, name: str) -> int:
        return self._id(mujoco.mjtObj.mjOBJ_SITE, name)

    def joint_qpos_adr(self, name: str) -> int:
        return int(self.mj_model.jnt_qposadr[self._id(mujoco.mjtObj.mjOBJ_JOINT, name)])

    def joint_dof_adr(self, name: str) -> int:
        return int(self.mj_model.jnt_dofadr[self._id(mujoco.mjtObj.mjOBJ_JOINT, name)])

    def _id(self, obj, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, obj, name)
        if i < 0:
            raise KeyError(f"no {obj.name[6:].lower()} named {name!r} in the model")
        return int(i)

    def with_model(self, model: mjx.Model) -> "Simulator":
        """This simulator stepping `model` instead (e.g. a traced argument): one compiled program
        then serves every model of the same structure, whatever its values (domain randomisation;
        tests/test_parity.py's one-step program). The physics methods read only `model` and the
        substeps."""
        other = copy.copy(self)
        other.model = model
        return other

    # ------------------------------------------------------------------ physics
    def make_data(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """Fresh data at (qpos, qvel) with every derived quantity computed (mj_forward)."""
        data = mjx.make_data(self.model)
        data = data.replace(qpos=jnp.asarray(qpos, data.qpos.dtype), qvel=jnp.asarray(qvel, data.qvel.dtype))
        # mj_forward leaves subtree_linvel to sensors; rewards read it, so compute it here.
        return mjx.subtree_vel(self.model, mjx.forward(self.model, data))

    def physics_steps(self, data: mjx.Data, n: int) -> mjx.Data:
        """`n` raw mj_step calls (no re-sync), e.g. dm_control's settling steps."""
        return jax.lax.fori_loop(0, n, lambda _, d: mjx.step(self.model, d), data)

    def sync(self, data: mjx.Data) -> mjx.Data:
        """Position/velocity-derived quantities for the current qpos/qvel (dm_control's mj_step1 part)."""
        m = self.model
        data = mjx.kinematics(m, data)
        data = mjx.com_pos(m, data)
        data = mjx.camlight(m, data)
        data = mjx.com_vel(m, data)
        return mjx.subtree_vel(m, data)

    def control_step(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """One control step with `ctrl` held: `n_substeps` physics steps, then `sync`."""
        data = data.replace(ctrl=ctrl)
        return self.sync(self.physics_steps(data, self.n_substeps))

    def penetrating(self, data: mjx.Data) -> jax.Array:
        """True where MuJoCo would report contacts (ncon > 0) for this state."""
        if data.contact.dist.size == 0:
            return jnp.array(False)
        return jnp.any(data.contact.dist < 0)


def first_valid(sample: Callable[[jax.Array], jax.Array], valid: Callable[[jax.Array], jax.Array],
                key: jax.Array, tries: int) -> tuple[jax.Array, jax.Array]:
    """Rejection sampling with a fixed budget: the first of `tries` samples that is valid.

    dm_control loops until a sample is valid; a jitted loop of unknown length would
    stall every vmapped env, so `tries` candidates are drawn at once. Returns the
    chosen sample and whether any candidate was valid (the last one is used if none).
    """
    candidates = jax.vmap(sample)(jax.random.split(key, tries))
    ok = jax.vmap(valid)(candidates)
    index = jnp.where(jnp.any(ok), jnp.argmax(ok), tries - 1)
    return jax.tree.map(lambda c: c[index], candidates), jnp.any(ok)
