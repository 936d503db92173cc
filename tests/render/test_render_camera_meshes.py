"""Camera projections (float64 references, finite differences) and the size-linear mesh table."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh

from contactjax.config import RenderConfig
from contactjax.render.camera import (
    backproject,
    camera_from_model,
    camera_from_pose,
    project,
    projection_jacobian,
)
from contactjax.render.meshes import build_mesh_table, trimesh_of_geom
from contactjax.sim.scene import Role, describe_geoms

CFG = RenderConfig(width=64, height=48)


def _geom(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def test_camera_matches_mujoco_conventions(scene_model):
    """Extrinsics against MuJoCo's camera frame; intrinsics against the fovy formula."""
    model, data, _ = scene_model
    cam = camera_from_model(model, "cam", 64, 48, data)
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "cam")
    np.testing.assert_allclose(np.asarray(cam.position), data.cam_xpos[i], atol=1e-6)
    xmat = data.cam_xmat[i].reshape(3, 3)
    # A point straight ahead (MuJoCo camera -z) lands on the principal point, at its distance.
    p = data.cam_xpos[i] - 0.7 * xmat[:, 2] + 0.1 * xmat[:, 0] + 0.05 * xmat[:, 1]
    uv, z = project(cam, jnp.asarray(p, jnp.float32))
    f = 24 / np.tan(np.radians(model.cam_fovy[i]) / 2)
    # MuJoCo camera +x is image right, +y is image up (row index decreases).
    np.testing.assert_allclose(np.asarray(uv), [32 + f * 0.1 / 0.7, 24 - f * 0.05 / 0.7],
                               rtol=1e-5)
    np.testing.assert_allclose(float(z), 0.7, rtol=1e-6)
    with pytest.raises(ValueError, match="camera='missing' is not a camera"):
        camera_from_model(model, "missing", 64, 48)
    with pytest.raises(ValueError, match="fovy_deg=180"):
        camera_from_pose(np.zeros(3), np.eye(3), 180, 64, 48)
    with pytest.raises(ValueError, match="cam_xmat: expected shape"):
        camera_from_pose(np.zeros(3), np.eye(2), 45, 64, 48)
    with pytest.raises(ValueError, match="width=0"):
        camera_from_pose(np.zeros(3), np.eye(3), 45, 0, 48)


def test_backproject_inverts_project_and_jacobian_matches_finite_differences(scene_model):
    model, data, _ = scene_model
    cam = camera_from_model(model, "cam", 64, 48, data)
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.2, 0.2, (50, 3))
    uv, z = project(cam, jnp.asarray(p, jnp.float32))
    np.testing.assert_allclose(np.asarray(backproject(cam, uv, z)), p, atol=2e-6)
    jac = np.asarray(projection_jacobian(cam, jnp.asarray(p, jnp.float32)))
    # Central differences of a float64 numpy projection.
    rot, t, f = (np.asarray(cam.rot, np.float64), np.asarray(cam.trans, np.float64),
                 float(cam.fx))

    def proj(q):
        pc = q @ rot.T + t
        return np.stack([f * pc[..., 0] / pc[..., 2], f * pc[..., 1] / pc[..., 2]], -1)

    h = 1e-6
    fd = np.stack([(proj(p + h * e) - proj(p - h * e)) / (2 * h) for e in np.eye(3)], -1)
    np.testing.assert_allclose(jac, fd, rtol=1e-4, atol=1e-3)
    # The camera is a pytree: project works under vmap over cameras.
    cams = jax.tree.map(lambda a: jnp.stack([a, a]), cam)
    uv2, _ = jax.vmap(project, in_axes=(0, None))(cams, jnp.asarray(p, jnp.float32))
    np.testing.assert_allclose(np.asarray(uv2[1]), np.asarray(uv), atol=1e-5)


def _seg_dist(p, a, b):
    """Distance of points p [n, 3] to segment ab."""
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1)


