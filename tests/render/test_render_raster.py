"""The JAX rasterizer against an independent float64 numpy ray caster on random triangles."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.config import RenderConfig
from contactjax.render.camera import camera_from_pose
from contactjax.render.meshes import MeshTable
from contactjax.render.raster import rasterize

W, H = 40, 30
CFG = RenderConfig(width=W, height=H, znear=0.05)
# Camera at the origin looking along world +x (MuJoCo frame: x right = -y world, y up = z).
CAM_XMAT = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], dtype=np.float64)  # columns = axes
FOVY = 60.0
N_TRI = 48


def _table(tri: np.ndarray, geom: np.ndarray) -> MeshTable:
    """A mesh table whose vertices are fixed world points (offset only) of geom ids."""
    n = len(tri)
    g = int(geom.max()) + 1
    return MeshTable(
        basis=jnp.zeros((3 * n, 3, 3)), offset=jnp.asarray(tri.reshape(-1, 3), jnp.float32),
        vert_geom=jnp.asarray(np.repeat(geom, 3), jnp.int32),
        faces=jnp.arange(3 * n, dtype=jnp.int32).reshape(n, 3),
        face_geom=jnp.asarray(geom, jnp.int32), face_mask=jnp.ones(n, bool),
        geom_rgb=jnp.ones((g, 3)), geom_checker=jnp.zeros(g, bool),
        geom_role=jnp.zeros(g, jnp.int32), geom_body=jnp.zeros(g, jnp.int32), n_faces_real=n)


def _reference(tri: np.ndarray, cam_pos: np.ndarray, znear: float):
    """Float64 Moller-Trumbore ray casting through every pixel centre: (face [H,W], z [H,W])."""
    fy = (H / 2) / np.tan(np.radians(FOVY) / 2)
    rot = np.diag([1.0, -1.0, -1.0]) @ CAM_XMAT.T  # world -> OpenCV camera
    face = np.full((H, W), -1)
    zbest = np.full((H, W), np.inf)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = b - a, c - a
    s = cam_pos - a
    qv = np.cross(s, e1)
    for i in range(H):
        for j in range(W):
            d_cam = np.array([(j + 0.5 - W / 2) / fy, (i + 0.5 - H / 2) / fy, 1.0])
            d = rot.T @ d_cam  # world direction with camera-z component 1
            pv = np.cross(d, e2)
            det = np.sum(e1 * pv, axis=1)
            ok = np.abs(det) > 1e-14
            det = np.where(ok, det, 1.0)
            uu = np.sum(s * pv, axis=1) / det
            vv = (qv @ d) / det
            t = np.sum(e2 * qv, axis=1) / det  # = z-depth since d has unit camera-z
            hit = ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (t >= znear)
            if hit.any():
                k = np.flatnonzero(hit)[np.argmin(t[hit])]
                zbest[i, j], face[i, j] = t[k], k
    return face, np.where(face >= 0, zbest, 0.0)


def _random_triangles(rng) -> np.ndarray:
    """Triangles in front of, around and behind the camera, many crossing the image border."""
    centre = np.stack([rng.uniform(-0.5, 3.0, N_TRI), rng.uniform(-1.5, 1.5, N_TRI),
                       rng.uniform(-1.0, 1.0, N_TRI)], axis=1)
    return centre[:, None, :] + rng.normal(0, 0.6, (N_TRI, 3, 3))


@pytest.fixture(scope="module")
def jit_raster():
    return jax.jit(rasterize, static_argnums=(2,))


@pytest.mark.parametrize("seed", [0, 1])
def test_random_triangles_match_float64_reference(jit_raster, seed):
    rng = np.random.default_rng(seed)
    tri = _random_triangles(rng)
    cam_pos = np.zeros(3)
    behind = (tri[..., 0] < 0).any(axis=1) & (tri[..., 0] > 0).any(axis=1)
    assert behind.sum() >= 5  # several triangles straddle the camera plane
    cam = camera_from_pose(cam_pos, CAM_XMAT, FOVY, W, H)
    geom = np.arange(N_TRI)
    fr = jit_raster(_table(tri, geom), cam, CFG, jnp.zeros((N_TRI, 3)), jnp.zeros((N_TRI, 3)),
                    jnp.broadcast_to(jnp.eye(3), (N_TRI, 3, 3)))
    face_ref, z_ref = _reference(tri, cam_pos, CFG.znear)
    face = np.asarray(fr.face)
    agree = face == face_ref
    # Disagreements are allowed only on float32-vs-float64 ties: pixel centres within a hair of
    # an edge or of another face at the same depth.
    assert agree.mean() >= 0.995, agree.mean()
    both = agree & (face >= 0)
    assert both.sum() > 0.3 * H * W
    np.testing.assert_allclose(np.asarray(fr.depth_m)[both], z_ref[both], rtol=1e-4, atol=1e-5)
    assert np.all(np.asarray(fr.depth_m)[face < 0] == 0)
    # Perspective-correct barycentrics reproduce the hit point.
    p = np.einsum("hwk,hwkj->hwj", np.asarray(fr.bary), tri[np.maximum(face, 0)])
    np.testing.assert_allclose(p[both], np.asarray(fr.p_world)[both], atol=2e-4)


def test_triangle_partly_behind_camera(jit_raster):
    """A large floor triangle reaching behind the camera: its visible part matches the rays."""
    tri = np.array([[[-2.0, -3.0, -0.5], [6.0, 0.0, -0.5], [-2.0, 3.0, -0.5]]])
    cam = camera_from_pose(np.zeros(3), CAM_XMAT, FOVY, W, H)
    fr = jit_raster(_table(tri, np.zeros(1, int)), cam, CFG, jnp.zeros((1, 3)),
                    jnp.zeros((1, 3)), jnp.eye(3)[None])
    face_ref, z_ref = _reference(tri, np.zeros(3), CFG.znear)
    assert (face_ref == 0).sum() > 0.3 * H * W and (face_ref < 0).sum() > 0.2 * H * W
    assert (np.asarray(fr.face) == face_ref).mean() >= 0.995
    hit = face_ref == 0
    # Analytic z-depth on a horizontal plane 0.5 below the camera: row i sees z = 0.5 fy / dv.
    fy = (H / 2) / np.tan(np.radians(FOVY) / 2)
    rows = np.arange(H)[:, None] + 0.5 - H / 2
    z_plane = np.broadcast_to(np.where(rows > 0, 0.5 * fy / np.maximum(rows, 1e-9), 0), (H, W))
    sel = hit & (np.asarray(fr.face) == 0)
    np.testing.assert_allclose(np.asarray(fr.depth_m)[sel], z_plane[sel], rtol=1e-4)
    np.testing.assert_allclose(z_ref[sel], z_plane[sel], rtol=1e-9)


def test_triangle_fully_behind_camera_is_invisible(jit_raster):
    tri = np.array([[[-1.0, -1.0, -0.3], [-1.0, 1.0, -0.3], [-1.5, 0.0, 0.6]]])
    cam = camera_from_pose(np.zeros(3), CAM_XMAT, FOVY, W, H)
    fr = jit_raster(_table(tri, np.zeros(1, int)), cam, CFG, jnp.zeros((1, 3)),
                    jnp.zeros((1, 3)), jnp.eye(3)[None])
    assert np.all(np.asarray(fr.face) == -1)


def test_triangle_partly_outside_image(jit_raster):
    """A triangle cut by the image border covers exactly the in-image pixels the rays hit."""
    tri = np.array([[[1.0, 2.0, -0.2], [1.0, -0.1, -0.3], [1.0, 0.2, 3.0]]])
    cam = camera_from_pose(np.zeros(3), CAM_XMAT, FOVY, W, H)
    fr = jit_raster(_table(tri, np.zeros(1, int)), cam, CFG, jnp.zeros((1, 3)),
                    jnp.zeros((1, 3)), jnp.eye(3)[None])
    face_ref, z_ref = _reference(tri, np.zeros(3), CFG.znear)
    assert 0.05 * H * W < (face_ref == 0).sum() < 0.9 * H * W
    # it touches the left and top borders
    assert face_ref[:, 0].max() == 0 and face_ref[0].max() == 0
    assert (np.asarray(fr.face) == face_ref).mean() >= 0.995
    sel = (face_ref == 0) & (np.asarray(fr.face) == 0)
    np.testing.assert_allclose(np.asarray(fr.depth_m)[sel], 1.0, rtol=1e-5)


def test_triangle_blocks_give_the_same_result():
    """The blocked reduction (tri_block < faces) equals the single-block one."""
    rng = np.random.default_rng(5)
    tri = _random_triangles(rng)
    cam = camera_from_pose(np.zeros(3), CAM_XMAT, FOVY, W, H)
    args = (_table(tri, np.arange(N_TRI)), cam)
    rest = (jnp.zeros((N_TRI, 3)), jnp.zeros((N_TRI, 3)), jnp.broadcast_to(jnp.eye(3),
                                                                          (N_TRI, 3, 3)))
    face_ref, _ = _reference(tri, np.zeros(3), CFG.znear)
    blocked = jax.jit(rasterize, static_argnums=(2,))(
        *args, RenderConfig(width=W, height=H, znear=0.05, tri_block=7), *rest)
    assert (np.asarray(blocked.face) == face_ref).mean() >= 0.995
