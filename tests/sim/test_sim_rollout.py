"""Batched MJX rollouts: physics against analytic motion and MuJoCo's C engine, determinism,
batching, status flags, and the contact label."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import BLOWUP, FALL, OFF_TABLE, PENDULUM, UNTOUCHED, N, T, np_tree
from mujoco import mjx

from contactjax.config import SimConfig
from contactjax.sim import rollout as ro
from contactjax.sim.facts import scene_facts
from contactjax.sim.scene import FINGER_LENGTH, FINGER_MASS, FINGER_RADIUS


def test_shapes_and_time(traj, scene, cfg):
    m = scene.model
    assert traj.qpos.shape == (N, T, m.nq) and traj.qvel.shape == (N, T, m.nv)
    assert traj.ctrl.shape == (N, T, 5)
    assert traj.xpos.shape == (N, T, m.nbody, 3) and traj.xquat.shape == (N, T, m.nbody, 4)
    assert traj.lin_vel.shape == traj.ang_vel.shape == (N, T, m.nbody, 3)
    assert traj.geom_xmat.shape == (N, T, m.ngeom, 3, 3)
    assert traj.geom_size.shape == (N, m.ngeom, 3)
    assert traj.force.shape == traj.torque.shape == (N, T, 3)
    assert traj.touch.shape == traj.contact.shape == traj.contact_true.shape == (N, T)
    assert traj.contact.dtype == bool and traj.status.dtype == np.int32
    np.testing.assert_allclose(traj.time, np.arange(T) * cfg.timestep * cfg.frame_skip,
                               rtol=1e-6)
    assert np.all(np.abs(traj.ctrl) <= 1.0)


def test_randomized_sizes_are_per_trajectory(traj, params, scene):
    g = scene.object_geoms[0]
    sizes = np.asarray(traj.geom_size[:, g])
    np.testing.assert_allclose(sizes, params.obj_size[:, 0])
    lo, hi = scene.config.objects[0].size_range
    assert np.all((sizes >= lo) & (sizes <= hi)) and np.unique(sizes[:, 0]).size == N
    # objects start resting on the table: box centre at its half height
    z0 = np.asarray(traj.qpos[:, 0, scene.object_qpos_adr[0] + 2])
    np.testing.assert_allclose(z0, sizes[:, 2], rtol=1e-6)


def _c_replay(scene, params, i, ctrl, n_frames):
    """MuJoCo's C engine on trajectory i's model and controls; qpos/qvel at each frame."""
    m = ro.mj_model_for(scene, params, i)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(params.qpos0[i])
    d.qvel[:] = np.asarray(params.qvel0[i])
    qs, vs = [], []
    for t in range(n_frames):
        qs.append(d.qpos.copy())
        vs.append(d.qvel.copy())
        d.ctrl[:] = ctrl[t]
        for _ in range(scene.config.frame_skip):
            mujoco.mj_step(m, d)
    return np.array(qs), np.array(vs)


def _first_contact_row(traj):
    rows = np.nonzero(np.asarray(traj.contact_true).any(axis=1))[0]
    assert rows.size, "no trajectory with contact"
    return int(rows[0])


def test_mjx_matches_c_engine_short_horizon(traj, params, scene):
    """Same model, same controls: MJX and the C engine agree over the frames up to the first
    finger-object contact (after it, MJX's and C's contact points differ and the paths part)."""
    i = _first_contact_row(traj)
    first = int(np.argmax(np.asarray(traj.contact_true[i])))
    assert first >= 4
    q_c, v_c = _c_replay(scene, params, i, np.asarray(traj.ctrl[i], np.float64), first + 1)
    np.testing.assert_allclose(traj.qpos[i, :first + 1], q_c, atol=2e-3)
    np.testing.assert_allclose(traj.qvel[i, :first - 1], v_c[:first - 1], atol=2e-3)
    err_before = np.abs(np.asarray(traj.qpos[i, :first - 1]) - q_c[:first - 1]).max()
    assert err_before < 2e-4, err_before  # contact-free part: float32 round-off only


def test_kinematics_and_sensors_match_c_forward(traj, params, scene):
    """Body poses, body-frame velocities (mj_objectVelocity of mjOBJ_XBODY, the body frame, with
    flg_local=0), geom poses and sensors of a recorded frame equal MuJoCo's mj_forward at that
    frame's qpos, qvel and ctrl."""
    i = _first_contact_row(traj)
    m = ro.mj_model_for(scene, params, i)
    d = mujoco.MjData(m)
    for t in range(0, T, 7):
        d.qpos[:] = np.asarray(traj.qpos[i, t], np.float64)
        d.qvel[:] = np.asarray(traj.qvel[i, t], np.float64)
        d.ctrl[:] = np.asarray(traj.ctrl[i, t], np.float64)
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(traj.xpos[i, t], d.xpos, atol=1e-5)
        np.testing.assert_allclose(np.abs(np.sum(traj.xquat[i, t] * d.xquat, axis=1)), 1.0,
                                   atol=1e-5)
        np.testing.assert_allclose(traj.geom_xpos[i, t], d.geom_xpos, atol=1e-5)
        np.testing.assert_allclose(traj.geom_xmat[i, t].reshape(-1, 9), d.geom_xmat, atol=1e-5)
        vel = np.zeros(6)
        for b in range(m.nbody):
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, b, vel, 0)
            np.testing.assert_allclose(traj.ang_vel[i, t, b], vel[:3], atol=1e-4)
            np.testing.assert_allclose(traj.lin_vel[i, t, b], vel[3:], atol=1e-4)
        if not np.asarray(traj.contact_true[i, t]):
            np.testing.assert_allclose(traj.force[i, t], d.sensordata[0:3], atol=2e-3)
            np.testing.assert_allclose(traj.torque[i, t], d.sensordata[3:6], atol=2e-4)


