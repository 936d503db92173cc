"""Compound objects in the renderer: one object in the masks, every part rasterised, against
MuJoCo's own segmentation and depth; flow against finite differences of projected part points."""

from __future__ import annotations

import copy
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh
from scipy import ndimage

from contactjax.config import CameraConfig, ObjectConfig, PartConfig, RenderConfig, SimConfig
from contactjax.render.camera import projection_jacobian
from contactjax.render.labels import (
    frame_state_from_mjdata,
    make_render_scene,
    point_velocity,
    render_frame,
)
from contactjax.render.meshes import world_vertices
from contactjax.render.raster import rasterize
from contactjax.sim import rollout as ro
from contactjax.sim.scene import Role, build_scene

W, H = 160, 120
CFG = RenderConfig(width=W, height=H, sphere_subdivisions=3, capsule_segments=32)
# object xy and yaw (deg) on the table, in the default camera's view
POSES = [((0.07, -0.05), 25.0), ((-0.08, 0.04), -60.0), ((0.03, 0.11), 110.0)]


def _mixed_parts(mesh_file: str) -> tuple[PartConfig, ...]:
    q = lambda axis, deg: (math.cos(math.radians(deg) / 2),
                           *(math.sin(math.radians(deg) / 2) * np.asarray(axis, float)))
    return (PartConfig("box", (0.8, 0.3, 0.4), pos=(0.0, 0.0, 0.0), quat=q((0, 0, 1), 20)),
            PartConfig("sphere", (0.4,), pos=(-0.9, 0.2, 0.0)),
            PartConfig("capsule", (0.2, 0.6), pos=(0.5, -0.6, 0.0), quat=q((1, 0, 0), 90)),
            PartConfig("mesh", pos=(0.7, 0.4, -0.1), mesh_file=mesh_file))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The pusher scene with a T, an L and a compound of every part kind (one a mesh), seen
    from a camera nearer than the default one (larger objects in the image)."""
    path = tmp_path_factory.mktemp("mesh") / "wedge.stl"
    wedge = trimesh.creation.box((0.6, 0.6, 0.6))
    wedge = trimesh.Trimesh(np.vstack([wedge.vertices[wedge.vertices[:, 2] < 0],
                                       [[0.3, 0.3, 0.3], [-0.3, 0.3, 0.3]]])).convex_hull
    wedge.export(path)
    cfg = SimConfig(camera=CameraConfig(pos=(0.2, -0.24, 0.3), target=(0.0, 0.02, 0.02)),
                    objects=(ObjectConfig(kind="compound", shape="T"),
                             ObjectConfig(kind="compound", shape="L", rgba=(0.2, 0.6, 0.9, 1)),
                             ObjectConfig(kind="compound", parts=_mixed_parts(str(path)),
                                          size_range=(0.045, 0.045), rgba=(0.9, 0.8, 0.2, 1))))
    return build_scene(cfg)


def _place(scene, model, data) -> None:
    """Objects on the table at POSES, the pusher off to the side; mj_forward."""
    data.qpos[:] = model.qpos0
    for i, ((x, y), yaw) in enumerate(POSES):
        a, b = scene.object_qpos_adr[i], scene.object_bodies[i]
        z = model.body_pos[b, 2] - 0.12 * i  # rest height (objects stack REF_DZ apart at qpos0)
        h = math.radians(yaw) / 2
        data.qpos[a:a + 7] = (x, y, z, math.cos(h), 0.0, 0.0, math.sin(h))
    px, py = scene.pusher_qpos_adr[:2]
    data.qpos[px], data.qpos[py] = -0.16, -0.1
    mujoco.mj_forward(model, data)


@pytest.fixture(scope="module")
def mujoco_render(mujoco_renderer):
    """MuJoCo's (geom ids, depth) at this module's image size (skips without a renderer)."""
    return lambda model, data, camera: mujoco_renderer(model, data, camera, H, W)


@pytest.fixture(scope="module")
def jit_frame():
    return jax.jit(render_frame)


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _both(scene, model, data, renderer, jit_frame):
    rscene = make_render_scene(model, scene.geoms, scene.camera_name, CFG)
    ours = jit_frame(rscene, frame_state_from_mjdata(model, data))
    ids, depth = renderer(model, data, scene.camera_name)
    return ours, ids, depth


def _check_against_mujoco(scene, ours, ids, depth, model):
    info = scene.geoms
    geom = np.asarray(ours.geom)
    obj_ref = np.where(ids >= 0, info.object_index[np.maximum(ids, 0)], -1)
    obj_ours = np.where(geom >= 0, info.object_index[np.maximum(geom, 0)], -1)
    for i in range(scene.n_objects):  # each compound is ONE object
        assert (obj_ref == i).sum() > 200
        assert _iou(obj_ref == i, obj_ours == i) >= 0.98, (i, _iou(obj_ref == i, obj_ours == i))
    role = np.where(ids >= 0, info.role[np.maximum(ids, 0)], -1)
    assert _iou(role == Role.OBJECT, np.asarray(ours.mask_e)) >= 0.98
    np.testing.assert_array_equal(np.asarray(ours.mask_e), obj_ours >= 0)
    seen = 0
    for body in scene.object_compound:  # every part rasterised where MuJoCo draws it
        for g in body.geoms:
            if (ids == g).sum() >= 30:
                seen += 1
                assert _iou(ids == g, geom == g) >= 0.95, (g, _iou(ids == g, geom == g))
    assert seen >= 6
    same = (ids == geom) & (ids >= 0)
    interior = np.zeros_like(same)
    for g in range(model.ngeom):
        interior |= ndimage.binary_erosion((ids == g) & (geom == g))
    err = np.abs(np.asarray(ours.depth_m) - depth)
    assert err[same & interior].max() <= 2e-3
    flat = np.isin(ids, np.flatnonzero(np.isin(model.geom_type, [
        mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_MESH])))
    assert (flat & same & interior).sum() > 300
    assert err[flat & same & interior].max() <= 1e-4


def test_compound_objects_match_mujoco_segmentation_and_depth(scene, mujoco_render,
                                                              jit_frame):
    model = copy.deepcopy(scene.model)
    model.vis.quality.offsamples = 0  # MuJoCo then samples pixel centres, as we do
    data = mujoco.MjData(model)
    _place(scene, model, data)
    ours, ids, depth = _both(scene, model, data, mujoco_render, jit_frame)
    _check_against_mujoco(scene, ours, ids, depth, model)


def test_rescaled_compound_matches_mujoco(scene, mujoco_render, jit_frame):
    """Per-trajectory sizes: the T and L at other scales (parts keep their layout), written
    into the C model as rollouts write them into MJX's."""
    model = copy.deepcopy(scene.model)
    model.vis.quality.offsamples = 0
    for i, s in ((0, 0.05), (1, 0.031)):
        ro._resize_compound(model, scene.object_compound[i], s, 0.5)
    data = mujoco.MjData(model)
    _place(scene, model, data)
    # resting at the new scale: the centre of mass at rest_z * s
    for i, s in ((0, 0.05), (1, 0.031)):
        a = scene.object_qpos_adr[i]
        data.qpos[a + 2] = s * scene.object_compound[i].rest_z
    mujoco.mj_forward(model, data)
    ours, ids, depth = _both(scene, model, data, mujoco_render, jit_frame)
    _check_against_mujoco(scene, ours, ids, depth, model)
    t = scene.object_compound[0]
    np.testing.assert_allclose(model.geom_size[t.geoms[0]], 0.05 * t.size[0])


