"""Masks, analytic optical flow (finite differences, a known rigid motion), batching, bad input."""

from __future__ import annotations

import copy
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from contactjax.config import RenderConfig
from contactjax.render.camera import camera_from_pose
from contactjax.render.labels import (
    RenderScene,
    frame_state_from_mjdata,
    image_channels,
    make_render_scene,
    object_visibility,
    render_frame,
    render_trajectories,
)
from contactjax.sim.scene import Role

W, H = 96, 80
CFG = RenderConfig(width=W, height=H)
FRAME_DT = 0.02


@pytest.fixture(scope="module")
def jit_frame():
    return jax.jit(render_frame)


def _random_velocities(model, seed):
    rng = np.random.default_rng(seed)
    lin = rng.normal(0, 0.3, (model.nbody, 3))
    ang = rng.normal(0, 3.0, (model.nbody, 3))
    lin[0] = ang[0] = 0.0  # the world body (table) is static
    return lin, ang


def _project64(rot, trans, fx, cx, cy, p):
    pc = p @ rot.T + trans
    return np.stack([fx * pc[..., 0] / pc[..., 2] + cx, fx * pc[..., 1] / pc[..., 2] + cy], -1)


def _axis_angle(w, h):
    """Rotation matrix exp([w h]x) (Rodrigues)."""
    theta = np.linalg.norm(w) * h
    k = w / np.linalg.norm(w)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


@pytest.mark.parametrize("camera", ["cam", "top"])
def test_flow_matches_finite_difference_of_projected_points(scene_model, jit_frame, camera):
    model, data, info = scene_model
    scene = make_render_scene(model, info, camera, CFG)
    lin, ang = _random_velocities(model, 1)
    state = frame_state_from_mjdata(model, data)._replace(
        lin_vel=jnp.asarray(lin, jnp.float32), ang_vel=jnp.asarray(ang, jnp.float32))
    fr = jit_frame(scene, state)
    cam = scene.camera
    rot, trans = np.asarray(cam.rot, np.float64), np.asarray(cam.trans, np.float64)
    fx, cx, cy = float(cam.fx), float(cam.cx), float(cam.cy)
    geom = np.asarray(fr.geom)
    moving = np.asarray(fr.mask_m) | np.asarray(fr.mask_e)
    assert moving.sum() > 100
    ii, jj = np.nonzero(moving)
    # The surface point seen at each pixel, back-projected in float64 from the rendered depth.
    z = np.asarray(fr.depth_m, np.float64)[ii, jj]
    pc = np.stack([(jj + 0.5 - cx) / fx * z, (ii + 0.5 - cy) / fx * z, z], axis=1)
    p = (pc - trans) @ rot
    body = info.body[geom[ii, jj]]
    xb = np.asarray(data.xpos)[body]
    h = 1e-5

    def moved(sign):
        out = np.empty_like(p)
        for k in range(len(p)):
            r = _axis_angle(ang[body[k]], sign * h)
            out[k] = xb[k] + sign * h * lin[body[k]] + r @ (p[k] - xb[k])
        return out

    fd = (_project64(rot, trans, fx, cx, cy, moved(1)) - _project64(rot, trans, fx, cx, cy,
                                                                   moved(-1))) / (2 * h)
    flow = np.asarray(fr.flow_m_px_per_s + fr.flow_e_px_per_s)[ii, jj]
    assert np.abs(fd * FRAME_DT).max() > 0.5  # a real motion, not a trivial zero
    np.testing.assert_allclose(flow * FRAME_DT, fd * FRAME_DT, atol=0.05)
    per_frame_m, per_frame_e = fr.flow_px_per_frame(FRAME_DT)
    np.testing.assert_allclose(np.asarray(per_frame_m + per_frame_e)[ii, jj], fd * FRAME_DT,
                               atol=0.05)
    # Flows live only inside their masks.
    assert np.all(np.asarray(fr.flow_m_px_per_s)[~np.asarray(fr.mask_m)] == 0)
    assert np.all(np.asarray(fr.flow_e_px_per_s)[~np.asarray(fr.mask_e)] == 0)


