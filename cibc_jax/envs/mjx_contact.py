"""The plane-capsule contact frame as MuJoCo's C engine makes it, in place of MJX's.

With a pyramidal friction cone (every DMC task but finger's) the friction pyramid's edges lie
along the contact frame's tangents, so two engines that put the tangent elsewhere compute
different friction forces for the same contact. MuJoCo's `mjc_PlaneCapsule` sets the tangent to
the capsule's axis and `mju_makeFrame` projects it onto the plane: the tangent is the axis's
projection whenever the axis is not exactly along the normal. MJX 3.17's `plane_capsule` keeps
the projection only while its length is at least 0.5 and otherwise falls back to a fixed axis
(y, or z): for a capsule within 30 degrees of the normal (a leg standing on the floor) its
pyramid is turned against MuJoCo's. On quadruped_run's first touch-downs after a reset that moved
qpos by up to 4.4e-4 in one control step, in float32 and float64 alike and at any solver budget,
while MuJoCo's own result does not move between 6 and 100 solver iterations
(experiments/quadruped_parity.py; docs/DESIGN.md, "MJX adjustments").

`use_mujoco_capsule_frames()` puts this collider in MJX's table for (plane, capsule); the contact
points and distances are MJX's own (`_plane_sphere` at both ends of the segment), only the frame
differs. `cibc_jax.envs` calls it on import.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_PARALLEL = 1e-9  # the axis along the normal (a measure-zero case): the fallback tangent


def plane_capsule_frame(normal: jax.Array, axis: jax.Array) -> jax.Array:
    """(3, 3) contact frame rows: the plane's normal, the capsule axis projected onto the plane,
    and their cross product (MuJoCo's `mju_makeFrame` of the normal and the axis)."""
    projected = axis - normal * jnp.dot(normal, axis)
    length = jnp.linalg.norm(projected)
    # mju_makeFrame's fallback for an undefined tangent: y where the normal allows, otherwise z.
    fallback = jnp.where(jnp.abs(normal[1]) < 0.5, jnp.array([0.0, 1.0, 0.0]), jnp.array([0.0, 0.0, 1.0]))
    fallback = fallback - normal * jnp.dot(normal, fallback)
    fallback = fallback / jnp.linalg.norm(fallback)
    tangent = jnp.where(length > _PARALLEL, projected / jnp.maximum(length, _PARALLEL), fallback)
    return jnp.stack([normal, tangent, jnp.cross(normal, tangent)])


def _plane_capsule(plane, capsule):
    """Two contacts of a capsule's end spheres with a plane, in MuJoCo's frame."""
    from mujoco.mjx._src.collision_primitive import _plane_sphere

    normal, axis = plane.mat[:, 2], capsule.mat[:, 2]
    frame = plane_capsule_frame(normal, axis)[None]
    half = axis * capsule.size[1]
    contacts = []
    for end in (half, -half):
        dist, pos = _plane_sphere(normal, plane.pos, capsule.pos + end, capsule.size[0])
        contacts.append((dist[None], pos[None], frame))
    return jax.tree.map(lambda *parts: jnp.concatenate(parts), *contacts)


def use_mujoco_capsule_frames() -> None:
    """Make MJX's (plane, capsule) collider this module's (idempotent)."""
    from mujoco.mjx._src import collision_driver
    from mujoco.mjx._src.collision_primitive import collider
    from mujoco.mjx._src.types import GeomType

    key = (GeomType.PLANE, GeomType.CAPSULE)
    if getattr(collision_driver._COLLISION_FUNC.get(key), "mujoco_frames", False):
        return
    collide = collider(ncon=2)(_plane_capsule)
    collide.mujoco_frames = True
    collision_driver._COLLISION_FUNC[key] = collide