def _moving(scene):
    """(model, data): the objects at POSES with random free-joint velocities; mj_forward."""
    model = scene.model
    data = mujoco.MjData(model)
    _place(scene, model, data)
    rng = np.random.default_rng(4)
    for i in range(scene.n_objects):
        dof = scene.object_dof_adr[i]
        data.qvel[dof:dof + 3] = rng.normal(0, 0.3, 3)
        data.qvel[dof + 3:dof + 6] = rng.normal(0, 3.0, 3)
    mujoco.mj_forward(model, data)
    return model, data


def _fd_projection(model, data, cam, geoms, p_local, h=1e-6):
    """d(uv)/dt [P, 2] of points fixed in their geoms' frames (`p_local` [P, 3] float64),
    central differences of their float64 projections as MuJoCo's kinematics moves the geoms
    (mj_integratePos of qpos along qvel, then mj_kinematics)."""
    rot_c, trans_c = np.asarray(cam.rot, np.float64), np.asarray(cam.trans, np.float64)
    f, cx, cy = float(cam.fx), float(cam.cx), float(cam.cy)

    def projected(sign):
        d = mujoco.MjData(model)
        d.qpos[:] = data.qpos
        mujoco.mj_integratePos(model, d.qpos, data.qvel, sign * h)
        mujoco.mj_kinematics(model, d)
        rot = d.geom_xmat.reshape(-1, 3, 3)[geoms]
        pc = (np.einsum("pij,pj->pi", rot, p_local) + d.geom_xpos[geoms]) @ rot_c.T + trans_c
        return np.stack([f * pc[:, 0] / pc[:, 2] + cx, f * pc[:, 1] / pc[:, 2] + cy], axis=1)

    return (projected(1) - projected(-1)) / (2 * h)