def _c_contact_force_on_finger(m, d, finger_geom):
    """Net world-frame contact force on the finger geom from mj_contactForce."""
    f6 = np.zeros(6)
    total = np.zeros(3)
    for k in range(d.ncon):
        c = d.contact[k]
        if finger_geom not in (c.geom1, c.geom2):
            continue
        mujoco.mj_contactForce(m, d, k, f6)
        world = c.frame.reshape(3, 3).T @ f6[:3]  # force of geom1 on geom2
        total += world if c.geom2 == finger_geom else -world
    return total


def test_force_residual_is_the_contact_force(traj, params, scene):
    """The label's rule, F_c = m (a_c - g) - F_sensor, evaluated with MuJoCo's C functions
    (mj_objectAcceleration at the finger's centre of mass, the force sensor) equals the net
    contact force from mj_contactForce; MJX's residual agrees with it up to the difference
    between MJX's and C's contact points."""
    i = _first_contact_row(traj)
    m = ro.mj_model_for(scene, params, i)
    d = mujoco.MjData(m)
    acc = np.zeros(6)
    f = scene.finger_body
    errs = []
    for t in range(T):
        if not np.asarray(traj.contact_true[i, t]):
            continue
        d.qpos[:] = np.asarray(traj.qpos[i, t], np.float64)
        d.qvel[:] = np.asarray(traj.qvel[i, t], np.float64)
        d.ctrl[:] = np.asarray(traj.ctrl[i, t], np.float64)
        mujoco.mj_forward(m, d)
        total = _c_contact_force_on_finger(m, d, scene.finger_geom)
        mujoco.mj_objectAcceleration(m, d, mujoco.mjtObj.mjOBJ_BODY, f, acc, 0)  # at xipos
        sensor_world = d.site_xmat[scene.finger_site].reshape(3, 3) @ d.sensordata[0:3]
        residual_c = m.body_mass[f] * acc[3:] - sensor_world
        np.testing.assert_allclose(residual_c, total, atol=1e-6 * max(1.0, np.abs(total).max()))
        errs.append(np.linalg.norm(np.asarray(traj.force_residual[i, t]) - total)
                    / max(1.0, np.linalg.norm(total)))
    # MJX's and C's contact points differ (and so do impact forces, frame by frame): compare
    # the typical frame
    assert len(errs) >= 5
    print(f"\nMJX residual vs C contact force: median relative error {np.median(errs):.3f}")
    assert np.median(errs) < 0.3


def test_no_contact_residual_is_zero_baseline(traj):
    """Without contact the baseline m (a_c - g) cancels the sensor (the finger weighs ~0.5 N)."""
    free = ~np.asarray(traj.contact_true)
    res = np.linalg.norm(np.asarray(traj.force_residual), axis=-1)[free]
    raw = np.linalg.norm(np.asarray(traj.force), axis=-1)[free]
    assert np.median(raw) > 0.3 * FINGER_MASS * 9.81
    assert np.percentile(res, 99) < 0.05


def test_contact_label_agrees_with_true_contact(traj, cfg):
    agree = float(np.mean(np.asarray(traj.contact) == np.asarray(traj.contact_true)))
    touch = np.asarray(traj.touch) > cfg.touch_threshold
    agree_touch = float(np.mean(touch == np.asarray(traj.contact_true)))
    frac = float(np.mean(np.asarray(traj.contact_true)))
    print(f"\nlabel agreement force={agree:.4f} touch={agree_touch:.4f}; "
          f"finger-object contact in {frac:.3f} of {N * T} frames")
    assert agree >= 0.95
    assert agree_touch >= 0.95
    assert frac >= 0.25