def test_known_rigid_motion_gives_known_flow(scene_model, jit_frame):
    """Top camera, upright box translating and spinning about its vertical axis.

    The top face (depth z) at pixel (u, v) has flow du = f vx / z + w (v - v_c),
    dv = -f vy / z - w (u - u_c), with (u_c, v_c) the image of the spin axis.
    """
    model, data, info = scene_model
    d = copy.deepcopy(data)
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "obox")
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "obox")
    adr = model.jnt_qposadr[model.body_jntadr[b]]
    xc, yc, half_h = 0.05, 0.02, 0.03
    d.qpos[adr:adr + 7] = [xc, yc, half_h, 1, 0, 0, 0]
    mujoco.mj_forward(model, d)
    vx, vy, w = 0.2, -0.15, 2.5
    lin = np.zeros((model.nbody, 3))
    ang = np.zeros((model.nbody, 3))
    lin[b] = [vx, vy, 0.0]
    ang[b] = [0.0, 0.0, w]
    scene = make_render_scene(model, info, "top", CFG)
    state = frame_state_from_mjdata(model, d)._replace(
        lin_vel=jnp.asarray(lin, jnp.float32), ang_vel=jnp.asarray(ang, jnp.float32))
    fr = jit_frame(scene, state)
    z = 0.6 - 2 * half_h
    f = (H / 2) / np.tan(np.radians(45.0) / 2)
    top = (np.asarray(fr.geom) == g) & (np.abs(np.asarray(fr.depth_m) - z) < 1e-4)
    assert top.sum() > 100
    ii, jj = np.nonzero(top)
    u, v = jj + 0.5, ii + 0.5
    u_c, v_c = f * xc / z + W / 2, -f * yc / z + H / 2
    expect = np.stack([f * vx / z + w * (v - v_c), -f * vy / z - w * (u - u_c)], axis=1)
    np.testing.assert_allclose(np.asarray(fr.flow_e_px_per_s)[ii, jj], expect, atol=0.02)
    # Everything else is static: zero flow on the table and on the manipulator.
    assert np.all(np.asarray(fr.flow_m_px_per_s) == 0)
    assert np.all(np.asarray(fr.flow_e_px_per_s)[np.asarray(fr.geom) != g] == 0)


def test_masks_follow_roles(scene_model, jit_frame):
    model, data, info = scene_model
    scene = make_render_scene(model, info, "cam", CFG)
    fr = jit_frame(scene, frame_state_from_mjdata(model, data))
    geom = np.asarray(fr.geom)
    role = np.where(geom >= 0, info.role[np.maximum(geom, 0)], -1)
    np.testing.assert_array_equal(np.asarray(fr.mask_m), role == Role.MANIPULATOR)
    np.testing.assert_array_equal(np.asarray(fr.mask_e), role == Role.OBJECT)
    assert np.asarray(fr.mask_m).sum() > 10 and np.asarray(fr.mask_e).sum() > 100
    # The checkerboard makes the table visibly textured: two shades of the same grey.
    table_rgb = np.asarray(fr.rgb)[geom == 0].astype(float)
    ratio = table_rgb[:, 0] / np.maximum(np.asarray(jnp.max(fr.rgb[..., 0])), 1)
    assert table_rgb.std(axis=0).min() > 5 and np.ptp(ratio) > 0.2


def _trajectories(model, data, n, t, seed):
    """A fake Trajectories batch: poses of `data` jittered per frame, per-trajectory sizes."""
    rng = np.random.default_rng(seed)
    g, nb = model.ngeom, model.nbody
    xpos = np.broadcast_to(data.geom_xpos, (n, t, g, 3)) + rng.normal(0, 0.003, (n, t, g, 3))
    xpos[:, :, 0] = data.geom_xpos[0]
    xmat = np.broadcast_to(data.geom_xmat.reshape(g, 3, 3), (n, t, g, 3, 3))
    size = np.broadcast_to(model.geom_size, (n, g, 3)) * rng.uniform(0.8, 1.2, (n, g, 3))
    size[:, 0] = model.geom_size[0]
    body_x = np.broadcast_to(data.xpos, (n, t, nb, 3)).copy()
    lin = rng.normal(0, 0.2, (n, t, nb, 3))
    ang = rng.normal(0, 1.0, (n, t, nb, 3))
    lin[:, :, 0] = ang[:, :, 0] = 0
    contact = rng.uniform(size=(n, t)) < 0.5
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return types.SimpleNamespace(geom_xpos=f32(xpos), geom_xmat=f32(xmat), geom_size=f32(size),
                                 xpos=f32(body_x), lin_vel=f32(lin), ang_vel=f32(ang),
                                 contact=jnp.asarray(contact))


