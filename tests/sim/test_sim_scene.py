"""The pusher scene compiles for each object kind, rests on the table, and MJX accepts it."""

import math

import mujoco
import numpy as np
import pytest
import trimesh
from mujoco import mjx

from contactjax.config import DecompositionConfig, ObjectConfig, SimConfig
from contactjax.sim import rollout as ro
from contactjax.sim.facts import scene_facts
from contactjax.sim.scene import Role, build_scene, look_at_xyaxes


def _settle(scene, steps=300):
    """Steps the C engine with zero controls; returns the objects' z before and after."""
    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    # put every object on the table, clear of the finger
    for i, a in enumerate(scene.object_qpos_adr):
        d.qpos[a] = 0.1
        d.qpos[a + 1] = -0.1 + 0.2 * i
        d.qpos[a + 2] = m.body_pos[scene.object_bodies[i], 2] - 0.12 * i
    mujoco.mj_forward(m, d)
    z0 = np.array([d.xpos[b, 2] for b in scene.object_bodies])
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return z0, np.array([d.xpos[b, 2] for b in scene.object_bodies]), d


def _tetra_mesh():
    return trimesh.creation.icosphere(subdivisions=1, radius=1.0)


@pytest.mark.parametrize("kind", ["box", "sphere", "capsule"])
def test_primitive_scene_compiles_and_object_rests(kind):
    scene = build_scene(SimConfig(objects=(ObjectConfig(kind=kind),)))
    mjx.put_model(scene.model)
    z0, z1, d = _settle(scene)
    assert np.all(np.isfinite(d.qpos))
    np.testing.assert_allclose(z1, z0, atol=2e-3)  # started resting: barely moves
    roles = scene.geoms.role
    assert roles[scene.finger_geom] == Role.MANIPULATOR
    assert (roles == Role.TABLE).sum() == 1
    assert scene.geoms.object_index[scene.object_geoms[0]] == 0
    assert scene.camera_name == "main"
    assert scene.model.nu == 5
    np.testing.assert_array_equal(scene.model.actuator_ctrlrange, np.tile([-1.0, 1.0], (5, 1)))


def test_mesh_object_from_trimesh_and_file(tmp_path):
    mesh = _tetra_mesh()
    cfg = SimConfig(objects=(ObjectConfig(kind="mesh", mesh_file="unused.stl",
                                          size_range=(0.04, 0.04)),))
    scene = build_scene(cfg, meshes={0: mesh})
    path = tmp_path / "ico.stl"
    mesh.export(path)
    scene_f = build_scene(SimConfig(objects=(ObjectConfig(kind="mesh", mesh_file=str(path),
                                                          size_range=(0.04, 0.04)),)))
    for s in (scene, scene_f):
        g = s.object_geoms[0]
        assert s.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
        assert s.geoms.mesh_vertices[g] is not None
        # scaled to radius 0.04: vertices in the geom frame lie on that sphere
        r = np.linalg.norm(s.geoms.mesh_vertices[g], axis=1)
        np.testing.assert_allclose(r, 0.04, rtol=2e-2)
        z0, z1, _ = _settle(s)
        np.testing.assert_allclose(z1, z0, atol=3e-3)


def test_multiple_objects_and_roles():
    scene = build_scene(SimConfig(objects=(ObjectConfig(kind="box"),
                                           ObjectConfig(kind="sphere"))))
    assert scene.n_objects == 2
    np.testing.assert_array_equal(scene.geoms.object_index[scene.object_geoms], [0, 1])
    assert (scene.geoms.role == Role.OBJECT).sum() == 2


def test_visual_geoms_do_not_collide():
    scene = build_scene(SimConfig())
    m = scene.model
    pusher_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "pusher")
    assert m.geom_contype[pusher_geom] == 0 and m.geom_conaffinity[pusher_geom] == 0


def test_camera_looks_at_target():
    cfg = SimConfig()
    scene = build_scene(cfg)
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "main")
    fwd = -d.cam_xmat[cam].reshape(3, 3)[:, 2]
    want = np.subtract(cfg.camera.target, cfg.camera.pos)
    np.testing.assert_allclose(fwd, want / np.linalg.norm(want), atol=1e-6)
    assert math.isclose(m.cam_fovy[cam], cfg.camera.fovy_deg)
    np.testing.assert_allclose(d.cam_xpos[cam], cfg.camera.pos, atol=1e-9)
    # image up has a positive world-z component (the camera is not upside down)
    assert d.cam_xmat[cam].reshape(3, 3)[2, 1] > 0
    with pytest.raises(ValueError, match="target"):
        look_at_xyaxes((0, 0, 1), (0, 0, 1))


@pytest.mark.parametrize("kind,size", [("box", 0.04), ("sphere", 0.035), ("capsule", 0.03)])
def test_randomized_inertia_matches_mujoco_compiler(kind, size):
    """Our per-trajectory inertia formulas vs MuJoCo's compiler at the same size and mass."""
    cfg = SimConfig(objects=(ObjectConfig(kind=kind, size_range=(size, size),
                                          mass_range=(0.2, 0.2)),))
    scene = build_scene(cfg)
    st = scene_facts(scene)
    b, g = scene.object_bodies[0], scene.object_geoms[0]
    geom_i = ro._geom_inertia(kind, np.asarray(scene.model.geom_size[g]), 0.2, None)
    ours = np.asarray(geom_i)[list(st.inertia_perm[0])]
    np.testing.assert_allclose(ours, scene.model.body_inertia[b], rtol=1e-5)


def test_bad_scene_inputs_raise(tmp_path):
    with pytest.raises(ValueError, match="kind"):
        ObjectConfig(kind="cylinder")
    with pytest.raises(TypeError, match="SimConfig"):
        build_scene({"timestep": 0.01})
    with pytest.raises(ValueError, match="could not be read"):
        build_scene(SimConfig(objects=(ObjectConfig(kind="mesh", mesh_file=str(tmp_path / "x.stl"),
                                                    size_range=(0.04, 0.04)),)))
    star = trimesh.util.concatenate([trimesh.creation.box((1, 0.2, 0.2)),
                                     trimesh.creation.box((0.2, 1, 0.2))])
    # a non-convex mesh is refused when no decomposition is asked for (tests/sim/
    # test_sim_decompose.py: the others)
    mesh_cfg = SimConfig(objects=(ObjectConfig(kind="mesh", mesh_file="m.stl",
                                               size_range=(0.04, 0.04),
                                               decomposition=DecompositionConfig(method="none")),))
    with pytest.raises(ValueError, match="not convex"):
        build_scene(mesh_cfg, meshes={0: star})
    with pytest.raises(ValueError, match="meshes"):
        build_scene(SimConfig(), meshes={0: _tetra_mesh()})
