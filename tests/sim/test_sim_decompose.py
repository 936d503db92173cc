"""Non-convex meshes: CoACD decomposition (capped, cached on disk), the hull fallback, errors,
and the decomposed object in the scene."""

import sys

import mujoco
import numpy as np
import pytest
import trimesh
from mujoco import mjx

from contactjax.config import DecompositionConfig, ObjectConfig, SimConfig
from contactjax.sim import decompose
from contactjax.sim.scene import build_scene

pytest.importorskip("coacd", reason="the decomposition tests need coacd (the 'mesh' extra)")

# CoACD's manifold pre-processing re-meshes and takes seconds; these meshes are closed boxes
FAST = DecompositionConfig(preprocess="off")


def _boxes(*specs):
    """A non-convex mesh: closed boxes (extents, centre) side by side."""
    out = []
    for extents, centre in specs:
        b = trimesh.creation.box(extents)
        b.apply_translation(centre)
        out.append(b)
    return trimesh.util.concatenate(out)


def _t_mesh():
    return _boxes(((2.0, 0.5, 1.0), (0, 0.75, 0)), ((0.5, 1.5, 1.0), (0, -0.25, 0)))


def _u_mesh():
    return _boxes(((0.5, 2.0, 1.0), (-1.25, 0, 0)), ((2.0, 0.5, 1.0), (0, -0.75, 0)),
                  ((0.5, 2.0, 1.0), (1.25, 0, 0)))


def _inside_any(parts, points):
    inside = np.zeros(len(points), bool)
    for v, f in parts:
        hull = trimesh.Trimesh(v, f)
        # a convex hull: inside iff behind every face plane
        d = np.einsum("pfk,fk->pf", points[:, None] - hull.triangles_center[None],
                      hull.face_normals)
        inside |= np.all(d <= 1e-9, axis=1)
    return inside


def test_coacd_parts_keep_the_concavity(tmp_path):
    """The T's parts: convex, closed, at most max_parts, their volume the T's; points of the T
    lie in a part, points of its hull's concavity in none (the hull would fill them)."""
    mesh = _t_mesh()
    assert not mesh.is_convex
    parts = decompose.convex_parts(mesh, FAST, cache=tmp_path)
    assert 2 <= len(parts) <= FAST.max_parts
    vol = 0.0
    for v, f in parts:
        m = trimesh.Trimesh(v, f)
        assert m.is_convex and m.is_watertight and len(v) <= FAST.max_part_vertices
        vol += m.volume
    np.testing.assert_allclose(vol, 1.75, rtol=0.03)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1, -1, -0.5], [1, 1, 0.5], (4000, 3))
    in_bar = (np.abs(pts[:, 1] - 0.75) < 0.25) & (np.abs(pts[:, 0]) < 1.0)
    in_stem = (np.abs(pts[:, 1] + 0.25) < 0.75) & (np.abs(pts[:, 0]) < 0.25)
    inner = np.all(np.abs(pts) < [0.95, 0.95, 0.45], axis=1)  # away from the outer surface
    in_t = (in_bar | in_stem) & inner
    concave = ~(in_bar | in_stem) & (pts[:, 1] < 0.45) & (np.abs(pts[:, 0]) > 0.35) & inner
    hull = mesh.convex_hull
    assert _inside_any([(hull.vertices, hull.faces)], pts[concave]).mean() > 0.3  # it fills them
    inside = _inside_any(parts, pts)
    assert inside[in_t].mean() > 0.99
    assert inside[concave].mean() < 0.01


def test_part_count_is_capped(tmp_path):
    mesh = _u_mesh()
    free = decompose.convex_parts(mesh, FAST, cache=tmp_path)
    capped = decompose.convex_parts(mesh, DecompositionConfig(preprocess="off", max_parts=2),
                                    cache=tmp_path)
    assert len(free) >= 3 and len(capped) <= 2


def test_decompositions_are_cached_by_mesh_and_settings(tmp_path, monkeypatch):
    mesh = _t_mesh()
    first = decompose.convex_parts(mesh, FAST, cache=tmp_path)
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == 1

    def no_coacd(*args, **kwargs):
        raise AssertionError("CoACD ran although the decomposition is cached")

    monkeypatch.setattr(decompose, "_run_coacd", no_coacd)
    again = decompose.convex_parts(mesh, FAST, cache=tmp_path)
    assert len(again) == len(first)
    for (v0, f0), (v1, f1) in zip(first, again, strict=True):
        np.testing.assert_array_equal(v0, v1)
        np.testing.assert_array_equal(f0, f1)
    # the environment variable chooses the default directory
    monkeypatch.setenv("CONTACTJAX_MESH_CACHE", str(tmp_path))
    assert decompose.cache_dir() == tmp_path
    assert len(decompose.convex_parts(mesh, FAST)) == len(first)
    # other settings or another mesh: another key, so CoACD runs
    calls = []
    monkeypatch.setattr(decompose, "_run_coacd",
                        lambda v, f, s: calls.append(s) or first)
    decompose.convex_parts(mesh, DecompositionConfig(preprocess="off", threshold=0.1),
                           cache=tmp_path)
    decompose.convex_parts(_u_mesh(), FAST, cache=tmp_path)
    assert len(calls) == 2 and len(list(tmp_path.glob("*.npz"))) == 3
    # a cache file that does not read back is recomputed, then rewritten
    files[0].write_bytes(b"not an npz")
    decompose.convex_parts(mesh, FAST, cache=tmp_path)
    assert len(calls) == 3 and decompose._read_cache(files[0]) is not None