def test_meshes_are_linear_in_size_and_lie_on_mujoco_surfaces(scene_model):
    """At random sizes every vertex lies on the MuJoCo surface of that size."""
    model, _, info = scene_model
    table = build_mesh_table(info, CFG)
    rng = np.random.default_rng(1)
    size = np.asarray(model.geom_size) * rng.uniform(0.5, 2.0, (model.ngeom, 3))
    for g in range(model.ngeom):
        m = trimesh_of_geom(table, g, size)
        v = np.asarray(m.vertices, np.float64)
        t, s = int(model.geom_type[g]), size[g]
        if t == mujoco.mjtGeom.mjGEOM_BOX:
            np.testing.assert_allclose(np.abs(v / s).max(axis=1), 1.0, atol=1e-6)
            np.testing.assert_allclose(m.volume, 8 * np.prod(s), rtol=1e-5)
        elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
            np.testing.assert_allclose(np.linalg.norm(v, axis=1), s[0], rtol=1e-6)
        elif t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            np.testing.assert_allclose(np.linalg.norm(v / s, axis=1), 1.0, rtol=1e-6)
        elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            d = _seg_dist(v, np.array([0, 0, -s[1]]), np.array([0, 0, s[1]]))
            np.testing.assert_allclose(d, s[0], rtol=1e-5)
            assert np.isclose(v[:, 2].max(), s[1] + s[0], rtol=1e-6)
        elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
            r = np.linalg.norm(v[:, :2], axis=1)
            on_side = np.isclose(r, s[0], rtol=1e-5)
            on_cap = np.isclose(np.abs(v[:, 2]), s[1], rtol=1e-6)
            assert np.all(on_cap) and np.all(on_side | (r < 1e-6))
        elif t == mujoco.mjtGeom.mjGEOM_PLANE:
            np.testing.assert_allclose(np.abs(v[:, :2]), np.broadcast_to(s[:2], (4, 2)),
                                       rtol=1e-6)
            assert np.all(v[:, 2] == 0)
        elif t == mujoco.mjtGeom.mjGEOM_MESH:  # fixed: MuJoCo's own re-centred vertices
            mid = model.geom_dataid[g]
            va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
            np.testing.assert_allclose(v, model.mesh_vert[va:va + vn], atol=1e-7)
        if t != mujoco.mjtGeom.mjGEOM_PLANE:
            assert m.is_watertight, g
            assert m.volume > 0, g  # outward-oriented


def test_capsule_and_sphere_equal_trimesh_primitives(scene_model):
    """The linear decomposition reproduces trimesh's own primitives at the target size."""
    model, _, info = scene_model
    table = build_mesh_table(info, CFG)
    size = np.array(model.geom_size)
    g = _geom(model, "ocaps")
    size[g, :2] = [0.031, 0.077]
    ref = trimesh.creation.capsule(height=2 * 0.077, radius=0.031,
                                   count=[CFG.capsule_segments, CFG.capsule_segments // 2])
    np.testing.assert_allclose(trimesh_of_geom(table, g, size).vertices, ref.vertices,
                               atol=1e-6)
    g = _geom(model, "osphere")
    size[g, 0] = 0.047
    ref = trimesh.creation.icosphere(subdivisions=CFG.sphere_subdivisions, radius=0.047)
    np.testing.assert_allclose(trimesh_of_geom(table, g, size).vertices, ref.vertices,
                               atol=1e-6)


def test_mesh_table_padding_and_errors(scene_model):
    model, _, info = scene_model
    table = build_mesh_table(info, CFG, pad_to=128)
    assert table.n_faces % 128 == 0 and table.n_faces >= table.n_faces_real
    assert int(np.asarray(table.face_mask).sum()) == table.n_faces_real
    hidden = dataclasses.replace(info, role=np.where(np.arange(model.ngeom) == 0, Role.TABLE,
                                                     Role.HIDDEN).astype(np.int32))
    assert build_mesh_table(hidden, CFG, pad_to=1).n_faces == 2  # only the table's two faces
    with pytest.raises(ValueError, match="pad_to=0"):
        build_mesh_table(info, CFG, pad_to=0)
    with pytest.raises(ValueError, match="no geom to render"):
        build_mesh_table(dataclasses.replace(info, role=np.full(model.ngeom, Role.HIDDEN)), CFG)
    hf = mujoco.MjModel.from_xml_string(
        '<mujoco><asset><hfield name="h" nrow="2" ncol="2" size="1 1 1 0.1"/></asset>'
        '<worldbody><geom type="hfield" hfield="h"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="cannot be rendered"):
        build_mesh_table(describe_geoms(hf, np.zeros(1, np.int32)), CFG)


def test_infinite_plane_gets_a_finite_patch():
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="0 0 1"/></worldbody></mujoco>')
    table = build_mesh_table(describe_geoms(m, np.zeros(1, np.int32)), CFG)
    v = trimesh_of_geom(table, 0, np.asarray(m.geom_size)).vertices
    np.testing.assert_allclose(np.abs(v[:, :2]), CFG.table_half_extent)