def test_render_trajectories_equals_per_frame_rendering(scene_model, jit_frame):
    """Chunked batch rendering (chunk does not divide N*T) equals frame-by-frame rendering."""
    model, data, info = scene_model
    scene = make_render_scene(model, info, "cam", CFG)
    batch_scene = RenderScene(scene.table, scene.camera, RenderConfig(width=W, height=H, chunk=4))
    traj = _trajectories(model, data, 2, 3, 0)
    out = render_trajectories(batch_scene, traj)
    assert out.rgb.shape == (2, 3, H, W, 3) and out.rgb.dtype == jnp.uint8
    assert out.depth_m.shape == (2, 3, H, W) and out.flow_e_px_per_s.shape == (2, 3, H, W, 2)
    np.testing.assert_array_equal(np.asarray(out.contact), np.asarray(traj.contact))
    for i in range(2):
        for t in range(3):
            state = frame_state_from_mjdata(model, data)._replace(
                geom_xpos=traj.geom_xpos[i, t], geom_xmat=traj.geom_xmat[i, t],
                geom_size=traj.geom_size[i], xpos=traj.xpos[i, t], lin_vel=traj.lin_vel[i, t],
                ang_vel=traj.ang_vel[i, t])
            one = jit_frame(scene, state)
            np.testing.assert_array_equal(np.asarray(out.geom[i, t]), np.asarray(one.geom))
            np.testing.assert_allclose(np.asarray(out.depth_m[i, t]), np.asarray(one.depth_m),
                                       atol=2e-4)  # float32, differently fused
            np.testing.assert_allclose(np.asarray(out.flow_e_px_per_s[i, t]),
                                       np.asarray(one.flow_e_px_per_s), atol=0.05)
    # Per-trajectory sizes matter: the two trajectories' object masks differ.
    assert np.asarray(out.mask_e[0, 0] != out.mask_e[1, 0]).sum() > 10
    img = image_channels(out, ("rgb", "depth"))
    assert img.shape == (2, 3, H, W, 4)
    np.testing.assert_allclose(np.asarray(img[..., 3]), np.asarray(out.depth_m))
    np.testing.assert_allclose(np.asarray(img[..., :3]) * 255, np.asarray(out.rgb), atol=1e-3)


def test_camera_that_sees_no_object_warns(scene_model, jit_frame):
    model, data, info = scene_model
    scene = make_render_scene(model, info, "cam", CFG)
    # Looking up at the sky: the camera's -z (view direction) is world +z.
    up = camera_from_pose(np.array([0.0, 0.0, 0.3]), np.diag([1.0, -1.0, -1.0]), 45.0, W, H)
    fr = jit_frame(RenderScene(scene.table, up, CFG), frame_state_from_mjdata(model, data))
    assert np.all(np.asarray(fr.geom) == -1)
    with pytest.warns(UserWarning, match=r"visible .* in only 0\.0% of 1 frames"):
        assert object_visibility(fr) == 0.0
    seen = jit_frame(scene, frame_state_from_mjdata(model, data))
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b, b, b]), fr, seen)
    with pytest.warns(UserWarning, match=r"75\.0% of 4 frames"):
        assert object_visibility(stacked) == 0.75
    assert object_visibility(stacked, warn_below=0.5) == 0.75  # no warning below the bar
    with pytest.raises(ValueError, match="min_pixels"):
        object_visibility(stacked, min_pixels=0)
    with pytest.raises(ValueError, match="warn_below"):
        object_visibility(stacked, warn_below=2.0)


