"""A z-buffer rasterizer in pure JAX: nearest triangle, z-depth, barycentrics and geom per pixel.

Method: homogeneous (2D-homogeneous / ray) rasterization (Olano & Greer, "Triangle scan
conversion using 2D homogeneous coordinates", Graphics Hardware 1997). With camera-space vertices
v0, v1, v2 (columns of M) and the ray direction d(u, v) = K^-1 (u, v, 1) of a pixel (d_z = 1),
write d = alpha v0 + beta v1 + gamma v2, i.e. (alpha, beta, gamma) = M^-1 K^-1 (u, v, 1): three
functions that are *linear in the pixel coordinates*. The ray meets the triangle's plane at
d / S with S = alpha + beta + gamma, inside the triangle and in front of the camera iff
alpha, beta, gamma >= 0; its z-depth is 1 / S and (alpha, beta, gamma) / S are the
perspective-correct barycentrics. Triangles that cross the camera plane or lie partly outside the
image need no clipping: the sign test does it, and the near/far planes are the range
1 / zfar <= S <= 1 / znear. The nearest triangle maximizes S.

Why this layout: the scenes have ~100-300 triangles (the default pusher scene: 90 real faces,
padded to 128), so testing every pixel against every face is ~15 flops per (pixel, face) pair
with no data-dependent control flow: an elementwise producer fused into one argmax reduction
over the face axis (the minor, contiguous axis), which vectorizes on CPU and maps to one
row-reduction kernel on a GPU. A per-triangle bounding-box scatter would cut the pairs of the
small faces, but it needs windows of a static size (the table's two faces span the frame, so
two code paths), a scatter-max of a packed depth+id key (atomics, serial on CPU) and a second
pass for the attributes; at ~128 faces the fused test is estimated to meet the GPU goal. On the
CPU the fused argmax was faster than reading the winning key back out of the block (which makes
XLA materialize it) and than a packed (depth bits | face id) max (benchmarks/RESULTS.md,
"rasterizer reductions"); benchmarks/bench_render.py measures labelled frames/s.
`RenderConfig.tri_block` bounds the live [pixels, faces] block (a lax.scan over face blocks)
for scenes with many faces.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from contactjax._types import Array
from contactjax.config import RenderConfig
from contactjax.render.camera import Camera, pixel_centres
from contactjax.render.meshes import MeshTable, world_vertices

# |det M| below this fraction of |v0||v1||v2| is an edge-on (or degenerate) triangle: invisible.
_DEGENERATE = 1e-9


class Fragments(NamedTuple):
    """What each pixel sees; one frame, P = H * W pixels in row-major order unless reshaped.

    Fields:
      face: [H, W] int32 index into the mesh table's faces, -1 where nothing is hit.
      geom: [H, W] int32 geom id, -1 where nothing is hit.
      depth_m: [H, W] float32 z-depth in metres (camera z, like MuJoCo's depth), 0 where no hit.
      bary: [H, W, 3] float32 perspective-correct barycentrics of the hit point in its face.
      p_world: [H, W, 3] float32 world coordinates of the hit point (0 where no hit).
      normal: [H, W, 3] float32 world unit normal of the hit face, facing the camera.
      p_local: [H, W, 3] float32 the hit point in its geom's frame.
    """

    face: Array
    geom: Array
    depth_m: Array
    bary: Array
    p_world: Array
    normal: Array
    p_local: Array


def triangle_forms(cam: Camera, tri_cam: Array, face_mask: Array) -> Array:
    """The linear forms (alpha, beta, gamma)(u, v) of each triangle.

    Args:
      cam: the camera (intrinsics).
      tri_cam: [F, 3, 3] camera-space triangles (vertex, xyz).
      face_mask: [F] bool, False for padding (such faces are never hit).

    Returns:
      [F, 3, 3] float32: row k holds (a, b, c) with barycentric_k * S = a u + b v + c;
      invalid or edge-on faces get (0, 0, -1) so that they never pass the inside test.
    """
    v0, v1, v2 = tri_cam[:, 0], tri_cam[:, 1], tri_cam[:, 2]
    c0 = jnp.cross(v1, v2)
    c1 = jnp.cross(v2, v0)
    c2 = jnp.cross(v0, v1)
    det = jnp.sum(v0 * c0, axis=-1)
    scale = (jnp.linalg.norm(v0, axis=-1) * jnp.linalg.norm(v1, axis=-1)
             * jnp.linalg.norm(v2, axis=-1))
    ok = face_mask & (jnp.abs(det) > _DEGENERATE * scale)
    safe_det = jnp.where(ok, det, 1.0)
    minv = jnp.stack([c0, c1, c2], axis=1) / safe_det[:, None, None]  # rows of M^-1
    # Fold K^-1: d = ((u - cx) / fx, (v - cy) / fy, 1).
    a = minv[..., 0] / cam.fx
    b = minv[..., 1] / cam.fy
    c = minv[..., 2] - a * cam.cx - b * cam.cy
    forms = jnp.stack([a, b, c], axis=-1)
    never = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], forms.dtype), forms.shape)
    return jnp.where(ok[:, None, None], forms, never)


def _keys(forms: Array, u: Array, v: Array, s_lo: float, s_hi: float) -> Array:
    """S where the pixel ray (u, v) hits the face inside [znear, zfar], else 0; broadcasts."""
    al = forms[..., 0, 0] * u + forms[..., 0, 1] * v + forms[..., 0, 2]
    be = forms[..., 1, 0] * u + forms[..., 1, 1] * v + forms[..., 1, 2]
    ga = forms[..., 2, 0] * u + forms[..., 2, 1] * v + forms[..., 2, 2]
    s = al + be + ga
    inside = (al >= 0) & (be >= 0) & (ga >= 0) & (s >= s_lo) & (s <= s_hi)
    return jnp.where(inside, s, 0.0)


def _best_in_block(forms: Array, u: Array, v: Array, s_lo: float, s_hi: float
                   ) -> tuple[Array, Array]:
    """(max S, argmax) over the faces of `forms` [Fb, 3, 3] for pixels u, v [P]."""
    # Only the argmax leaves the fused [P, Fb] reduction; reading the key at the argmax back
    # out of the [P, Fb] block would make XLA materialize it, so S is recomputed for the winner.
    idx = jnp.argmax(_keys(forms[None], u[:, None], v[:, None], s_lo, s_hi), axis=1)
    best = _keys(forms[idx], u, v, s_lo, s_hi)
    return best, idx.astype(jnp.int32)


def nearest_faces(forms: Array, u: Array, v: Array, znear: float, zfar: float,
                  tri_block: int) -> Array:
    """Index of the nearest face hit by each pixel ray, -1 for none.

    Args:
      forms: [F, 3, 3] from `triangle_forms`.
      u, v: [P] pixel coordinates.
      znear, zfar: the depth range in metres (0 < znear < zfar).
      tri_block: faces per reduction block (static).

    Returns:
      [P] int32 face indices.
    """
    s_lo, s_hi = 1.0 / zfar, 1.0 / znear
    n_faces = forms.shape[0]
    if n_faces <= tri_block:
        best, idx = _best_in_block(forms, u, v, s_lo, s_hi)
    else:
        n_blocks = -(-n_faces // tri_block)
        pad = n_blocks * tri_block - n_faces
        never = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], forms.dtype), (pad, 3, 3))
        blocks = jnp.concatenate([forms, never]).reshape(n_blocks, tri_block, 3, 3)

        def step(carry, xs):
            best, idx = carry
            k, fb = xs
            b, i = _best_in_block(fb, u, v, s_lo, s_hi)
            better = b > best
            return (jnp.where(better, b, best), jnp.where(better, i + k * tri_block, idx)), None

        init = (jnp.zeros(u.shape, forms.dtype), jnp.zeros(u.shape, jnp.int32))
        (best, idx), _ = jax.lax.scan(step, init, (jnp.arange(n_blocks), blocks))
    return jnp.where(best > 0, idx, -1)


def rasterize(table: MeshTable, cam: Camera, cfg: RenderConfig, geom_size: Array,
              geom_xpos: Array, geom_xmat: Array) -> Fragments:
    """Rasterizes one frame of a scene.

    Args:
      table: the scene's mesh table.
      cam: the camera (its width/height set the image size).
      cfg: render config (znear, zfar, tri_block).
      geom_size: [G, 3] geom sizes; geom_xpos: [G, 3]; geom_xmat: [G, 3, 3] (MuJoCo's).

    Returns:
      The `Fragments` of the frame ([H, W, ...]).
    """
    world, local = world_vertices(table, geom_size, geom_xpos, geom_xmat)
    tri_w = world[table.faces]  # [F, 3, 3]
    tri_c = tri_w @ cam.rot.T + cam.trans
    forms = triangle_forms(cam, tri_c, table.face_mask)
    uv = pixel_centres(cam.width, cam.height).reshape(-1, 2)
    u, v = uv[:, 0], uv[:, 1]
    face = nearest_faces(forms, u, v, cfg.znear, cfg.zfar, cfg.tri_block)
    hit = face >= 0
    f = jnp.maximum(face, 0)
    fm = forms[f]  # [P, 3, 3]
    w = fm[..., 0] * u[:, None] + fm[..., 1] * v[:, None] + fm[..., 2]  # [P, 3]
    s = jnp.sum(w, axis=-1)
    s_safe = jnp.where(hit, s, 1.0)
    depth = jnp.where(hit, 1.0 / s_safe, 0.0)
    bary = jnp.where(hit[:, None], w / s_safe[:, None], 0.0)
    d = jnp.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, jnp.ones_like(u)], axis=-1)
    p_cam = d * depth[:, None]
    p_world = jnp.where(hit[:, None], (p_cam - cam.trans) @ cam.rot, 0.0)
    tri_hit = tri_w[f]
    n = jnp.cross(tri_hit[:, 1] - tri_hit[:, 0], tri_hit[:, 2] - tri_hit[:, 0])
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-20)
    to_cam = cam.position - p_world
    n = jnp.where(jnp.sum(n * to_cam, axis=-1, keepdims=True) < 0, -n, n)
    p_local = jnp.einsum("pk,pkj->pj", bary, local[table.faces[f]])
    geom = jnp.where(hit, table.face_geom[f], -1)
    hw = (cam.height, cam.width)
    return Fragments(face=face.reshape(hw), geom=geom.reshape(hw), depth_m=depth.reshape(hw),
                     bary=bary.reshape(*hw, 3), p_world=p_world.reshape(*hw, 3),
                     normal=jnp.where(hit[:, None], n, 0.0).reshape(*hw, 3),
                     p_local=p_local.reshape(*hw, 3))


def shade(table: MeshTable, cfg: RenderConfig, frags: Fragments) -> Array:
    """Lambert-shaded colour of each pixel, with a checkerboard on the table.

    colour = rgb_geom * checker * (ambient + (1 - ambient) * max(0, n . l)), l = the unit
    RenderConfig.light_dir (towards the light); checker = 1 or 0.6 by the parity of
    floor(x / s) + floor(y / s) of the hit point in the plane's frame (s = table_checker).
    Background pixels are black.

    Args:
      table: the mesh table; cfg: the render config; frags: the frame's fragments.

    Returns:
      [H, W, 3] uint8.
    """
    hit = frags.geom >= 0
    g = jnp.maximum(frags.geom, 0)
    base = table.geom_rgb[g]
    cell = jnp.floor(frags.p_local[..., :2] / cfg.table_checker).astype(jnp.int32)
    odd = (cell[..., 0] + cell[..., 1]) % 2 == 1
    check = jnp.where(table.geom_checker[g] & odd, 0.6, 1.0)
    light = jnp.asarray(cfg.light_dir, jnp.float32)
    light = light / jnp.linalg.norm(light)
    lambert = jnp.maximum(jnp.sum(frags.normal * light, axis=-1), 0.0)
    intensity = cfg.ambient + (1.0 - cfg.ambient) * lambert
    rgb = base * (check * intensity)[..., None]
    rgb = jnp.where(hit[..., None], rgb, 0.0)
    return jnp.clip(jnp.round(rgb * 255.0), 0, 255).astype(jnp.uint8)


__all__ = ["Fragments", "nearest_faces", "rasterize", "shade", "triangle_forms"]