def test_label_rules(traj, cfg):
    """The label stored in the rollout is the configured rule applied to the recorded signals;
    the touch rule is the alternative."""
    force = ro.contact_label(traj.force_residual, traj.touch, "force", cfg.contact_threshold,
                             cfg.touch_threshold)
    np.testing.assert_array_equal(force, traj.contact)
    touch = ro.contact_label(traj.force_residual, traj.touch, "touch", cfg.contact_threshold,
                             cfg.touch_threshold)
    np.testing.assert_array_equal(touch, np.asarray(traj.touch) > cfg.touch_threshold)
    assert np.mean(np.asarray(touch) == np.asarray(traj.contact_true)) >= 0.95
    with pytest.raises(ValueError, match="rule"):
        ro.contact_label(traj.force_residual, traj.touch, "vision", 0.1, 0.01)


def test_camera_sees_the_workspace(traj, scene):
    """Every frame's pusher, fingertip and object centres project inside the 64x64 image of the
    default camera (pinhole: fy = (H/2) / tan(fovy/2), camera looks along -z, y up)."""
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, scene.camera_name)
    rot, pos = d.cam_xmat[cam].reshape(3, 3), d.cam_xpos[cam]
    h = w = 64
    f = (h / 2) / np.tan(np.deg2rad(m.cam_fovy[cam]) / 2)
    tip = np.asarray(traj.geom_xpos[:, :, scene.finger_geom])  # capsule centre
    ok = np.asarray(traj.status) == 0
    pts = np.concatenate([np.asarray(traj.xpos[ok][:, :, [scene.pusher_body,
                                                          *scene.object_bodies]]),
                          tip[ok][:, :, None]], axis=2).reshape(-1, 3)
    local = (pts - pos) @ rot  # camera frame
    assert np.all(local[:, 2] < 0)  # in front of the camera
    u = w / 2 + f * local[:, 0] / -local[:, 2]
    v = h / 2 - f * local[:, 1] / -local[:, 2]
    assert np.all((u > 2) & (u < w - 2) & (v > 2) & (v < h - 2)), (u.min(), u.max(), v.min(),
                                                                    v.max())


def test_free_fall_follows_gravity(crafted, scene, cfg):
    """An object dropped from 0.5 m falls as MuJoCo's semi-implicit Euler integrates g t^2 / 2."""
    a = scene.object_qpos_adr[0]
    z = np.asarray(crafted.qpos[FALL, :, a + 2], np.float64)
    t = np.asarray(crafted.time, np.float64)
    h, g = cfg.timestep, 9.81
    n = np.round(t / h)
    airborne = 0.5 - g * t ** 2 / 2 > 0.05
    assert airborne.sum() >= 10
    # exact discrete solution of v += h g, z += h v  and the continuous one, within its O(h) bound
    np.testing.assert_allclose(z[airborne], (0.5 - g * h * h * n * (n + 1) / 2)[airborne],
                               atol=2e-5)
    assert np.all(np.abs(z - (0.5 - g * t ** 2 / 2))[airborne] <= g * h * t[airborne] / 2 + 2e-5)
    assert not np.asarray(crafted.contact_true[FALL]).any()


def test_pushed_object_moves_untouched_stays(traj, crafted, scene):
    """Objects the finger touches (>= 3 frames) move or turn; never-touched ones stay put."""
    a = scene.object_qpos_adr[0]
    q = np.asarray(traj.qpos[:, :, a:a + 7], np.float64)
    shift = np.linalg.norm(q[:, :, :2] - q[:, :1, :2], axis=-1).max(axis=1)
    turn = 2 * np.arccos(np.clip(np.abs(np.sum(q[:, :, 3:] * q[:, :1, 3:], axis=-1)), 0, 1))
    turn = turn.max(axis=1)
    n_contact = np.asarray(traj.contact_true).sum(axis=1)
    touched, never = n_contact >= 3, n_contact == 0
    assert touched.sum() >= 3 and never.sum() >= 1
    assert np.all((shift[touched] > 0.005) | (turn[touched] > 0.05)), (shift, turn)
    assert np.all(shift[never] < 5e-4) and np.all(turn[never] < 1e-2), (shift, turn)
    q = np.asarray(crafted.qpos[UNTOUCHED, :, a:a + 7])
    assert not np.asarray(crafted.contact_true[UNTOUCHED]).any()
    np.testing.assert_allclose(q - q[0], 0.0, atol=1e-3)


