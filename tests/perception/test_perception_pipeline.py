"""Manipulator kinematics vs MuJoCo's C engine; the whole pipeline vs the analytic labels of a
known rigid motion; the F/T contact force of free motion."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from contactjax.config import PerceptionConfig
from contactjax.perception import icp as I
from contactjax.perception.contact import contact_force, free_acceleration
from contactjax.perception.manipulator import (
    forward_kinematics,
    joint_velocities,
    make_rig,
    manipulator_view,
)
from contactjax.perception.pipeline import label_trajectories, make_labeler
from contactjax.perception.pointcloud import prescan_from_depths, render_prescan_depth
from contactjax.perception.validate import true_motions
from tests.perception.conftest import DT, T


@pytest.fixture(scope="module")
def rig(made):
    return make_rig(made.scene, made.rscene)


# Point-to-plane alone, with normals from two or more quadrants that agree within 10 deg: the
# settings under which frame-to-frame ICP resolves this slow motion. The defaults add 5% of the
# point-to-point cost, which keeps directions that no visible plane holds from drifting on the
# validation set but, between two samplings of one face, turns a 0.57 deg yaw into a ~0.8 deg
# tilt (benchmarks/RESULTS.md, "Perception labels").
ACCURATE = PerceptionConfig(point_weight=0.0, normal_min_quadrants=2, normal_agree_deg=10.0)


def _prescan(made, rig):
    return prescan_from_depths(rig.rscene.camera,
                               render_prescan_depth(made.rscene, made.scene.model)[None])


@pytest.fixture(scope="module")
def labels(made, rig):
    lab = make_labeler(rig, _prescan(made, rig), ACCURATE, DT)
    return lab, label_trajectories(lab, made.frames.depth_m[None], made.joints[None],
                                   made.joint_vel[None])


def test_forward_kinematics_matches_the_c_engine(made, rig):
    m = made.scene.model
    fk = jax.jit(forward_kinematics)
    d = mujoco.MjData(m)
    for t in (0, T - 1):
        kin = fk(rig, jnp.asarray(made.joints[t]), jnp.asarray(made.joint_vel[t]))
        d.qpos[:] = m.qpos0
        d.qvel[:] = 0.0
        for k, a in enumerate(rig.qpos_adr):
            d.qpos[a] = made.joints[t, k]
        for k, a in enumerate(rig.dof_adr):
            d.qvel[a] = made.joint_vel[t, k]
        mujoco.mj_forward(m, d)
        manip = [made.scene.finger_geom, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "pusher")]
        np.testing.assert_allclose(np.asarray(kin.state.geom_xpos)[manip], d.geom_xpos[manip],
                                   atol=1e-6)
        np.testing.assert_allclose(np.asarray(kin.state.geom_xmat)[manip],
                                   d.geom_xmat[manip].reshape(-1, 3, 3), atol=1e-6)
        f = made.scene.finger_body
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, f, vel, 0)
        np.testing.assert_allclose(np.asarray(kin.state.lin_vel)[f], vel[3:], atol=1e-5)
        np.testing.assert_allclose(np.asarray(kin.state.ang_vel)[f], vel[:3], atol=1e-5)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, f, vel, 0)  # at the com
        np.testing.assert_allclose(np.asarray(kin.finger_com_vel), vel[3:], atol=1e-5)


def test_manipulator_view_matches_the_analytic_mask_and_flow(made, rig):
    view = jax.jit(manipulator_view, static_argnums=3)
    fr = made.frames
    for t in (0, T - 1):
        kin = forward_kinematics(rig, jnp.asarray(made.joints[t]), jnp.asarray(made.joint_vel[t]))
        mv = view(rig, kin, fr.depth_m[t], 0.01)
        mine, truth = np.asarray(mv.mask_m), np.asarray(fr.mask_m[t])
        assert truth.sum() > 20
        np.testing.assert_array_equal(mine, truth)
        np.testing.assert_allclose(np.asarray(mv.flow_m_px_per_s)[truth],
                                   np.asarray(fr.flow_m_px_per_s[t])[truth], rtol=1e-4, atol=1e-3)
    # an occluder in front of the manipulator removes it from the mask
    d = np.asarray(fr.depth_m[0]).copy()
    rows, cols = np.nonzero(np.asarray(fr.mask_m[0]))
    d[rows[0], cols[0]] -= 0.05
    kin = forward_kinematics(rig, jnp.asarray(made.joints[0]), jnp.asarray(made.joint_vel[0]))
    mv = manipulator_view(rig, kin, jnp.asarray(d), 0.01)
    assert not bool(mv.mask_m[rows[0], cols[0]])


def _rotation_deg(rot):
    return np.degrees(np.arccos(np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def test_pipeline_reproduces_the_analytic_labels_of_a_known_motion(made, labels):
    _, pl = labels
    fr = made.frames
    me_t, me_p = np.asarray(fr.mask_e), np.asarray(pl.mask_e[0])
    iou = (me_t & me_p).sum() / (me_t | me_p).sum()
    assert me_t.sum() > 5 * 40 and iou > 0.97
    mm_t, mm_p = np.asarray(fr.mask_m), np.asarray(pl.mask_m[0])
    assert (mm_t & mm_p).sum() / (mm_t | mm_p).sum() > 0.99
    rot_t, _ = true_motions(made.obj_xpos[None], made.obj_xquat[None])
    assert (np.asarray(pl.icp_status) == I.STATUS_CONVERGED).all()
    # issue 32: bounds of 1 mm and 1.5 deg against 1.7 mm and 0.57 deg of motion per frame
    # passed an identity estimate. Each pair's error is now at most 10% of its true motion
    # (the body origin's displacement, the rotation angle); the identity's is 100%.
    x = made.obj_xpos
    true_mm = 1e3 * np.linalg.norm(x[1:] - x[:-1], axis=-1)
    true_deg = _rotation_deg(rot_t[0])
    assert true_mm.min() > 1.5 and true_deg.min() > 0.5
    moved = np.einsum("tij,tj->ti", np.asarray(pl.motion.rot[0], np.float64), x[:-1]) + \
        np.asarray(pl.motion.trans[0], np.float64)
    err_mm = 1e3 * np.linalg.norm(moved - x[1:], axis=-1)
    err_deg = _rotation_deg(np.asarray(pl.motion.rot[0], np.float64)
                            @ np.swapaxes(rot_t[0], -1, -2))
    assert np.all(err_mm <= 0.1 * true_mm), err_mm / true_mm
    assert np.all(err_deg <= 0.1 * true_deg), err_deg / true_deg
    # flow: the analytic motion field of the constant twist, per frame, on the pixels of both
    # masks; central differences of a constant twist differ from it by O((w dt)^2), so the
    # error follows the motion's (at most 10% of the mean flow)
    flow_t = np.asarray(fr.flow_e_px_per_s) * DT
    epe = np.linalg.norm(np.asarray(pl.flow_e[0]) - flow_t, axis=-1)
    common = me_t & me_p
    assert epe[common].mean() <= 0.1 * np.linalg.norm(flow_t, axis=-1)[common].mean()
    assert np.abs(np.asarray(pl.flow_e[0])[~me_p]).max() == 0
    assert np.asarray(pl.flow_ok).all() and np.asarray(pl.visible).all()


def test_labels_at_32x32_keep_the_objects_pixels(made32):
    # issue 32: at 32x32 the cluster minimum of 4 pixels (chosen at 64x64) dropped the small
    # fragments a box's faces split into, ~3 of its ~24 pixels per frame. Pixel parameters now
    # follow the image size: a window as a length, a cluster size as an area.
    rig = make_rig(made32.scene, made32.rscene)
    lab = make_labeler(rig, _prescan(made32, rig), PerceptionConfig(), DT)
    assert (lab.cfg.window_px, lab.cfg.min_cluster_px, lab.cfg.ref_height_px) == (1, 1, 32)
    pl = label_trajectories(lab, made32.frames.depth_m[None], made32.joints[None],
                            made32.joint_vel[None])
    me_t, me_p = np.asarray(made32.frames.mask_e), np.asarray(pl.mask_e[0])
    assert me_t.sum(axis=(1, 2)).min() > 15
    assert (me_t & me_p).sum() / (me_t | me_p).sum() >= 0.96
    assert (me_t & ~me_p).sum() / len(me_t) <= 1.0  # pixels missed per frame
    assert np.asarray(pl.visible).all()


def test_pixel_parameters_follow_the_image_height():
    cfg = PerceptionConfig(window_px=1, min_cluster_px=4)
    assert (cfg.at_height(64).window_px, cfg.at_height(64).min_cluster_px) == (1, 4)
    assert (cfg.at_height(32).window_px, cfg.at_height(32).min_cluster_px) == (1, 1)
    assert (cfg.at_height(128).window_px, cfg.at_height(128).min_cluster_px) == (2, 16)
    assert (cfg.at_height(16).window_px, cfg.at_height(16).min_cluster_px) == (0, 1)
    assert cfg.at_height(64) == cfg  # at its own height nothing changes
    with pytest.raises(ValueError, match="height_px=0 is invalid"):
        cfg.at_height(0)


def test_label_trajectories_checks_shapes(made, labels):
    lab, _ = labels
    with pytest.raises(ValueError, match=r"depth_m: expected shape \[N, N, 64, 64\]"):
        label_trajectories(lab, made.frames.depth_m, made.joints, made.joint_vel)
    with pytest.raises(ValueError, match=r"joint_qpos: expected shape \(1, 5, 5\)"):
        label_trajectories(lab, made.frames.depth_m[None], made.joints, made.joint_vel[None])
    with pytest.raises(ValueError, match="expected T >= 2"):
        label_trajectories(lab, made.frames.depth_m[None, :1], made.joints[None, :1],
                           made.joint_vel[None, :1])
    with pytest.raises(TypeError, match="cfg: expected a PerceptionConfig"):
        make_labeler(lab.rig, lab.prescan, {}, DT)


def test_joint_velocities_central_differences():
    q = np.cumsum(np.ones((6, 5)), axis=0) * 0.01 + (np.arange(6)[:, None] * 0.1) ** 2
    v = np.asarray(joint_velocities(jnp.asarray(q), 0.1))
    np.testing.assert_allclose(v[1:-1], (q[2:] - q[:-2]) / 0.2, rtol=1e-5)
    np.testing.assert_allclose(v[0], (q[1] - q[0]) / 0.1, rtol=1e-5)


def test_free_motion_gives_zero_contact_force(made, rig):
    # the C engine with the objects far away: the finger moves freely under a control
    m = made.scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(rig.far_qpos)
    for k, a in enumerate(rig.qpos_adr):
        d.qpos[a] = made.joints[2, k]
    for k, a in enumerate(rig.dof_adr):
        d.qvel[a] = made.joint_vel[2, k]
    ctrl = np.array([0.5, -0.3, 0.2, 0.4, -0.6])
    d.ctrl[:] = ctrl
    mujoco.mj_forward(m, d)
    acc = np.zeros(6)
    mujoco.mj_objectAcceleration(m, d, mujoco.mjtObj.mjOBJ_BODY, made.scene.finger_body, acc, 0)
    mine = np.asarray(free_acceleration(rig, jnp.asarray(made.joints[2]),
                                        jnp.asarray(made.joint_vel[2]), jnp.asarray(ctrl)))
    np.testing.assert_allclose(mine, acc[3:] + np.array([0.0, 0.0, -9.81]), atol=1e-3)
    assert np.linalg.norm(mine) > 1.0  # the control accelerates the finger
    force = d.sensordata[made.scene.force_adr:made.scene.force_adr + 3]
    site = d.site_xmat[made.scene.finger_site].reshape(3, 3)
    fc = np.asarray(contact_force(jnp.asarray(force), jnp.asarray(site), jnp.asarray(mine),
                                  float(m.body_mass[made.scene.finger_body])))
    assert np.linalg.norm(fc) < 1e-3
    assert np.linalg.norm(force) > 0.3  # the sensor itself reads the finger's load


def test_compare_metrics_match_a_direct_computation(made, labels):
    from contactjax.perception.validate import compare

    _, pl = labels
    fr = made.frames
    flow_t = np.asarray(fr.flow_e_px_per_s)[None] * DT
    c = np.zeros((1, T), bool)
    truth = {"mask_m": np.asarray(fr.mask_m)[None], "mask_e": np.asarray(fr.mask_e)[None],
             "flow_e": flow_t, "xpos": made.obj_xpos[None], "xquat": made.obj_xquat[None],
             "contact": c, "contact_true": c, "contact_model": c, "contact_fd": ~c}
    out = compare(pl, truth, np.array([True]))
    me_t, me_p = truth["mask_e"], np.asarray(pl.mask_e)
    assert out["mask_iou"]["pooled"] == pytest.approx((me_t & me_p).sum() / (me_t | me_p).sum())
    epe = np.linalg.norm(np.asarray(pl.flow_e) - flow_t, axis=-1)[me_t].mean()
    assert out["flow_epe_px"] == pytest.approx(epe, rel=1e-5)
    x = made.obj_xpos
    moved = np.einsum("tij,tj->ti", np.asarray(pl.motion.rot[0], np.float64), x[:-1]) + \
        np.asarray(pl.motion.trans[0], np.float64)
    assert out["pose_mm"]["mean"] == pytest.approx(
        1000 * np.linalg.norm(moved - x[1:], axis=-1).mean(), rel=1e-4)
    assert out["contact_agree"] == {"contact": 1.0, "contact_model": 1.0, "contact_fd": 0.0}
    assert out["pairs"] == T - 1 and out["icp_status"]["converged"] == T - 1
    # issue 32: without a geometric contact (a recording's) nothing is scored against one
    none = compare(pl, {**truth, "contact_true": None}, np.array([True]))
    assert none["contact_agree"] == {"contact": "n/a", "contact_model": "n/a", "contact_fd": "n/a"}
    assert none["contact_rate"] == "n/a" and none["mask_iou"] == out["mask_iou"]
