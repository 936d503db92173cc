"""Rigid registration of the object's points between frames: ICP, shape-static, under jit/vmap.

Iterative closest point (Besl & McKay, "A method for registration of 3-D shapes", PAMI 1992;
Chen & Medioni, "Object modelling by registration of multiple range images", 1992): alternate
correspondences and a rigid update until the update is below tolerance.

- Correspondences: brute-force nearest neighbours among the target's (padded) points, or
  projective association (the target pixel the moved source point projects to; Rusinkiewicz &
  Levoy, "Efficient variants of the ICP algorithm", 3DIM 2001). Pairs farther apart than
  `max_dist_m` are rejected.
- Point-to-point update: the closed-form weighted Kabsch / Umeyama solution (Kabsch 1976;
  Arun, Huang & Blostein, PAMI 1987; Umeyama, PAMI 1991) from the SVD of the cross-covariance,
  with the reflection fix D = diag(1, 1, sign det(V U^T)).
- Point-to-plane update: one Gauss-Newton step of sum (n . (R s + t - d))^2 linearised at small
  rotations (Low, "Linear least-squares optimization for point-to-plane ICP surface
  registration", TR04-004, UNC 2004), plus `point_weight` times the point-to-point cost so that
  directions no visible plane constrains stay determined, solved as a 6 x 6 system about the
  source centroid; the rotation is applied exactly (Rodrigues), so R stays orthonormal.
- Convergence: a `lax.while_loop` stops when an update moves the source centroid by less than
  `tol_m` and turns by less than `tol_rad`, or after `max_iters`; the result carries the
  iteration count and a status (never a silent truncation).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from contactjax._types import Array
from contactjax.config import PerceptionConfig
from contactjax.perception.pointcloud import Cloud
from contactjax.render.camera import Camera, project

STATUS_CONVERGED = 0
STATUS_MAX_ITERS = 1  # the iteration budget ran out before the update fell below tolerance
STATUS_TOO_FEW = 2  # fewer than min_points valid points or inlier correspondences
STATUS_NONFINITE = 3  # a non-finite update (degenerate geometry)
STATUS_NAMES = {STATUS_CONVERGED: "converged", STATUS_MAX_ITERS: "max_iters",
                STATUS_TOO_FEW: "too_few_points", STATUS_NONFINITE: "nonfinite"}


class PointSet(NamedTuple):
    """N padded points of one frame (leading batch axes allowed).

    Fields:
      points: [..., N, 3] world points; normals: [..., N, 3] unit normals (0 if none).
      normal_ok: [..., N] bool; valid: [..., N] bool (False for padding).
      pixel: [..., N] int32 flat pixel index the point came from (0 for padding).
      count: [...] int32 points in the mask (may exceed N: then N evenly spread ones are kept).
    """

    points: Array
    normals: Array
    normal_ok: Array
    valid: Array
    pixel: Array
    count: Array


class IcpResult(NamedTuple):
    """One registration source -> target: p_target = rot @ p_source + trans.

    Fields:
      rot: [3, 3]; trans: [3]; iterations: [] int32; status: [] int32 (STATUS_*);
      rmse_m: [] the inlier RMS distance of the last correspondences; inliers: [] int32.
    """

    rot: Array
    trans: Array
    iterations: Array
    status: Array
    rmse_m: Array
    inliers: Array


def select_points(mask: Array, cloud: Cloud, n: int) -> PointSet:
    """The points of `mask` as an N-point `PointSet` (one frame; vmap it over frames).

    With more than `n` pixels in the mask, `n` evenly spread ones (by raster rank) are kept.

    Args:
      mask: [H, W] bool; cloud: the frame's `Cloud`; n: the static point budget.
    """
    flat = mask.reshape(-1)
    count = jnp.sum(flat, dtype=jnp.int32)
    rank = jnp.cumsum(flat, dtype=jnp.int32) - 1
    c = jnp.maximum(count, 1)
    spread = ((rank + 1) * n) // c > (rank * n) // c
    sel = flat & ((count <= n) | spread)
    pix = jnp.nonzero(sel, size=n, fill_value=0)[0].astype(jnp.int32)
    valid = jnp.arange(n) < jnp.minimum(count, n)
    take = lambda a: a.reshape(-1, *a.shape[2:])[pix]  # noqa: E731
    pts = jnp.where(valid[:, None], take(cloud.points), 0.0)
    nrm = jnp.where(valid[:, None], take(cloud.normals), 0.0)
    return PointSet(points=pts, normals=nrm, normal_ok=valid & take(cloud.normal_ok),
                    valid=valid, pixel=jnp.where(valid, pix, 0), count=count)


def kabsch(src: Array, dst: Array, weight: Array) -> tuple[Array, Array]:
    """The rigid (R, t) minimising sum w_i |R s_i + t - d_i|^2, reflections excluded.

    Args:
      src, dst: [N, 3] corresponding points; weight: [N] >= 0 (not all zero).

    Returns:
      rot: [3, 3] with det +1; trans: [3].
    """
    w = weight / jnp.maximum(jnp.sum(weight), 1e-30)
    mu_s = w @ src
    mu_d = w @ dst
    cov = (src - mu_s).T @ ((dst - mu_d) * w[:, None])  # sum w s d^T
    u, _, vt = jnp.linalg.svd(cov)
    d = jnp.where(jnp.linalg.det(vt.T @ u.T) < 0, -1.0, 1.0)
    fix = jnp.diag(jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d]))
    rot = vt.T @ fix @ u.T
    return rot, mu_d - rot @ mu_s


def rodrigues(omega: Array) -> Array:
    """The rotation exp([omega]x) of a rotation vector [3] (exact; safe at 0)."""
    theta2 = jnp.sum(omega * omega)
    theta = jnp.sqrt(jnp.maximum(theta2, 1e-30))
    small = theta2 < 1e-12
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / jnp.maximum(theta2, 1e-30))
    k = jnp.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]],
                   [-omega[1], omega[0], 0.0]])
    return jnp.eye(3) + a * k + b * (k @ k)


def rotation_angle(rot: Array) -> Array:
    """The angle (rad) of rotation matrices [..., 3, 3]."""
    c = (jnp.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0
    return jnp.arccos(jnp.clip(c, -1.0, 1.0))


def point_to_plane_step(src: Array, dst: Array, normals: Array, w_plane: Array,
                        w_point: Array) -> tuple[Array, Array]:
    """One linearised least-squares update (R, t) of point-to-plane (+ point-to-point) ICP.

    Minimises sum w_plane (n . (s + omega x s + tau - d))^2 + w_point |s + omega x s + tau - d|^2
    about the source centroid c (for conditioning), then returns R = exp(omega),
    t = c + tau - R c.

    Args:
      src, dst: [N, 3] corresponding points; normals: [N, 3] target normals.
      w_plane, w_point: [N] weights of the plane and point rows.

    Returns:
      rot: [3, 3]; trans: [3].
    """
    wsum = jnp.maximum(jnp.sum(w_plane + w_point), 1e-30)
    c = ((w_plane + w_point) @ src) / wsum
    s = src - c
    r = s - (dst - c)
    # plane rows: J = [s x n, n], residual n . r
    jp = jnp.concatenate([jnp.cross(s, normals), normals], axis=-1)  # [N, 6]
    rp = jnp.sum(normals * r, axis=-1)
    a = (jp * w_plane[:, None]).T @ jp
    b = (jp * w_plane[:, None]).T @ rp
    # point rows: J = [-[s]x, I] (omega x s = -[s]x omega), residual r
    sx = jnp.stack([jnp.stack([jnp.zeros_like(s[:, 0]), -s[:, 2], s[:, 1]], -1),
                    jnp.stack([s[:, 2], jnp.zeros_like(s[:, 0]), -s[:, 0]], -1),
                    jnp.stack([-s[:, 1], s[:, 0], jnp.zeros_like(s[:, 0])], -1)], axis=1)
    jq = jnp.concatenate([-sx, jnp.broadcast_to(jnp.eye(3), sx.shape)], axis=-1)  # [N, 3, 6]
    a = a + jnp.einsum("n,nki,nkj->ij", w_point, jq, jq)
    b = b + jnp.einsum("n,nki,nk->i", w_point, jq, r)
    # A tiny ridge keeps an unobservable direction (e.g. the spin of a sphere) at zero update.
    scale = jnp.trace(a) / 6.0
    x = jnp.linalg.solve(a + (1e-9 * scale + 1e-30) * jnp.eye(6), -b)
    rot = rodrigues(x[:3])
    return rot, c + x[3:] - rot @ c


def nearest_neighbours(query: Array, target: Array, target_valid: Array) -> tuple[Array, Array]:
    """Brute-force nearest target point of each query point.

    Args:
      query: [N, 3]; target: [M, 3]; target_valid: [M] bool.

    Returns:
      index: [N] int32 into target; dist2: [N] squared distance (inf if no valid target).
    """
    d2 = (jnp.sum(query ** 2, -1)[:, None] - 2.0 * query @ target.T
          + jnp.sum(target ** 2, -1)[None, :])
    d2 = jnp.where(target_valid[None, :], d2, jnp.inf)
    idx = jnp.argmin(d2, axis=1).astype(jnp.int32)
    # the expanded form loses digits: the distance of the chosen pair is recomputed exactly
    exact = jnp.sum((query - target[idx]) ** 2, -1)
    return idx, jnp.where(target_valid[idx], exact, jnp.inf)


def projective_pairs(cam: Camera, query: Array, cloud: Cloud, mask: Array
                     ) -> tuple[Array, Array, Array, Array]:
    """The target pixel each query point projects to (projective association).

    Args:
      cam: the camera; query: [N, 3] world points; cloud: the target frame's `Cloud`;
      mask: [H, W] bool target pixels that may be matched.

    Returns:
      points: [N, 3], normals: [N, 3], normal_ok: [N] bool of the matched target pixels;
      dist2: [N] squared distance (inf where the projection misses a masked pixel).
    """
    uv, z = project(cam, query)
    col = jnp.floor(uv[:, 0]).astype(jnp.int32)
    row = jnp.floor(uv[:, 1]).astype(jnp.int32)
    inside = (z > 0) & (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
    flat = jnp.where(inside, row * cam.width + col, 0)
    ok = inside & mask.reshape(-1)[flat]
    pts = cloud.points.reshape(-1, 3)[flat]
    nrm = cloud.normals.reshape(-1, 3)[flat]
    nok = cloud.normal_ok.reshape(-1)[flat] & ok
    d2 = jnp.where(ok, jnp.sum((query - pts) ** 2, -1), jnp.inf)
    return pts, nrm, nok, d2


class _State(NamedTuple):
    rot: Array
    trans: Array
    k: Array
    status: Array
    rmse: Array
    inliers: Array


def _pairs(cfg: PerceptionConfig, cam: Camera, q: Array, target: PointSet, cloud: Cloud,
           mask: Array) -> tuple[Array, Array, Array, Array]:
    if cfg.association == "nearest":
        idx, d2 = nearest_neighbours(q, target.points, target.valid)
        return target.points[idx], target.normals[idx], target.normal_ok[idx], d2
    return projective_pairs(cam, q, cloud, mask)


def icp(cfg: PerceptionConfig, cam: Camera, source: PointSet, target: PointSet,
        target_cloud: Cloud, target_mask: Array, init_rot: Array, init_trans: Array
        ) -> IcpResult:
    """Registers the source points onto the target frame (one pair; vmap over pairs).

    Args:
      cfg: icp_method, association, max_iters, tol_m, tol_rad, max_dist_m, min_points,
        point_weight.
      cam: the camera (projective association).
      source: the source frame's `PointSet`; target: the target frame's (nearest neighbours).
      target_cloud, target_mask: the target frame's `Cloud` and [H, W] object mask (projective
        association).
      init_rot: [3, 3], init_trans: [3] the initial guess (e.g. the previous frame's motion).

    Returns:
      The `IcpResult`; status STATUS_TOO_FEW (with the initial guess) when either frame has
      fewer than `min_points` points.
    """
    src = source.points
    enough = (jnp.sum(source.valid) >= cfg.min_points) & (jnp.sum(target.valid) >= cfg.min_points)
    max_d2 = cfg.max_dist_m ** 2

    def body(s: _State) -> _State:
        q = src @ s.rot.T + s.trans
        dst, nrm, nok, d2 = _pairs(cfg, cam, q, target, target_cloud, target_mask)
        inl = source.valid & (d2 <= max_d2)
        n_in = jnp.sum(inl, dtype=jnp.int32)
        w = inl.astype(q.dtype)
        if cfg.icp_method == "point_to_point":
            dr, dt = kabsch(q, jnp.where(inl[:, None], dst, q), w)
        else:
            dr, dt = point_to_plane_step(q, jnp.where(inl[:, None], dst, q), nrm,
                                         w * nok, w * cfg.point_weight)
        c = (w @ q) / jnp.maximum(jnp.sum(w), 1.0)
        moved = jnp.linalg.norm(dr @ c + dt - c)
        turned = rotation_angle(dr)
        finite = jnp.all(jnp.isfinite(dr)) & jnp.all(jnp.isfinite(dt))
        few = n_in < cfg.min_points
        ok = finite & ~few
        rot = jnp.where(ok, dr @ s.rot, s.rot)
        trans = jnp.where(ok, dr @ s.trans + dt, s.trans)
        done = (moved < cfg.tol_m) & (turned < cfg.tol_rad)
        k = s.k + 1
        status = jnp.where(~finite, STATUS_NONFINITE, jnp.where(
            few, STATUS_TOO_FEW, jnp.where(done, STATUS_CONVERGED, STATUS_MAX_ITERS)))
        rmse = jnp.sqrt(jnp.sum(jnp.where(inl, d2, 0.0)) / jnp.maximum(n_in, 1))
        return _State(rot, trans, k, status.astype(jnp.int32), rmse, n_in)

    def cond(s: _State) -> Array:
        return (s.status == STATUS_MAX_ITERS) & (s.k < cfg.max_iters)

    init = _State(init_rot.astype(src.dtype), init_trans.astype(src.dtype), jnp.int32(0),
                  jnp.where(enough, STATUS_MAX_ITERS, STATUS_TOO_FEW).astype(jnp.int32),
                  jnp.asarray(jnp.inf, src.dtype), jnp.int32(0))
    s = jax.lax.while_loop(cond, body, init)
    return IcpResult(rot=s.rot, trans=s.trans, iterations=s.k, status=s.status, rmse_m=s.rmse,
                     inliers=s.inliers)


__all__ = ["IcpResult", "PointSet", "STATUS_CONVERGED", "STATUS_MAX_ITERS", "STATUS_NAMES",
           "STATUS_NONFINITE", "STATUS_TOO_FEW", "icp", "kabsch", "nearest_neighbours",
           "point_to_plane_step", "projective_pairs", "rodrigues", "rotation_angle",
           "select_points"]