def test_compound_flow_matches_finite_differences_of_part_points(scene, jit_frame):
    """Every object moving (free-joint velocities): the flow at each object pixel equals the
    central difference of the projection of the part point seen there, carried with its part
    by MuJoCo's kinematics; the flow is zero off the objects' masks."""
    model, data = _moving(scene)
    rscene = make_render_scene(model, scene.geoms, scene.camera_name, CFG)
    state = frame_state_from_mjdata(model, data)
    fr = jit_frame(rscene, state)
    frags = jax.jit(rasterize, static_argnums=2)(rscene.table, rscene.camera, CFG,
                                                 state.geom_size, state.geom_xpos,
                                                 state.geom_xmat)
    geom = np.asarray(frags.geom)
    obj = np.asarray(fr.mask_e)
    g = geom[obj]
    assert np.all(scene.geoms.object_index[g] >= 0) and len(set(g.tolist())) >= 6
    # the seen point in its part's frame (float64 poses of the C engine)
    rot = data.geom_xmat.reshape(-1, 3, 3)[g]
    p_local = np.einsum("pji,pj->pi", rot, np.asarray(frags.p_world, np.float64)[obj]
                        - data.geom_xpos[g])
    fd = _fd_projection(model, data, rscene.camera, g, p_local)
    flow = np.asarray(fr.flow_e_px_per_s)[obj]
    assert np.percentile(np.linalg.norm(fd, axis=1), 90) > 20.0  # a real motion
    np.testing.assert_allclose(flow, fd, atol=0.05, rtol=1e-3)
    assert np.all(np.asarray(fr.flow_m_px_per_s)[obj] == 0)
    assert np.all(np.asarray(fr.flow_e_px_per_s)[~obj] == 0)


def test_part_vertex_flow_matches_finite_differences(scene):
    """At every vertex of every part (the mesh table's, at the parts' sizes), the flow formula
    of the labels, J(p) (v_b + w_b x (p - x_b)) with the part's body b, equals the central
    difference of the vertex's projection under MuJoCo's kinematics."""
    model, data = _moving(scene)
    rscene = make_render_scene(model, scene.geoms, scene.camera_name, CFG)
    state = frame_state_from_mjdata(model, data)
    table = rscene.table
    world, local = world_vertices(table, state.geom_size, state.geom_xpos, state.geom_xmat)
    vg = np.asarray(table.vert_geom)
    parts = np.isin(vg, [g for b in scene.object_compound for g in b.geoms])
    body = np.asarray(table.geom_body)[vg[parts]]
    vel = point_velocity(world[parts], jnp.asarray(body), state.xpos, state.lin_vel,
                         state.ang_vel)
    flow = np.asarray(jnp.einsum("pij,pj->pi", projection_jacobian(rscene.camera,
                                                                   world[parts]), vel))
    fd = _fd_projection(model, data, rscene.camera, vg[parts],
                        np.asarray(local, np.float64)[parts])
    assert parts.sum() > 500 and set(vg[parts].tolist()) == {
        g for b in scene.object_compound for g in b.geoms}
    np.testing.assert_allclose(flow, fd, atol=0.05, rtol=1e-3)


