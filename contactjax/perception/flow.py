"""The object's image flow from its ICP motions, in the analytic flow's units and convention.

ICP gives the rigid motion M_t: p -> R_t p + t_t of the object from frame t to frame t + 1. A
surface point p seen at frame t was at M_{t-1}^-1(p) one frame earlier and will be at M_t(p) one
frame later, so its velocity by central differences is
    v(p) = (M_t(p) - M_{t-1}^-1(p)) / (2 dt)          (second order in dt),
one-sided (M_t(p) - p) / dt or (p - M_{t-1}^-1(p)) / dt where only one motion is known, and
unknown (flow 0, flow_ok False) where neither is. The image flow is the motion field J(p) v(p)
(render/labels.py), times dt: pixels per frame interval, the unit of `Frames.flow_px_per_frame`
and of the shards' flow_e.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from contactjax._types import Array
from contactjax.render.camera import Camera, projection_jacobian


class Motion(NamedTuple):
    """Rigid motions p -> rot @ p + trans (leading axes allowed) and whether each is known.

    Fields: rot [..., 3, 3]; trans [..., 3]; ok [...] bool.
    """

    rot: Array
    trans: Array
    ok: Array


def identity_motion(shape: tuple[int, ...] = ()) -> Motion:
    """The identity motion with leading axes `shape` (ok = False)."""
    return Motion(rot=jnp.broadcast_to(jnp.eye(3), (*shape, 3, 3)),
                  trans=jnp.zeros((*shape, 3)), ok=jnp.zeros(shape, bool))


def invert(m: Motion) -> Motion:
    """The inverse motions: p -> rot^T (p - trans)."""
    rt = jnp.swapaxes(m.rot, -1, -2)
    return Motion(rot=rt, trans=-jnp.einsum("...ij,...j->...i", rt, m.trans), ok=m.ok)


def apply(m: Motion, p: Array) -> Array:
    """rot @ p + trans for points p [..., 3] (one motion, or motions broadcast against p)."""
    return jnp.einsum("...ij,...j->...i", m.rot, p) + m.trans


def point_velocity(p: Array, prev: Motion, nxt: Motion, dt: float) -> tuple[Array, Array]:
    """Velocities of points p seen at frame t from the motions t-1 -> t and t -> t+1.

    Args:
      p: [..., 3] world points at frame t.
      prev: the motion from frame t - 1 to t (one motion); nxt: from t to t + 1.
      dt: seconds per frame.

    Returns:
      v: [..., 3] m/s (0 where unknown); ok: [] bool, some motion was known.
    """
    before = apply(invert(prev), p)
    after = apply(nxt, p)
    central = (after - before) / (2.0 * dt)
    fwd = (after - p) / dt
    bwd = (p - before) / dt
    v = jnp.where(prev.ok & nxt.ok, central, jnp.where(nxt.ok, fwd, jnp.where(
        prev.ok, bwd, 0.0)))
    return v, prev.ok | nxt.ok


def object_flow(cam: Camera, points: Array, mask: Array, prev: Motion, nxt: Motion,
                dt: float) -> tuple[Array, Array]:
    """The object's flow at frame t in pixels per frame interval (one frame).

    Args:
      cam: the camera; points: [H, W, 3] the frame's world points; mask: [H, W] bool object
        pixels.
      prev, nxt: the object's motions t-1 -> t and t -> t+1 (one each).
      dt: seconds per frame.

    Returns:
      flow: [H, W, 2] (du, dv) per frame inside the mask, else 0; ok: [] bool (a motion known).
    """
    v, ok = point_velocity(points, prev, nxt, dt)
    flow = jnp.einsum("hwij,hwj->hwi", projection_jacobian(cam, points), v) * dt
    keep = mask & ok
    return jnp.where(keep[..., None], flow, 0.0), ok


__all__ = ["Motion", "apply", "identity_motion", "invert", "object_flow", "point_velocity"]
