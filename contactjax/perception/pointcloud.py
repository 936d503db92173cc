"""Depth images to point clouds, normals on the pixel grid, and the workspace pre-scan.

A depth image from a fixed pinhole camera is a projective point cloud: pixel (i, j) with z-depth
z back-projects to p = R^T (z K^-1 (j + 0.5, i + 0.5, 1) - t) (render/camera.py's conventions;
z = 0 marks a pixel without a return). Neighbours on the image grid are then neighbours on the
surface unless the depth jumps between them, which makes normals, connected components and
projective association cheap and shape-static.

Normals: the cross products of the grid tangents in each of the four quadrants around a pixel
whose two neighbours are on its surface (Holzer et al., "Adaptive neighborhood selection for
real-time surface normal estimation from organized point cloud data", IROS 2012, use the same
grid structure), averaged; a pixel two of whose quadrant normals are more than
`max_angle_deg` apart sits on a crease and gets no normal (point-to-plane ICP would otherwise
pull along a bent plane). A pixel on a silhouette keeps the quadrants on its own side.

Pre-scan: the depth of the empty workspace, a per-pixel median of several frames (from the
simulator's scene with the manipulator and the objects removed, or frames a user recorded), so
that a noisy sensor's pre-scan is as quiet as the sensor allows.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax.numpy as jnp
import mujoco
import numpy as np

from contactjax._types import Array
from contactjax.render.camera import Camera, backproject, pixel_centres
from contactjax.render.labels import RenderScene
from contactjax.render.meshes import MeshTable
from contactjax.render.raster import rasterize
from contactjax.sim.scene import Role

# A pixel's forward and backward normals further apart than this are an edge or a crease.
MAX_NORMAL_ANGLE_DEG = 20.0


class Cloud(NamedTuple):
    """A projective point cloud of one frame (leading batch axes allowed).

    Fields:
      points: [..., H, W, 3] float32 world coordinates (0 where invalid).
      valid: [..., H, W] bool, the pixel has a depth return.
      normals: [..., H, W, 3] float32 unit normals facing the camera (0 where not normal_ok).
      normal_ok: [..., H, W] bool, a planar neighbourhood gave a normal.
    """

    points: Array
    valid: Array
    normals: Array
    normal_ok: Array


class Prescan(NamedTuple):
    """The empty workspace seen by the camera.

    Fields:
      depth_m: [H, W] float32 z-depth (0 where nothing was seen).
      points: [H, W, 3] float32 world points.
      valid: [H, W] bool.
    """

    depth_m: Array
    points: Array
    valid: Array


def check_depth(name: str, depth: Any, cam: Camera, lead: int | None = None) -> None:
    """Raises ValueError unless `depth` is [..., H, W] (exactly `lead` leading axes if given)."""
    shape = tuple(np.shape(depth))
    hw = (cam.height, cam.width)
    if len(shape) < 2 or shape[-2:] != hw or (lead is not None and len(shape) != lead + 2):
        want = ("[..., " if lead is None else "[" + "N, " * lead) + f"{hw[0]}, {hw[1]}]"
        raise ValueError(f"{name}: expected shape {want} (the camera's H, W), got {shape}")


def depth_to_points(cam: Camera, depth_m: Array) -> tuple[Array, Array]:
    """Back-projects a depth image.

    Args:
      cam: the camera (its width and height match the image).
      depth_m: [..., H, W] z-depth in metres, 0 (or negative, or non-finite) for no return.

    Returns:
      points: [..., H, W, 3] world points (0 where invalid); valid: [..., H, W] bool.
    """
    depth_m = jnp.asarray(depth_m, jnp.float32)
    valid = jnp.isfinite(depth_m) & (depth_m > 0)
    z = jnp.where(valid, depth_m, 0.0)
    uv = pixel_centres(cam.width, cam.height)
    pts = backproject(cam, jnp.broadcast_to(uv, (*z.shape, 2)), z)
    return jnp.where(valid[..., None], pts, 0.0), valid


def grid_neighbour(a: Array, di: int, dj: int, fill: Any) -> Array:
    """a[i + di, j + dj] at every pixel (i, j) of a [H, W] or [H, W, C] image, `fill` outside."""
    h, w = a.shape[:2]
    pad = [(max(-di, 0), max(di, 0)), (max(-dj, 0), max(dj, 0))] + [(0, 0)] * (a.ndim - 2)
    p = jnp.pad(a, pad, constant_values=fill)
    return p[max(di, 0):max(di, 0) + h, max(dj, 0):max(dj, 0) + w]


def _unit(v: Array) -> tuple[Array, Array]:
    n = jnp.linalg.norm(v, axis=-1, keepdims=True)
    ok = n[..., 0] > 1e-12
    return v / jnp.where(ok[..., None], n, 1.0), ok


def grid_normals(cam: Camera, points: Array, valid: Array, continuity_m: float,
                 max_angle_deg: float = MAX_NORMAL_ANGLE_DEG, min_quadrants: int = 1
                 ) -> tuple[Array, Array]:
    """Normals of a projective cloud from its grid neighbours (one frame).

    Args:
      cam: the camera (normals are turned to face it).
      points: [H, W, 3] world points; valid: [H, W] bool.
      continuity_m: neighbours whose points are farther apart than this are not on one surface.
      max_angle_deg: two quadrant normals further apart than this give no normal.
      min_quadrants: a normal needs this many quadrants with both neighbours on the surface
        (a single one cannot show a crease: at a box's corner it mixes the faces).

    Returns:
      normals: [H, W, 3] unit normals facing the camera (0 where not ok); ok: [H, W] bool.
    """

    def tangent(di, dj):
        q = grid_neighbour(points, di, dj, 0.0)
        qv = grid_neighbour(valid, di, dj, False)
        d = q - points
        near = jnp.linalg.norm(d, axis=-1) < continuity_m
        return d, valid & qv & near

    du_f, ok_uf = tangent(0, 1)
    dv_f, ok_vf = tangent(1, 0)
    du_b, ok_ub = tangent(0, -1)
    dv_b, ok_vb = tangent(-1, 0)
    # the four quadrants' normals (a flipped tangent flips the cross product's sign back)
    quads = [(jnp.cross(du_f, dv_f), ok_uf & ok_vf), (jnp.cross(du_b, dv_b), ok_ub & ok_vb),
             (-jnp.cross(du_f, dv_b), ok_uf & ok_vb), (-jnp.cross(du_b, dv_f), ok_ub & ok_vf)]
    units = [(*_unit(c), ok) for c, ok in quads]
    units = [(u, ok & k) for u, k, ok in units]
    total = sum(jnp.where(ok[..., None], u, 0.0) for u, ok in units)
    mean, ok_n = _unit(total)
    # every two quadrants with a normal must agree, else the pixel is on a crease or an edge
    cos_max = np.cos(np.radians(max_angle_deg))
    agree = jnp.ones(ok_n.shape, bool)
    for a in range(4):
        for b in range(a + 1, 4):
            (ua, oka), (ub, okb) = units[a], units[b]
            agree = agree & (~(oka & okb) | (jnp.sum(ua * ub, axis=-1) > cos_max))
    ok = ok_n & agree & (sum(ok.astype(jnp.int32) for _, ok in units) >= max(min_quadrants, 1))
    n = mean
    to_cam = cam.position - points
    n = jnp.where(jnp.sum(n * to_cam, axis=-1, keepdims=True) < 0, -n, n)
    return jnp.where(ok[..., None], n, 0.0), ok


def make_cloud(cam: Camera, depth_m: Array, continuity_m: float,
               max_angle_deg: float = MAX_NORMAL_ANGLE_DEG, min_quadrants: int = 1) -> Cloud:
    """The `Cloud` of one depth image [H, W] (jit/vmap-able; vmap it over frames); normals as
    `grid_normals`."""
    pts, valid = depth_to_points(cam, depth_m)
    n, ok = grid_normals(cam, pts, valid, continuity_m, max_angle_deg, min_quadrants)
    return Cloud(points=pts, valid=valid, normals=n, normal_ok=ok)


def prescan_from_depths(cam: Camera, depths_m: Array) -> Prescan:
    """The pre-scan from M depth frames of the empty workspace: a per-pixel median.

    A pixel without a return in at least half of the frames has no pre-scan point; elsewhere the
    median of its returns (the lower middle one for an even count) is its depth.

    Args:
      cam: the camera.
      depths_m: [M, H, W] z-depths in metres, 0 for no return.

    Returns:
      The `Prescan`.

    Raises:
      ValueError: if `depths_m` is not [M, H, W] with the camera's H, W.
    """
    check_depth("depths_m", depths_m, cam, lead=1)
    d = jnp.asarray(depths_m, jnp.float32)
    ret = jnp.isfinite(d) & (d > 0)
    m = d.shape[0]
    srt = jnp.sort(jnp.where(ret, d, jnp.inf), axis=0)
    count = jnp.sum(ret, axis=0)
    med = jnp.take_along_axis(srt, jnp.maximum((count - 1) // 2, 0)[None], axis=0)[0]
    depth = jnp.where(2 * count > m, med, 0.0)
    pts, valid = depth_to_points(cam, depth)
    return Prescan(depth_m=depth, points=pts, valid=valid)


def table_with_roles(table: MeshTable, roles: tuple[int, ...]) -> MeshTable:
    """The mesh table with only the faces of geoms whose role is in `roles` drawn."""
    keep = jnp.isin(table.geom_role[table.face_geom], jnp.asarray(roles, jnp.int32))
    return dataclasses.replace(table, face_mask=table.face_mask & keep)


def render_prescan_depth(rscene: RenderScene, model: mujoco.MjModel) -> Array:
    """The depth [H, W] of the simulator's scene with the manipulator and the objects removed.

    Only TABLE geoms are drawn, at the model's reference pose (they are fixed in the world).

    Args:
      rscene: the scene's `RenderScene`; model: its MjModel.
    """
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    table = table_with_roles(rscene.table, (int(Role.TABLE),))
    fr = rasterize(table, rscene.camera, rscene.cfg, jnp.asarray(model.geom_size, jnp.float32),
                   jnp.asarray(data.geom_xpos, jnp.float32),
                   jnp.asarray(data.geom_xmat.reshape(-1, 3, 3), jnp.float32))
    return fr.depth_m


__all__ = ["Cloud", "Prescan", "check_depth", "depth_to_points", "grid_neighbour",
           "grid_normals", "make_cloud", "prescan_from_depths", "render_prescan_depth",
           "table_with_roles"]
