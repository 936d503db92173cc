"""Compound objects: mass properties against MuJoCo's compiler, the compiled scene, MJX checks."""

import math

import mujoco
import numpy as np
import pytest
import trimesh

from contactjax.config import SHAPES, ObjectConfig, PartConfig, SimConfig
from contactjax.sim import shapes
from contactjax.sim.scene import REF_DZ, Role, build_scene


def _tetra_file(tmp_path):
    """A convex mesh part (an irregular tetrahedron, off its own origin), written to STL."""
    v = np.array([[0.1, 0.0, 0.0], [0.9, 0.1, 0.0], [0.2, 0.7, 0.1], [0.3, 0.2, 0.6]])
    mesh = trimesh.Trimesh(v, [[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    mesh.fix_normals()
    path = tmp_path / "tetra.stl"
    mesh.export(path)
    return str(path), mesh


def _mixed_parts(mesh_file):
    """Every part kind, rotated and offset (so the principal axes are not the layout's)."""
    q = lambda axis, deg: (math.cos(math.radians(deg) / 2),
                           *(math.sin(math.radians(deg) / 2) * np.asarray(axis, float)))
    return (PartConfig("box", (0.6, 0.2, 0.3), pos=(0.1, 0.2, 0.0), quat=q((0, 0, 1), 30)),
            PartConfig("sphere", (0.35,), pos=(-0.7, 0.1, 0.1)),
            PartConfig("capsule", (0.15, 0.5), pos=(0.2, -0.6, 0.0), quat=q((1, 1, 0), 70)),
            PartConfig("mesh", pos=(0.5, 0.5, 0.2), quat=q((0, 1, 0), 20), mesh_file=mesh_file))


def _mujoco_body(parts, scale=1.0, density=1000.0):
    """MuJoCo's compiled mass, centre, principal inertia and axes of one body of these parts
    (each geom with the same density; mesh parts from their files)."""
    assets, geoms = [], []
    txt = lambda v: " ".join(map(str, v))
    for k, p in enumerate(parts):
        where = f'pos="{txt(scale * np.asarray(p.pos))}" quat="{txt(p.quat)}"'
        if p.kind == "mesh":
            assets.append(f'<mesh name="m{k}" file="{p.mesh_file}" scale="{txt([scale] * 3)}"/>')
            geoms.append(f'<geom type="mesh" mesh="m{k}" {where} density="{density}"/>')
        else:
            size = " ".join(str(scale * x) for x in p.size)
            geoms.append(f'<geom type="{p.kind}" size="{size}" {where} density="{density}"/>')
    xml = (f'<mujoco><asset>{"".join(assets)}</asset><worldbody><body name="b"><freejoint/>'
           f'{"".join(geoms)}</body></worldbody></mujoco>')
    m = mujoco.MjModel.from_xml_string(xml)
    return (float(m.body_mass[1]), np.array(m.body_ipos[1]), np.array(m.body_inertia[1]),
            np.array(m.body_iquat[1]))


def _resolved(parts):
    out = []
    for p in parts:
        vf = (None, None)
        if p.kind == "mesh":
            mesh = trimesh.load(p.mesh_file, force="mesh")
            vf = (np.asarray(mesh.vertices), np.asarray(mesh.faces))
        out.append(shapes.part_from_config(p, *vf))
    return tuple(out)


def _tensor(inertia, quat):
    r = shapes.quat_to_mat(quat)
    return r @ np.diag(inertia) @ r.T


@pytest.mark.parametrize("name", ["T", "L", "mixed"])
def test_mass_properties_match_mujoco_compiler(name, tmp_path):
    """Volume, centre of mass and inertia tensor (parallel-axis theorem) equal what MuJoCo's
    compiler makes of the same geoms with mass from density, at scale 1 and at 0.04 m."""
    parts = SHAPES[name] if name != "mixed" else _mixed_parts(_tetra_file(tmp_path)[0])
    mp = shapes.mass_properties(_resolved(parts))
    for scale in (1.0, 0.04):
        mass, com, inertia, iquat = _mujoco_body(parts, scale)
        np.testing.assert_allclose(mp.volume * scale ** 3 * 1000.0, mass, rtol=1e-9)
        np.testing.assert_allclose(mp.com * scale, com, atol=1e-9 * max(scale, 1e-2))
        want = _tensor(inertia, iquat) / mass
        ours = _tensor(mp.inertia, mp.iquat) * scale ** 2
        np.testing.assert_allclose(ours, want, atol=1e-9 * np.abs(want).max())
        np.testing.assert_allclose(mp.tensor * scale ** 2, want, atol=1e-9 * np.abs(want).max())
    np.testing.assert_allclose(mp.part_volume.sum(), mp.volume)
    # a principal frame: a rotation (det +1) that diagonalises the tensor
    r = shapes.quat_to_mat(mp.iquat)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    np.testing.assert_allclose(r.T @ mp.tensor @ r, np.diag(mp.inertia), atol=1e-12)


def test_t_mass_properties_by_hand():
    """The T in closed form: bar 2 x 0.5 x 1 (volume 1) over stem 0.5 x 1.5 x 1 (0.75)."""
    mp = shapes.mass_properties(_resolved(SHAPES["T"]))
    assert math.isclose(mp.volume, 1.75)
    cy = (1.0 * 0.75 + 0.75 * -0.25) / 1.75
    np.testing.assert_allclose(mp.com, [0.0, cy, 0.0], atol=1e-12)
    bar_x = (0.5 ** 2 + 1.0) / 12 * 1.0 + 1.0 * (0.75 - cy) ** 2  # about x through the centre
    stem_x = (1.5 ** 2 + 1.0) / 12 * 0.75 + 0.75 * (-0.25 - cy) ** 2
    np.testing.assert_allclose(mp.tensor[0, 0], (bar_x + stem_x) / 1.75, rtol=1e-12)
    ixy = mp.tensor[0, 1]
    assert abs(ixy) < 1e-12  # mirror symmetric about x = 0


def test_rest_height_and_bounds():
    parts = _resolved((PartConfig("sphere", (0.5,), pos=(0.0, 0.0, -1.0)),
                       PartConfig("box", (1.0, 1.0, 1.0), quat=(math.cos(math.pi / 8), 0,
                                                              math.sin(math.pi / 8), 0))))
    # the box tilted 45 deg about y reaches sqrt(2) below its centre; the sphere 1.5
    assert math.isclose(shapes.lowest_z(parts), -1.5)
    assert math.isclose(shapes.bounding_radius(parts, np.zeros(3)), math.sqrt(3), rel_tol=1e-12)


@pytest.fixture(scope="module")
def t_scene():
    return build_scene(SimConfig(objects=(ObjectConfig(kind="compound", shape="T"),
                                          ObjectConfig(kind="box"))))


def test_compound_scene_compiles_one_body_at_its_centre_of_mass(t_scene):
    m, sc = t_scene.model, t_scene
    body = sc.object_compound[0]
    b = sc.object_bodies[0]
    assert sc.object_kinds == ("compound", "box") and sc.object_compound[1] is None
    assert len(body.geoms) == 2 and all(m.geom_bodyid[g] == b for g in body.geoms)
    assert sc.object_geoms[0] == body.geoms[0]
    # one object in the roles: every part is OBJECT with index 0; the box is object 1
    np.testing.assert_array_equal(sc.geoms.role[list(body.geoms)], Role.OBJECT)
    np.testing.assert_array_equal(sc.geoms.object_index[list(body.geoms)], 0)
    assert (sc.geoms.object_index == 1).sum() == 1
    # the body frame is the centre of mass, its inertia the parts' (nominal size s = 0.04)
    s, mass = 0.04, 0.2
    mp = shapes.mass_properties(_resolved(SHAPES["T"]))
    np.testing.assert_allclose(m.body_ipos[b], 0.0, atol=1e-12)
    np.testing.assert_allclose(m.body_mass[b], mass)
    np.testing.assert_allclose(_tensor(m.body_inertia[b], m.body_iquat[b]),
                               mass * s * s * mp.tensor, atol=1e-12)
    np.testing.assert_allclose(m.geom_pos[list(body.geoms)],
                               s * (np.array([p.pos for p in SHAPES["T"]]) - mp.com), atol=1e-9)
    np.testing.assert_allclose(body.size * s, m.geom_size[list(body.geoms)])
    np.testing.assert_allclose(m.body_pos[b, 2], s * 0.5)  # resting on its lowest face


def test_compound_rests_on_the_table(t_scene):
    """MuJoCo's C engine, zero controls: the T placed at its rest height does not move."""
    m = t_scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    for i, a in enumerate(t_scene.object_qpos_adr):
        d.qpos[a:a + 2] = (0.1, -0.1 + 0.2 * i)
        d.qpos[a + 2] = m.body_pos[t_scene.object_bodies[i], 2] - REF_DZ * i
    q0 = d.qpos.copy()
    for _ in range(300):
        mujoco.mj_step(m, d)
    a = t_scene.object_qpos_adr[0]
    np.testing.assert_allclose(d.qpos[a:a + 3], q0[a:a + 3], atol=2e-3)
    np.testing.assert_allclose(np.abs(d.qpos[a + 3]), 1.0, atol=1e-5)


def test_compound_mesh_part_scene(tmp_path):
    path, mesh = _tetra_file(tmp_path)
    parts = _mixed_parts(path)
    scene = build_scene(SimConfig(objects=(ObjectConfig(kind="compound", parts=parts,
                                                        size_range=(0.04, 0.04)),)))
    body = scene.object_compound[0]
    assert body.kinds == ("box", "sphere", "capsule", "mesh") and not body.scalable
    g_mesh = body.geoms[3]
    assert scene.model.geom_type[g_mesh] == mujoco.mjtGeom.mjGEOM_MESH
    # the compiled mesh, back in the layout frame, is the file's tetrahedron scaled by 0.04
    m = scene.model
    rot = shapes.quat_to_mat(m.geom_quat[g_mesh])
    mp = shapes.mass_properties(_resolved(parts))
    v = scene.geoms.mesh_vertices[g_mesh] @ rot.T + m.geom_pos[g_mesh] + 0.04 * mp.com
    rp = shapes.quat_to_mat(parts[3].quat)
    want = 0.04 * (np.asarray(mesh.vertices) @ rp.T + parts[3].pos)
    d = np.linalg.norm(v[:, None] - want[None], axis=-1)
    np.testing.assert_allclose(d.min(axis=1), 0.0, atol=1e-7)  # mesh_vert is float32


def test_compound_scene_errors(tmp_path):
    bad = tmp_path / "nope.stl"
    with pytest.raises(ValueError, match=r"parts\[0\]\.mesh_file.*could not be read"):
        build_scene(SimConfig(objects=(ObjectConfig(
            kind="compound", parts=(PartConfig("mesh", mesh_file=str(bad)),),
            size_range=(0.04, 0.04)),)))
    star = trimesh.util.concatenate([trimesh.creation.box((1, 0.2, 0.2)),
                                     trimesh.creation.box((0.2, 1, 0.2))])
    star.export(tmp_path / "star.stl")
    with pytest.raises(ValueError, match="expected a closed convex mesh"):
        build_scene(SimConfig(objects=(ObjectConfig(
            kind="compound", parts=(PartConfig("mesh", mesh_file=str(tmp_path / "star.stl")),),
            size_range=(0.04, 0.04)),)))
    with pytest.raises(ValueError, match="parts"):
        shapes.mass_properties(())
    inside_out = trimesh.creation.box((1, 1, 1))
    flipped = shapes.Part("mesh", np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]),
                          np.asarray(inside_out.vertices), np.asarray(inside_out.faces)[:, ::-1])
    with pytest.raises(ValueError, match=r"parts\[0\]: a mesh of volume -1.*positive volume"):
        shapes.mass_properties((flipped,))
    with pytest.raises(ValueError, match="kind='cone'"):
        shapes.primitive_inertia("cone", np.ones(3), 1.0)
    with pytest.raises(ValueError, match="kind='cone'"):
        shapes.primitive_volume("cone", np.ones(3))


def test_check_mjx_collisions_names_the_pair():
    """A pair MJX has no function for (cylinder-box) is refused before mjx.put_model."""
    m = mujoco.MjModel.from_xml_string("""<mujoco><worldbody>
      <geom name="floor" type="box" size="1 1 0.1"/>
      <body name="o"><freejoint/><geom name="can" type="cylinder" size="0.1 0.1" pos="0 0 1"/>
      </body></worldbody></mujoco>""")
    can = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "can")
    with pytest.raises(ValueError, match=r"objects\[0\].*cylinder geom 'can'.*box geom 'floor'"):
        shapes.check_mjx_collisions(m, {can: 0})
    shapes.check_mjx_collisions(m, {})  # no object geom involved: nothing to check
