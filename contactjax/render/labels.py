"""Labelled frames: RGB-D, manipulator/object masks, analytic optical flow, contact indicator.

For a pixel that sees surface point p on body b, the point moves with
    v_p = lin_vel[b] + ang_vel[b] x (p - xpos[b])        (world frame, m/s)
and its image moves with  flow = J(p) v_p  (pixels per second), J = d(uv)/d(p) the projection
Jacobian (`camera.projection_jacobian`). This is the motion field of the rigid scene (Horn,
"Robot Vision", 1986, ch. 12), exact for the instantaneous velocity. I_m^s / I_e^s are the pixels
of MANIPULATOR / OBJECT geoms; I_m^f / I_e^f are the flow restricted to those masks (zero
elsewhere), as in the proposal's equations 11-14.

Public entry points:
  `render_frame(scene, state)`            one frame -> `Frames` with [H, W, ...] fields
  `render_trajectories(scene, traj)`      [N, T] frames, chunked (RenderConfig.chunk)
  `image_channels(frames, channels)`      the model's input image [..., H, W, C] float32
  `object_visibility(frames)`             fraction of frames where an object is visible (warns)
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from contactjax._types import Array
from contactjax.config import RenderConfig
from contactjax.render.camera import Camera, camera_from_model, projection_jacobian
from contactjax.render.meshes import MeshTable, build_mesh_table
from contactjax.render.raster import rasterize, shade
from contactjax.sim.scene import GeomInfo, Role


@dataclasses.dataclass(frozen=True, eq=False)
class RenderScene:
    """Everything static needed to render a scene: the mesh table, the camera, the config.

    Build it with `make_render_scene`. A registered pytree (table and camera leaves; cfg static)
    so it can be passed into jitted code.
    """

    table: MeshTable
    camera: Camera
    cfg: RenderConfig


jax.tree_util.register_dataclass(RenderScene, data_fields=["table", "camera"],
                                 meta_fields=["cfg"])


def make_render_scene(model: Any, info: GeomInfo, camera: str | int, cfg: RenderConfig
                      ) -> RenderScene:
    """Mesh table + camera for a compiled MJCF model.

    Args:
      model: the MjModel (e.g. `sim.scene.build_scene(...).model`).
      info: its `GeomInfo` (roles and colours).
      camera: the MJCF camera name or id (fixed in the world).
      cfg: the render config (image size, tessellation).

    Raises:
      ValueError: if `info` does not describe `model` or the camera does not exist.
    """
    if info.n_geoms != model.ngeom:
        raise ValueError(f"info: describes {info.n_geoms} geoms, model has {model.ngeom}")
    cam = camera_from_model(model, camera, cfg.width, cfg.height)
    return RenderScene(table=build_mesh_table(info, cfg), camera=cam, cfg=cfg)


class FrameState(NamedTuple):
    """Simulator state that one frame depends on (world frame; G geoms, B bodies).

    Fields:
      geom_xpos: [G, 3]; geom_xmat: [G, 3, 3]; geom_size: [G, 3].
      xpos: [B, 3] body-frame origins; lin_vel: [B, 3] world velocity of each body-frame origin;
      ang_vel: [B, 3] world angular velocity of each body.
    """

    geom_xpos: Array
    geom_xmat: Array
    geom_size: Array
    xpos: Array
    lin_vel: Array
    ang_vel: Array


def frame_state_from_mjdata(model: Any, data: Any) -> FrameState:
    """The `FrameState` of a C MuJoCo `MjData` (after `mj_forward`), float32.

    Body velocities are `mj_objectVelocity(..., mjOBJ_XBODY, b, flg_local=0)`: the linear
    velocity of the body-frame origin xpos[b] (mjOBJ_BODY would give the centre of mass's) and
    the angular velocity, both in world axes.

    Args:
      model: the MjModel; data: its MjData with current positions and velocities.
    """
    vel = np.zeros((model.nbody, 6))
    for b in range(model.nbody):
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, b, vel[b], 0)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return FrameState(geom_xpos=f32(data.geom_xpos),
                      geom_xmat=f32(data.geom_xmat.reshape(-1, 3, 3)),
                      geom_size=f32(model.geom_size), xpos=f32(data.xpos),
                      lin_vel=f32(vel[:, 3:]), ang_vel=f32(vel[:, :3]))


class Frames(NamedTuple):
    """Labelled frames; leading axes `...` are () for one frame, (N, T) for trajectories.

    Fields:
      rgb: [..., H, W, 3] uint8, Lambert-shaded colour.
      depth_m: [..., H, W] float32 z-depth in metres, 0 where no surface.
      geom: [..., H, W] int32 geom id seen at each pixel, -1 for background.
      mask_m: [..., H, W] bool, manipulator mask I_m^s.
      mask_e: [..., H, W] bool, object mask I_e^s.
      flow_m_px_per_s: [..., H, W, 2] float32 (du, dv) pixels per second inside mask_m, else 0.
      flow_e_px_per_s: [..., H, W, 2] float32 the same inside mask_e.
      contact: [...] bool contact indicator c (carried from the simulator; False if absent).
    """

    rgb: Array
    depth_m: Array
    geom: Array
    mask_m: Array
    mask_e: Array
    flow_m_px_per_s: Array
    flow_e_px_per_s: Array
    contact: Array

    def flow_px_per_frame(self, frame_dt: float) -> tuple[Array, Array]:
        """(flow_m, flow_e) in pixels per frame interval `frame_dt` seconds."""
        return self.flow_m_px_per_s * frame_dt, self.flow_e_px_per_s * frame_dt


def point_velocity(p_world: Array, body: Array, xpos: Array, lin_vel: Array,
                   ang_vel: Array) -> Array:
    """Rigid-body velocity of points: lin_vel[b] + ang_vel[b] x (p - xpos[b]).

    Args:
      p_world: [..., 3] points; body: [...] int body ids; xpos, lin_vel, ang_vel: [B, 3].

    Returns:
      [..., 3] world velocities (m/s).
    """
    return lin_vel[body] + jnp.cross(ang_vel[body], p_world - xpos[body])


def _frame(scene: RenderScene, state: FrameState, contact: Array) -> Frames:
    table, cam, cfg = scene.table, scene.camera, scene.cfg
    fr = rasterize(table, cam, cfg, state.geom_size, state.geom_xpos, state.geom_xmat)
    hit = fr.geom >= 0
    g = jnp.maximum(fr.geom, 0)
    role = jnp.where(hit, table.geom_role[g], -1)
    mask_m = role == Role.MANIPULATOR
    mask_e = role == Role.OBJECT
    vel = point_velocity(fr.p_world, table.geom_body[g], state.xpos, state.lin_vel,
                         state.ang_vel)
    jac = projection_jacobian(cam, fr.p_world)
    flow = jnp.einsum("hwij,hwj->hwi", jac, vel)
    flow = jnp.where(hit[..., None], flow, 0.0)
    return Frames(
        rgb=shade(table, cfg, fr), depth_m=fr.depth_m, geom=fr.geom, mask_m=mask_m,
        mask_e=mask_e, flow_m_px_per_s=jnp.where(mask_m[..., None], flow, 0.0),
        flow_e_px_per_s=jnp.where(mask_e[..., None], flow, 0.0),
        contact=jnp.asarray(contact, bool))


def _check_state(scene: RenderScene, state: FrameState, lead: tuple[int, ...]) -> None:
    g = scene.table.n_geoms
    xpos_shape = tuple(np.shape(state.xpos))
    nb = xpos_shape[len(lead)] if len(xpos_shape) == len(lead) + 2 else -1
    want = {"geom_xpos": (g, 3), "geom_xmat": (g, 3, 3), "geom_size": (g, 3),
            "xpos": (nb, 3), "lin_vel": (nb, 3), "ang_vel": (nb, 3)}
    for name, tail in want.items():
        shape = tuple(np.shape(getattr(state, name)))
        if shape != lead + tail:
            expect = "[" + ", ".join(str(d) if d >= 0 else "n_bodies" for d in lead + tail) + "]"
            raise ValueError(f"{name}: expected shape {expect}, got {shape}")
    if nb <= scene.table.max_body:
        raise ValueError(f"xpos: has {nb} bodies, the scene's geoms use body ids up to "
                         f"{scene.table.max_body}")


def render_frame(scene: RenderScene, state: FrameState, contact: Any = False) -> Frames:
    """Renders and labels one frame (jit-able; validates shapes when called with arrays).

    Args:
      scene: from `make_render_scene`.
      state: one frame's `FrameState` (no leading axes).
      contact: [] bool contact indicator to carry along.

    Returns:
      `Frames` with [H, W, ...] fields.

    Raises:
      ValueError: on a shape that does not match the scene.
    """
    _check_state(scene, state, ())  # shapes are static: this works on tracers too
    return _frame(scene, state, contact)


@jax.jit
def _render_flat(scene: RenderScene, states: FrameState, contact: Array) -> Frames:
    return jax.lax.map(lambda x: _frame(scene, *x), (states, contact),
                       batch_size=scene.cfg.chunk)


def render_states(scene: RenderScene, states: FrameState, contact: Array | None = None
                  ) -> Frames:
    """Renders a flat batch of frames, `RenderConfig.chunk` frames per vectorized step.

    Args:
      scene: from `make_render_scene`.
      states: `FrameState` with a leading [M] axis on every field.
      contact: [M] bool or None.

    Returns:
      `Frames` with leading [M].

    Raises:
      ValueError: on shapes that do not match the scene.
    """
    m = int(np.shape(states.geom_xpos)[0])
    _check_state(scene, states, (m,))
    if contact is None:
        contact = jnp.zeros((m,), bool)
    if np.shape(contact) != (m,):
        raise ValueError(f"contact: expected shape ({m},), got {np.shape(contact)}")
    return _render_flat(scene, states, jnp.asarray(contact, bool))


def render_trajectories(scene: RenderScene, traj: Any) -> Frames:
    """Renders a batch of trajectories into labelled frames.

    Args:
      scene: from `make_render_scene`.
      traj: an object with fields (e.g. `sim.rollout.Trajectories`)
        geom_xpos [N, T, G, 3], geom_xmat [N, T, G, 3, 3], geom_size [N, G, 3] (per trajectory),
        xpos [N, T, B, 3], lin_vel [N, T, B, 3], ang_vel [N, T, B, 3], contact [N, T] bool
        (optional: False if the object has no `contact`).

    Returns:
      `Frames` with leading [N, T]: rgb [N, T, H, W, 3] uint8, depth_m [N, T, H, W], masks
      [N, T, H, W] bool, flows [N, T, H, W, 2] px/s, contact [N, T].

    Raises:
      ValueError: on missing fields or inconsistent shapes.
    """
    for name in ("geom_xpos", "geom_xmat", "geom_size", "xpos", "lin_vel", "ang_vel"):
        if not hasattr(traj, name):
            raise ValueError(f"traj: has no field {name!r}")
    shape = np.shape(traj.geom_xpos)
    if len(shape) != 4:
        raise ValueError(f"traj.geom_xpos: expected shape [N, T, G, 3], got {shape}")
    n, t = shape[:2]
    size = jnp.asarray(traj.geom_size)
    if size.shape != (n, shape[2], 3):
        raise ValueError(f"traj.geom_size: expected shape {(n, shape[2], 3)}, got {size.shape}")
    size = jnp.broadcast_to(size[:, None], (n, t, *size.shape[1:]))
    states = FrameState(traj.geom_xpos, traj.geom_xmat, size, traj.xpos, traj.lin_vel,
                        traj.ang_vel)
    _check_state(scene, states, (n, t))
    contact = getattr(traj, "contact", None)
    contact = jnp.zeros((n, t), bool) if contact is None else jnp.asarray(contact, bool)
    if contact.shape != (n, t):
        raise ValueError(f"traj.contact: expected shape {(n, t)}, got {contact.shape}")
    flat = jax.tree.map(lambda a: jnp.reshape(a, (n * t, *np.shape(a)[2:])), states)
    out = _render_flat(scene, flat, contact.reshape(n * t))
    return jax.tree.map(lambda a: a.reshape(n, t, *a.shape[1:]), out)


def image_channels(frames: Frames, channels: tuple[str, ...]) -> Array:
    """The model's input image from the requested channels (RenderConfig.channels order).

    Args:
      frames: `Frames` with any leading axes.
      channels: names from ("rgb", "depth"): rgb -> 3 channels in [0, 1], depth -> metres.

    Returns:
      [..., H, W, C] float32.

    Raises:
      ValueError: on an unknown channel name.
    """
    parts = []
    for ch in channels:
        if ch == "rgb":
            parts.append(frames.rgb.astype(jnp.float32) / 255.0)
        elif ch == "depth":
            parts.append(frames.depth_m[..., None])
        else:
            raise ValueError(f"channels: unknown channel {ch!r}; expected names from "
                             "('rgb', 'depth')")
    return jnp.concatenate(parts, axis=-1)


def object_visibility(frames: Frames, min_pixels: int = 1, warn_below: float = 1.0) -> float:
    """Fraction of frames in which an object (mask_e) covers at least `min_pixels` pixels.

    Warns (UserWarning) when the fraction is below `warn_below` (default: any frame without a
    visible object), naming the fraction, so that a camera that misses the object is noticed.

    Args:
      frames: `Frames` with any leading axes.
      min_pixels: pixels an object needs to count as visible, >= 1.
      warn_below: warn if the visible fraction is below this, in [0, 1].

    Returns:
      The visible fraction in [0, 1].

    Raises:
      ValueError: on a bad `min_pixels` or `warn_below`.
    """
    if not isinstance(min_pixels, int) or min_pixels < 1:
        raise ValueError(f"min_pixels={min_pixels!r} is invalid; expected an int >= 1")
    if not 0.0 <= warn_below <= 1.0:
        raise ValueError(f"warn_below={warn_below!r} is invalid; expected a value in [0, 1]")
    counts = np.asarray(jnp.sum(frames.mask_e, axis=(-2, -1)))
    frac = float(np.mean(counts >= min_pixels)) if counts.size else 0.0
    if frac < warn_below:
        warnings.warn(f"the object is visible (>= {min_pixels} px) in only {frac:.1%} of "
                      f"{counts.size} frames; check the camera pose and field of view",
                      UserWarning, stacklevel=2)
    return frac


__all__ = ["FrameState", "Frames", "RenderScene", "frame_state_from_mjdata", "image_channels",
           "make_render_scene", "object_visibility", "point_velocity", "render_frame",
           "render_states", "render_trajectories"]