def test_cache_key_depends_on_everything():
    v, f = np.asarray(_t_mesh().vertices), np.asarray(_t_mesh().faces)
    base = decompose.cache_key(v, f, FAST, "1.0")
    assert base == decompose.cache_key(v.copy(), f.copy(), FAST, "1.0")
    others = [decompose.cache_key(v * 1.001, f, FAST, "1.0"),
              decompose.cache_key(v, f[::-1], FAST, "1.0"),
              decompose.cache_key(v, f, DecompositionConfig(preprocess="off", seed=1), "1.0"),
              decompose.cache_key(v, f, FAST, "1.1")]
    assert len({base, *others}) == 5


def test_hull_on_request_convex_as_is_and_refusal(tmp_path):
    mesh = _t_mesh()
    (v, f), = decompose.convex_parts(mesh, DecompositionConfig(method="hull"), cache=tmp_path)
    np.testing.assert_allclose(trimesh.Trimesh(v, f).volume, mesh.convex_hull.volume)
    box = trimesh.creation.box((1, 2, 3))
    (v, f), = decompose.convex_parts(box, DecompositionConfig(method="none"), cache=tmp_path)
    np.testing.assert_array_equal(v, box.vertices)
    with pytest.raises(ValueError, match=r"objects\[3\]: mesh is not convex.*'coacd'"):
        decompose.convex_parts(mesh, DecompositionConfig(method="none"), 3, cache=tmp_path)
    assert not list(tmp_path.glob("*.npz"))  # nothing to cache


def test_missing_coacd_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "coacd", None)  # import coacd now raises ImportError

    def no_metadata(name):
        raise decompose.importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(decompose.importlib.metadata, "version", no_metadata)
    with pytest.raises(decompose.MissingExtraError, match=r"contactjax\[mesh\]"):
        decompose.convex_parts(_t_mesh(), FAST, cache=tmp_path)
    with pytest.raises(ValueError, match=r"pip install 'contactjax\[mesh\]'"):  # one CLI line
        decompose.convex_parts(_t_mesh(), FAST, cache=tmp_path)
    # a convex mesh or the hull needs no CoACD
    decompose.convex_parts(_t_mesh(), DecompositionConfig(method="hull"), cache=tmp_path)


def test_bad_decompositions_are_refused(tmp_path, monkeypatch):
    flat = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]]))
    monkeypatch.setattr(decompose, "_run_coacd", lambda v, f, s: [flat])
    with pytest.raises(ValueError, match="no part of positive volume"):
        decompose.convex_parts(_t_mesh(), FAST, cache=tmp_path)
    cubes = [(np.asarray(b.vertices), np.asarray(b.faces))
             for b in (trimesh.creation.box((1, 1, 1)) for _ in range(3))]
    monkeypatch.setattr(decompose, "_run_coacd", lambda v, f, s: cubes)
    with pytest.raises(ValueError, match="3 parts, more than decomposition.max_parts=2"):
        decompose.convex_parts(_t_mesh(), DecompositionConfig(preprocess="off", max_parts=2),
                               cache=tmp_path)
    holed = trimesh.creation.box((1, 1, 1))
    holed = trimesh.Trimesh(holed.vertices, holed.faces[1:], process=False)
    monkeypatch.setattr(decompose, "_run_coacd",
                        lambda v, f, s: [(np.asarray(holed.vertices), np.asarray(holed.faces))])
    with pytest.raises(ValueError, match="part 0 is not a closed convex mesh"):
        decompose.convex_parts(_t_mesh(), FAST, cache=tmp_path)


def test_decomposed_mesh_object_in_the_scene(tmp_path, monkeypatch):
    """kind="mesh" with a non-convex mesh: one free body of convex mesh parts that MJX accepts,
    resting on the table (C engine, zero controls)."""
    monkeypatch.setenv("CONTACTJAX_MESH_CACHE", str(tmp_path))
    cfg = SimConfig(objects=(ObjectConfig(kind="mesh", mesh_file="unused.stl",
                                          size_range=(0.04, 0.04), decomposition=FAST),))
    scene = build_scene(cfg, meshes={0: _t_mesh()})
    body = scene.object_compound[0]
    assert scene.object_kinds == ("compound",) and len(body.geoms) >= 2
    assert set(body.kinds) == {"mesh"} and not body.scalable
    m = scene.model
    assert np.all(m.geom_type[list(body.geoms)] == mujoco.mjtGeom.mjGEOM_MESH)
    mjx.put_model(m)
    b, a = scene.object_bodies[0], scene.object_qpos_adr[0]
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[a:a + 3] = (0.1, -0.1, m.body_pos[b, 2])  # object 0: not lifted by REF_DZ
    q0 = d.qpos[a:a + 3].copy()
    for _ in range(300):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(d.qpos[a:a + 3], q0, atol=2e-3)
    # method "none" keeps the old refusal
    with pytest.raises(ValueError, match="not convex"):
        build_scene(SimConfig(objects=(ObjectConfig(
            kind="mesh", mesh_file="unused.stl", size_range=(0.04, 0.04),
            decomposition=DecompositionConfig(method="none")),)), meshes={0: _t_mesh()})