def test_finger_swings_like_a_pendulum(crafted, scene, cfg):
    """Zero control, finger released at 0.6 rad: it oscillates at about the compound pendulum's
    frequency sqrt(m g l / I_pivot) and decays slowly (small passive damping)."""
    th = np.asarray(crafted.qpos[PENDULUM, :, scene.finger_qpos_adr], np.float64)
    t = np.asarray(crafted.time, np.float64)
    assert np.all(np.abs(crafted.ctrl[PENDULUM]) == 0)
    crossings = np.nonzero(np.diff(np.sign(th)) != 0)[0]
    assert crossings.size >= 2
    # interpolated zero crossings -> half periods
    tz = t[crossings] - th[crossings] * (t[crossings + 1] - t[crossings]) / (
        th[crossings + 1] - th[crossings])
    period = 2 * np.mean(np.diff(tz))
    lc = FINGER_LENGTH / 2
    # capsule about the pivot: rod + end caps, close to m L^2 / 3 (plus the hinge armature)
    r, L = FINGER_RADIUS, FINGER_LENGTH
    i_pivot = FINGER_MASS * (L * L / 3 + r * r / 4) + 1e-4
    # the pendulum is large-amplitude (0.6 rad): K(sin(0.3)) correction ~ 1 + theta0^2/16
    want = 2 * np.pi * np.sqrt(i_pivot / (FINGER_MASS * 9.81 * lc)) * (1 + 0.6 ** 2 / 16)
    print(f"\npendulum period {period:.3f} s, rigid-pivot estimate {want:.3f} s")
    assert abs(period - want) < 0.15 * want
    assert np.abs(th).max() > 0.45  # barely damped


def test_status_flags(crafted):
    status = np.asarray(crafted.status)
    assert status[OFF_TABLE] & ro.STATUS_OFF_TABLE
    assert status[BLOWUP] & ro.STATUS_BLOWUP
    assert status[FALL] == ro.STATUS_OK and status[PENDULUM] == ro.STATUS_OK
    s = crafted.summary()
    assert s["total"] == N and s["off_table"] >= 1 and s["blowup"] >= 1
    with pytest.warns(RuntimeWarning, match="flagged"):
        ro.check_status(crafted, "warn")
    with pytest.raises(ValueError, match="flagged"):
        ro.check_status(crafted, "raise")
    ro.check_status(crafted, "ignore")


def test_same_key_identical_other_key_differs(traj, cfg):
    again = ro.simulate(jax.random.key(0), cfg, N, T, on_failure="ignore")
    for a, b in zip(np_tree(traj), np_tree(again), strict=True):
        np.testing.assert_array_equal(a, b)
    other = ro.simulate(jax.random.key(1), cfg, N, T, on_failure="ignore")
    assert not np.allclose(np.asarray(other.qpos), np.asarray(traj.qpos))


@pytest.mark.parametrize("row", [0, 5])
def test_batched_equals_one_by_one(traj, params, cfg, row):
    """Trajectory `row` run alone (tiled to the batch shape, so the same compiled program runs it)
    equals its row in the batched rollout: no cross-talk between batch members."""
    alone = jax.tree.map(lambda x: jnp.broadcast_to(x[row], x.shape), params)
    one = ro.rollout(cfg, alone, T)
    for a, b in zip(np_tree(traj), np_tree(one), strict=True):
        if a.ndim and a.shape[0] == N:
            np.testing.assert_allclose(a[row], b[0], atol=1e-6)


def test_model_for_invweights_match_setconst(params, scene):
    """Per-trajectory body/dof inverse weights equal mj_setConst on the C model."""
    st = scene_facts(scene)
    mx = mjx.put_model(scene.model)
    for i in (0, 3):
        p = jax.tree.map(lambda x, i=i: x[i], params)
        mi = ro.model_for(mx, st, p)
        mc = ro.mj_model_for(scene, params, i)
        np.testing.assert_allclose(mi.body_invweight0, mc.body_invweight0, rtol=1e-4)
        np.testing.assert_allclose(mi.dof_invweight0, mc.dof_invweight0, rtol=1e-4)
        np.testing.assert_allclose(mi.body_mass, mc.body_mass, rtol=1e-6)
        np.testing.assert_allclose(mi.geom_rbound, mc.geom_rbound, rtol=1e-5)


def test_simulate_rejects_bad_arguments(cfg):
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="n_traj"):
        ro.simulate(key, cfg, 0, T)
    with pytest.raises(ValueError, match="n_frames"):
        ro.simulate(key, cfg, 2, 1.5)
    with pytest.raises(ValueError, match="on_failure"):
        ro.simulate(key, cfg, 2, T, on_failure="drop")
    with pytest.raises(TypeError, match="SimConfig"):
        ro.simulate(key, {"timestep": 0.005}, 2, T)
    with pytest.raises(ValueError, match="contact_label"):
        SimConfig(contact_label="vision")
    with pytest.raises(ValueError, match="solver_iterations"):
        SimConfig(solver_iterations=0)