def test_bad_input_raises(scene_model, jit_frame):
    model, data, info = scene_model
    with pytest.raises(ValueError, match=r"RenderConfig.width=4"):
        RenderConfig(width=4)
    with pytest.raises(ValueError, match=r"RenderConfig.height=7"):
        RenderConfig(height=7)
    with pytest.raises(ValueError, match=r"RenderConfig.channels=.*channel names"):
        RenderConfig(channels=("rgb", "normals"))
    with pytest.raises(ValueError, match=r"RenderConfig.zfar"):
        RenderConfig(znear=1.0, zfar=0.5)
    with pytest.raises(ValueError, match="camera='nope' is not a camera"):
        make_render_scene(model, info, "nope", CFG)
    scene = make_render_scene(model, info, "cam", CFG)
    traj = _trajectories(model, data, 1, 2, 0)
    with pytest.raises(ValueError, match=r"traj.geom_size: expected shape"):
        render_trajectories(scene, types.SimpleNamespace(**{**vars(traj),
                                                            "geom_size": traj.geom_size[0]}))
    with pytest.raises(ValueError, match=r"lin_vel: expected shape"):
        render_trajectories(scene, types.SimpleNamespace(**{**vars(traj),
                                                            "lin_vel": traj.lin_vel[..., :2]}))
    with pytest.raises(ValueError, match=r"traj: has no field 'ang_vel'"):
        render_trajectories(scene, types.SimpleNamespace(
            **{k: v for k, v in vars(traj).items() if k != "ang_vel"}))
    with pytest.raises(ValueError, match=r"traj.contact: expected shape"):
        render_trajectories(scene, types.SimpleNamespace(**{**vars(traj),
                                                            "contact": traj.contact[:, :1]}))
    with pytest.raises(ValueError, match=r"geom_xpos: expected shape"):
        render_frame(scene, frame_state_from_mjdata(model, data)._replace(
            geom_xpos=jnp.zeros((3, 3))))
    with pytest.raises(ValueError, match=r"unknown channel 'normals'"):
        image_channels(jit_frame(scene, frame_state_from_mjdata(model, data)), ("rgb", "normals"))


class _Traj(NamedTuple):
    geom_xpos: jax.Array
    geom_xmat: jax.Array
    geom_size: jax.Array
    xpos: jax.Array
    lin_vel: jax.Array
    ang_vel: jax.Array
    contact: jax.Array


def test_render_trajectories_is_traceable_with_the_scene_as_argument(scene_model):
    """Inside an outer jit (as the data stage calls it), with a traced RenderScene."""
    model, data, info = scene_model
    scene = make_render_scene(model, info, "cam", CFG)
    traj = _Traj(**vars(_trajectories(model, data, 1, 2, 4)))
    out = jax.jit(render_trajectories)(scene, traj)
    ref = render_trajectories(scene, traj)
    np.testing.assert_array_equal(np.asarray(out.geom), np.asarray(ref.geom))
    np.testing.assert_allclose(np.asarray(out.depth_m), np.asarray(ref.depth_m), atol=2e-4)


def test_frame_state_velocity_is_the_body_origins_not_the_centre_of_mass():
    """Bug: mjOBJ_BODY gave the centre of mass's velocity, wrong flow for an offset COM."""
    model = mujoco.MjModel.from_xml_string("""
    <mujoco><worldbody><body name="b" pos="0 0 0.2"><freejoint/>
      <inertial pos="0.05 0.02 0" mass="1" diaginertia="1e-3 1e-3 1e-3"/>
      <geom type="box" size="0.02 0.02 0.02" contype="0" conaffinity="0"/>
    </body></worldbody><option gravity="0 0 0"/></mujoco>""")
    data = mujoco.MjData(model)
    data.qvel[:] = [0.1, -0.2, 0.05, 0.0, 0.0, 3.0]  # spinning about z: origin and COM differ
    mujoco.mj_forward(model, data)
    v = np.asarray(frame_state_from_mjdata(model, data).lin_vel)[1]
    x0 = data.xpos[1].copy()
    h = 1e-6
    mujoco.mj_integratePos(model, data.qpos, data.qvel, h)
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(v, (data.xpos[1] - x0) / h, atol=1e-4)
