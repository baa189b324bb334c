"""dm_control's `randomize_limited_and_rotational_joints`, in JAX."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


def randomize_limited_and_rotational_joints(model: mujoco.MjModel, qpos: jax.Array,
                                            key: jax.Array) -> jax.Array:
    """Random joint positions, by dm_control's rules.

    Limited hinges and slides: uniform in their range. Unlimited hinges: uniform in
    [-pi, pi]. Unlimited ball joints: a uniform random unit quaternion; free joints:
    the same for their rotation (their position is kept). Unlimited slides are kept.
    Limited ball joints (unused by the DMC tasks here) raise NotImplementedError.
    """
    hinge, slide, ball, free = (int(t) for t in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE,
                                                  mujoco.mjtJoint.mjJNT_BALL, mujoco.mjtJoint.mjJNT_FREE))
    keys = jax.random.split(key, max(model.njnt, 1))
    for j in range(model.njnt):
        jtype = int(model.jnt_type[j])
        adr = int(model.jnt_qposadr[j])
        limited = bool(model.jnt_limited[j])
        lo, hi = (float(v) for v in model.jnt_range[j])
        if jtype in (hinge, slide) and limited:
            qpos = qpos.at[adr].set(jax.random.uniform(keys[j], (), minval=lo, maxval=hi))
        elif jtype == hinge:
            qpos = qpos.at[adr].set(jax.random.uniform(keys[j], (), minval=-np.pi, maxval=np.pi))
        elif jtype == ball:
            if limited:
                raise NotImplementedError("limited ball joints are not randomised yet")
            q = jax.random.normal(keys[j], (4,))
            qpos = qpos.at[adr:adr + 4].set(q / jnp.linalg.norm(q))
        elif jtype == free:
            # dm_control draws uniform [0, 1) components for free joints (not a uniform rotation).
            q = jax.random.uniform(keys[j], (4,))
            qpos = qpos.at[adr + 3:adr + 7].set(q / jnp.linalg.norm(q))
    return qpos
