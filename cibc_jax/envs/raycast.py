"""Ray-primitive intersections (the renderer's geometry): each takes origins o (..., 3), unit-ish
directions d (..., 3) and a geom's sizes in its local frame, and returns (t, n): the nearest
positive hit distance (or `_BIG`) and the local outward normal."""
from __future__ import annotations

import jax
import jax.numpy as jnp

_PLANE, _HFIELD, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = range(8)   # mujoco's mjtGeom
_BIG = 1e10  # "no hit" distance; finite so that min/argmin stay NaN-free
_EPS = 1e-9


def _safe(x: jnp.ndarray) -> jnp.ndarray:
    return jnp.where(jnp.abs(x) < _EPS, jnp.where(x < 0, -_EPS, _EPS), x)


def _nearest_root(a, b, c):
    """Smallest positive root of a t^2 + 2 b t + c = 0, or _BIG."""
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    a = _safe(a)
    t0 = (-b - sq) / a
    t1 = (-b + sq) / a
    t = jnp.where(t0 > _EPS, t0, jnp.where(t1 > _EPS, t1, _BIG))
    return jnp.where(disc >= 0, t, _BIG)


def intersect_plane(o, d, size):
    """Plane z=0, finite where size[0:2] > 0 (MuJoCo renders planes as rectangles), front side only."""
    t = -o[..., 2] / _safe(d[..., 2])
    p = o + t[..., None] * d
    hx = jnp.where(size[..., 0] > 0, size[..., 0], _BIG)
    hy = jnp.where(size[..., 1] > 0, size[..., 1], _BIG)
    inside = (jnp.abs(p[..., 0]) <= hx) & (jnp.abs(p[..., 1]) <= hy)
    hit = (t > _EPS) & (o[..., 2] > 0) & inside
    n = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), o.shape)
    return jnp.where(hit, t, _BIG), n


def intersect_sphere(o, d, size):
    r = size[..., 0]
    a = jnp.sum(d * d, -1)
    b = jnp.sum(o * d, -1)
    c = jnp.sum(o * o, -1) - r * r
    t = _nearest_root(a, b, c)
    n = (o + t[..., None] * d) / jnp.maximum(r, _EPS)[..., None]
    return t, n


def intersect_ellipsoid(o, d, size):
    s = jnp.maximum(size, _EPS)
    t, _ = intersect_sphere(o / s, d / s, jnp.ones_like(size))
    p = o + t[..., None] * d
    n = p / (s * s)
    return t, n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), _EPS)


def _intersect_tube(o, d, r, h):
    """Open cylinder x^2 + y^2 = r^2, |z| <= h."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_s = _safe(a)
    t0 = (-b - sq) / a_s
    t1 = (-b + sq) / a_s
    z0 = o[..., 2] + t0 * d[..., 2]
    z1 = o[..., 2] + t1 * d[..., 2]
    ok0 = (t0 > _EPS) & (jnp.abs(z0) <= h)
    ok1 = (t1 > _EPS) & (jnp.abs(z1) <= h)
    t = jnp.where(ok0, t0, jnp.where(ok1, t1, _BIG))
    t = jnp.where((disc >= 0) & (a > _EPS), t, _BIG)
    p = o + t[..., None] * d
    n = jnp.stack([p[..., 0], p[..., 1], jnp.zeros_like(t)], -1) / jnp.maximum(r, _EPS)[..., None]
    return t, n


def intersect_capsule(o, d, size):
    r, h = size[..., 0], size[..., 1]
    t_tube, n_tube = _intersect_tube(o, d, r, h)
    best_t, best_n = t_tube, n_tube
    for sign in (1.0, -1.0):
        centre = jnp.stack([jnp.zeros_like(h), jnp.zeros_like(h), sign * h], -1)
        t_s, n_s = intersect_sphere(o - centre, d, size)
        closer = t_s < best_t
        best_t = jnp.where(closer, t_s, best_t)
        best_n = jnp.where(closer[..., None], n_s, best_n)
    return best_t, best_n


def intersect_cylinder(o, d, size):
    r, h = size[..., 0], size[..., 1]
    best_t, best_n = _intersect_tube(o, d, r, h)
    for sign in (1.0, -1.0):
        t_c = (sign * h - o[..., 2]) / _safe(d[..., 2])
        p = o + t_c[..., None] * d
        ok = (t_c > _EPS) & (p[..., 0] ** 2 + p[..., 1] ** 2 <= r * r)
        t_c = jnp.where(ok, t_c, _BIG)
        closer = t_c < best_t
        n_c = jnp.broadcast_to(jnp.array([0.0, 0.0, sign]), o.shape)
        best_t = jnp.where(closer, t_c, best_t)
        best_n = jnp.where(closer[..., None], n_c, best_n)
    return best_t, best_n


def intersect_box(o, d, size):
    """Slab method; the normal is the axis through which the ray entered."""
    inv = 1.0 / _safe(d)
    t1 = (-size - o) * inv
    t2 = (size - o) * inv
    t_near_axes = jnp.minimum(t1, t2)
    t_near = jnp.max(t_near_axes, -1)
    t_far = jnp.min(jnp.maximum(t1, t2), -1)
    hit = (t_near <= t_far) & (t_far > _EPS)
    t = jnp.where(t_near > _EPS, t_near, t_far)
    axis = jnp.argmax(t_near_axes, -1)
    n = jax.nn.one_hot(axis, 3) * -jnp.sign(d)
    return jnp.where(hit, t, _BIG), n


_INTERSECT = {
    _PLANE: intersect_plane,
    _SPHERE: intersect_sphere,
    _CAPSULE: intersect_capsule,
    _ELLIPSOID: intersect_ellipsoid,
    _CYLINDER: intersect_cylinder,
    _BOX: intersect_box,
}
