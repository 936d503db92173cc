"""Our rasterizer against MuJoCo's own renderer (osmesa): instance ids, class masks, depth."""

from __future__ import annotations

import copy
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy import ndimage

from contactjax.config import RenderConfig
from contactjax.render.labels import frame_state_from_mjdata, make_render_scene, render_frame
from contactjax.sim.scene import Role

os.environ.setdefault("MUJOCO_GL", "osmesa")

W, H = 160, 120
CFG = RenderConfig(width=W, height=H, sphere_subdivisions=3, capsule_segments=32)


@pytest.fixture(scope="module")
def jit_frame():
    return jax.jit(render_frame)


@pytest.fixture(scope="module", params=["cam", "top"])
def both(request, scene_model, jit_frame, mujoco_renderer):
    model, data, info = scene_model
    scene = make_render_scene(model, info, request.param, CFG)
    ours = jit_frame(scene, frame_state_from_mjdata(model, data))
    ids, depth = mujoco_renderer(model, data, request.param, H, W)
    return model, info, ours, ids, depth


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_instance_ids_match_mujoco_segmentation(both):
    model, _, ours, ids, _ = both
    geom = np.asarray(ours.geom)
    seen = 0
    for g in range(model.ngeom):
        a, b = ids == g, geom == g
        if a.sum() < 20:
            continue
        seen += 1
        assert _iou(a, b) >= 0.98, (g, _iou(a, b), a.sum(), b.sum())
    assert seen >= 5
    assert _iou(ids < 0, geom < 0) >= 0.98 or (ids < 0).sum() < 20


def test_class_masks_match_mujoco(both):
    model, info, ours, ids, _ = both
    role = np.where(ids >= 0, info.role[np.maximum(ids, 0)], -1)
    for cls, mask in ((Role.MANIPULATOR, ours.mask_m), (Role.OBJECT, ours.mask_e)):
        ref = role == cls
        assert ref.sum() > 50
        assert _iou(ref, np.asarray(mask)) >= 0.98
    assert _iou(role == Role.TABLE, (np.asarray(ours.geom) == 0)) >= 0.98


def test_depth_matches_mujoco_within_2mm(both):
    model, _, ours, ids, depth = both
    geom = np.asarray(ours.geom)
    same = (ids == geom) & (ids >= 0)
    # Silhouette pixels see different tessellations of curved surfaces at grazing angles (MuJoCo
    # uses its own slices/stacks): compare inside each geom's region, one pixel from its edge.
    interior = np.zeros_like(same)
    for g in range(model.ngeom):
        interior |= ndimage.binary_erosion((ids == g) & (geom == g))
    sel = same & interior
    assert sel.sum() > 0.8 * same.sum()
    err = np.abs(np.asarray(ours.depth_m) - depth)[sel]
    assert err.max() <= 2e-3, err.max()
    # Flat geoms (plane, boxes, mesh) are exact up to float32 and MuJoCo's depth buffer.
    flat_types = [int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_BOX),
                  int(mujoco.mjtGeom.mjGEOM_MESH)]
    flat = np.isin(ids, np.flatnonzero(np.isin(model.geom_type, flat_types))) & same
    assert flat.sum() > 100
    assert np.abs(np.asarray(ours.depth_m) - depth)[flat].max() <= 1e-4


def test_per_trajectory_sizes_match_mujoco_with_resized_geoms(scene_model, jit_frame,
                                                              mujoco_renderer):
    """Sizes enter the mesh linearly: render resized geoms and compare with MuJoCo resized."""
    model, data, info = scene_model
    scene = make_render_scene(model, info, "cam", CFG)
    resized = copy.deepcopy(model)
    scale = np.ones((model.ngeom, 3))
    scale[1:] = np.random.default_rng(3).uniform(0.7, 1.4, (model.ngeom - 1, 3))
    for g in range(1, model.ngeom):
        t = model.geom_type[g]
        if t == mujoco.mjtGeom.mjGEOM_MESH:  # a mesh's size is not a scale in MuJoCo
            scale[g] = 1.0
    resized.geom_size[:] = model.geom_size * scale
    state = frame_state_from_mjdata(model, data)._replace(
        geom_size=jnp.asarray(resized.geom_size, jnp.float32))
    ours = jit_frame(scene, state)
    ids, _ = mujoco_renderer(resized, data, "cam", H, W)
    geom = np.asarray(ours.geom)
    for g in range(1, model.ngeom):
        a, b = ids == g, geom == g
        if a.sum() >= 20:
            assert _iou(a, b) >= 0.97, (g, _iou(a, b))


def test_pusher_scene_from_build_scene_matches_mujoco(jit_frame, mujoco_renderer):
    """The real scene of sim.scene.build_scene: per-class masks and depth vs MuJoCo."""
    from contactjax.config import SimConfig
    from contactjax.sim.scene import build_scene

    scene = build_scene(SimConfig())
    model = copy.deepcopy(scene.model)
    model.vis.quality.offsamples = 0  # no multisampling: MuJoCo then samples pixel centres
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rscene = make_render_scene(model, scene.geoms, scene.camera_name, CFG)
    ours = jit_frame(rscene, frame_state_from_mjdata(model, data))
    ids, depth = mujoco_renderer(model, data, scene.camera_name, H, W)
    role = np.where(ids >= 0, scene.geoms.role[np.maximum(ids, 0)], -1)
    for cls, mask in ((Role.MANIPULATOR, ours.mask_m), (Role.OBJECT, ours.mask_e)):
        assert (role == cls).sum() > 30
        assert _iou(role == cls, np.asarray(mask)) >= 0.98
    geom = np.asarray(ours.geom)
    same = (ids == geom) & (ids >= 0)
    assert same.mean() > 0.5
    interior = np.zeros_like(same)
    for g in range(model.ngeom):
        interior |= ndimage.binary_erosion((ids == g) & (geom == g))
    err = np.abs(np.asarray(ours.depth_m) - depth)[same & interior]
    assert err.max() <= 2e-3, err.max()