def test_coacd_decomposed_mesh_renders_as_mujoco_draws_it_and_rests(mujoco_render, jit_frame,
                                                                    tmp_path, monkeypatch):
    # issue 32: no decomposed mesh was ever rendered. A non-convex U, split by CoACD into
    # convex parts, drawn by the pure-JAX renderer and by MuJoCo's renderer from the same
    # MjModel, then left on the table in the C engine.
    pytest.importorskip("coacd", reason="CoACD is the 'mesh' extra")
    from contactjax.config import DecompositionConfig

    monkeypatch.setenv("CONTACTJAX_MESH_CACHE", str(tmp_path))
    parts = []
    for extents, centre in (((0.5, 2.0, 1.0), (-1.25, 0, 0)), ((2.0, 0.5, 1.0), (0, -0.75, 0)),
                            ((0.5, 2.0, 1.0), (1.25, 0, 0))):
        b = trimesh.creation.box(extents)
        b.apply_translation(centre)
        parts.append(b)
    u = trimesh.util.concatenate(parts)
    assert not u.is_convex
    cfg = SimConfig(camera=CameraConfig(pos=(0.2, -0.24, 0.3), target=(0.0, 0.02, 0.02)),
                    objects=(ObjectConfig(kind="mesh", mesh_file="u.stl",
                                          size_range=(0.06, 0.06),
                                          decomposition=DecompositionConfig(preprocess="off")),))
    scene = build_scene(cfg, meshes={0: u})
    body = scene.object_compound[0]
    assert len(body.geoms) >= 3
    assert np.all(scene.model.geom_type[list(body.geoms)] == mujoco.mjtGeom.mjGEOM_MESH)
    model = copy.deepcopy(scene.model)
    model.vis.quality.offsamples = 0
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    a, b = scene.object_qpos_adr[0], scene.object_bodies[0]
    h = math.radians(35.0) / 2
    data.qpos[a:a + 7] = (0.1, -0.1, model.body_pos[b, 2], math.cos(h), 0.0, 0.0, math.sin(h))
    mujoco.mj_forward(model, data)  # the pusher at its reference pose, clear of the U
    ours, ids, depth = _both(scene, model, data, mujoco_render, jit_frame)
    info, geom = scene.geoms, np.asarray(ours.geom)
    ref_obj = (ids >= 0) & (info.role[np.maximum(ids, 0)] == Role.OBJECT)
    assert ref_obj.sum() > 500  # the U fills a good part of the 160x120 view
    assert _iou(ref_obj, np.asarray(ours.mask_e)) >= 0.98
    seen = [g for g in body.geoms if (ids == g).sum() >= 30]
    assert len(seen) >= 2
    for g in seen:
        assert _iou(ids == g, geom == g) >= 0.95, (g, _iou(ids == g, geom == g))
    same = (ids == geom) & ref_obj
    interior = np.zeros_like(same)
    for g in body.geoms:
        interior |= ndimage.binary_erosion((ids == g) & (geom == g))
    assert (same & interior).sum() > 200
    assert np.abs(np.asarray(ours.depth_m) - depth)[same & interior].max() <= 1e-4
    # it rests: 1.5 s of the C engine with zero controls moves it by under 2 mm and 1 deg
    q0 = data.qpos[a:a + 7].copy()
    for _ in range(300):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(data.qpos[a:a + 3], q0[:3], atol=2e-3)
    assert abs(np.dot(data.qpos[a + 3:a + 7], q0[3:])) > math.cos(math.radians(0.5))
