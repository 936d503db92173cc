"""MJX rollouts of a compound T: per-trajectory scale, inertia and inverse weights against
MuJoCo's compiler and mj_setConst, kinematics and a pushed T against the C engine, a T at rest,
and the contact label over all of its parts."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from contactjax.config import SHAPES, ObjectConfig, SimConfig
from contactjax.sim import rollout as ro
from contactjax.sim import shapes
from contactjax.sim.facts import scene_facts
from contactjax.sim.scene import build_scene

N, T = 16, 40
REST = 7  # crafted rows: the T at rest, then scripted pushes from several lateral offsets
PUSHES = tuple(range(8, 16))


@pytest.fixture(scope="module")
def cfg():
    return SimConfig(objects=(ObjectConfig(kind="compound", shape="T"),))


@pytest.fixture(scope="module")
def scene(cfg):
    return build_scene(cfg)


def _craft(scene, p):
    """Row REST: zero controls (the springs centre the pusher, clear of the object). Rows
    PUSHES: the object at (0.02, 0) with yaw 0 (the T's bar faces +y), a noise-free scripted
    push from a pusher at x = -0.13, y from -0.03 to 0.04 m. Objects keep their sampled rest
    height, so this crafts a T batch and a box batch alike."""
    a = int(scene.object_qpos_adr[0])
    px, py, pz, pyaw = (int(i) for i in scene.pusher_qpos_adr)
    rows = np.array(PUSHES)
    plan = p.plan._replace(scripted=p.plan.scripted.at[REST].set(False).at[rows].set(True),
                           ou=p.plan.ou.at[REST].set(0.0), noise=p.plan.noise.at[rows].set(0.0),
                           overshoot=p.plan.overshoot.at[rows].set(0.04))
    q = p.qpos0
    starts = [(REST, (0.1, 0.1), (-0.15, -0.15))] + [
        (row, (0.02, 0.0), (-0.13, -0.03 + 0.01 * k)) for k, row in enumerate(PUSHES)]
    for row, obj_xy, pusher_xy in starts:
        q = q.at[row, a:a + 2].set(jnp.asarray(obj_xy))
        q = q.at[row, a + 3:a + 7].set(jnp.array([1.0, 0, 0, 0]))
        q = q.at[row, px].set(pusher_xy[0]).at[row, py].set(pusher_xy[1])
        q = q.at[row, pz].set(0.0).at[row, pyaw].set(0.0).at[row, scene.finger_qpos_adr].set(0.0)
    return p._replace(qpos0=q, plan=plan)


@pytest.fixture(scope="module")
def params(cfg, scene):
    return _craft(scene, ro.sample_batch(jax.random.key(0), cfg, N, T))


@pytest.fixture(scope="module")
def traj(cfg, params):
    return jax.block_until_ready(ro.rollout(cfg, params, T))


def _mujoco_t(scale, mass):
    """MuJoCo's compile of a free T of this scale and mass (geoms with mass by volume)."""
    parts = tuple(shapes.part_from_config(p) for p in SHAPES["T"])
    vols = [shapes.primitive_volume(p.kind, p.size * scale) for p in parts]
    geoms = "".join(
        f'<geom type="box" size="{" ".join(map(str, scale * p.size))}" '
        f'pos="{" ".join(map(str, scale * p.pos))}" mass="{mass * v / sum(vols)}"/>'
        for p, v in zip(parts, vols, strict=True))
    m = mujoco.MjModel.from_xml_string(
        f"<mujoco><worldbody><body><freejoint/>{geoms}</body></worldbody></mujoco>")
    return m.body_inertia[1], m.body_iquat[1]


def test_scale_keeps_the_layout_and_inertia_matches_mujoco(traj, params, scene, cfg):
    body = scene.object_compound[0]
    s = np.asarray(params.obj_size[:, 0, 0], np.float64)
    lo, hi = cfg.objects[0].size_range
    assert np.all((s >= lo) & (s <= hi)) and np.unique(s).size == N
    sizes = np.asarray(traj.geom_size)[:, list(body.geoms)]
    np.testing.assert_allclose(sizes, s[:, None, None] * body.size[None], rtol=1e-6)
    # the parts keep their layout: their centres stay s * |pos_0 - pos_1| apart in every frame
    xp = np.asarray(traj.geom_xpos)[:, :, list(body.geoms)]
    gap = np.linalg.norm(xp[:, :, 0] - xp[:, :, 1], axis=-1)
    want = s * np.linalg.norm(body.pos[0] - body.pos[1])
    np.testing.assert_allclose(gap, np.broadcast_to(want[:, None], gap.shape), rtol=1e-5)
    for i in (0, 7):
        m = float(params.obj_mass[i, 0])
        want, iquat = _mujoco_t(s[i], m)
        ours = np.asarray(params.obj_inertia[i, 0], np.float64)
        np.testing.assert_allclose(np.sort(ours), np.sort(want), rtol=2e-5)
        # about the same axes: the compiled scene's body_iquat
        r_ours = shapes.quat_to_mat(scene.model.body_iquat[scene.object_bodies[0]])
        r_want = shapes.quat_to_mat(iquat)
        np.testing.assert_allclose(r_ours @ np.diag(ours) @ r_ours.T,
                                   r_want @ np.diag(want) @ r_want.T, atol=2e-5 * want.max())


def test_invweights_and_geoms_match_setconst(params, scene):
    """model_for (MJX, per trajectory) against mj_setConst on the C model of the same draw."""
    st = scene_facts(scene)
    mx = mjx.put_model(scene.model)
    body = scene.object_compound[0]
    for i in (0, 3):
        p = jax.tree.map(lambda x, i=i: x[i], params)
        mi = ro.model_for(mx, st, p)
        mc = ro.mj_model_for(scene, params, i)
        np.testing.assert_allclose(mi.body_invweight0, mc.body_invweight0, rtol=1e-4)
        np.testing.assert_allclose(mi.dof_invweight0, mc.dof_invweight0, rtol=1e-4)
        np.testing.assert_allclose(mi.geom_pos, mc.geom_pos, atol=1e-7)
        np.testing.assert_allclose(mi.geom_size, mc.geom_size, rtol=1e-6)
        np.testing.assert_allclose(mi.geom_rbound, mc.geom_rbound, rtol=1e-5)
        np.testing.assert_allclose(mi.geom_friction[list(body.geoms), 0], p.obj_friction[0],
                                   rtol=1e-6)


def test_kinematics_match_c_forward(traj, params, scene):
    """Recorded part poses (geom_pos scaled per trajectory) equal mj_forward of the C model."""
    for i in (2, PUSHES[0]):
        m = ro.mj_model_for(scene, params, i)
        d = mujoco.MjData(m)
        for t in range(0, T, 9):
            d.qpos[:] = np.asarray(traj.qpos[i, t], np.float64)
            d.qvel[:] = np.asarray(traj.qvel[i, t], np.float64)
            mujoco.mj_forward(m, d)
            np.testing.assert_allclose(traj.geom_xpos[i, t], d.geom_xpos, atol=1e-5)
            np.testing.assert_allclose(traj.geom_xmat[i, t].reshape(-1, 9), d.geom_xmat,
                                       atol=1e-5)
            np.testing.assert_allclose(traj.xpos[i, t], d.xpos, atol=1e-5)


def test_t_at_rest_stays_at_rest(traj, scene):
    a = scene.object_qpos_adr[0]
    q = np.asarray(traj.qpos[REST, :, a:a + 7])
    assert traj.status[REST] == ro.STATUS_OK and not np.asarray(traj.contact_true[REST]).any()
    # the soft contacts settle into their equilibrium penetration (< 0.5 mm), then nothing moves
    np.testing.assert_allclose(q - q[0], 0.0, atol=5e-4)
    np.testing.assert_allclose(q[5:] - q[5], 0.0, atol=2e-5)
    v = np.asarray(traj.qvel[REST, 5:, scene.object_dof_adr[0]:][:, :6])
    assert np.abs(v).max() < 2e-3


def _c_replay(scene, params, i, ctrl):
    """qpos [T, nq] of MuJoCo's C engine on trajectory i's model and controls, and the first
    frame whose state a finger-object contact (at any physics step) has touched."""
    m = ro.mj_model_for(scene, params, i)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(params.qpos0[i])
    d.qvel[:] = np.asarray(params.qvel0[i])
    objects = set(np.flatnonzero(scene.geoms.object_index >= 0).tolist())
    qs, touched = [], T
    for t in range(T):
        qs.append(d.qpos.copy())
        d.ctrl[:] = ctrl[t]
        for _ in range(scene.config.frame_skip):
            mujoco.mj_step(m, d)
            if any(scene.finger_geom in (c.geom1, c.geom2) and {c.geom1, c.geom2} & objects
                   and c.dist < 0 for c in d.contact[:d.ncon]):
                touched = min(touched, t + 1)
    return np.array(qs), touched


def _yaw(q):
    return 2 * np.arctan2(q[..., 3], q[..., 0])


def _divergence(scene, params, traj):
    """Per push row: (metres moved, max |xy| MJX - C over the push, max yaw difference in deg,
    max |qpos| difference over the frames before any finger-object contact)."""
    a = scene.object_qpos_adr[0]
    out = []
    for row in PUSHES:
        q = np.asarray(traj.qpos[row], np.float64)
        q_c, first = _c_replay(scene, params, row, np.asarray(traj.ctrl[row], np.float64))
        assert 3 <= first <= int(np.argmax(np.asarray(traj.contact_true[row]))) + 1
        moved = np.linalg.norm(q[-1, a:a + 2] - q[0, a:a + 2])
        pos = np.linalg.norm(q[:, a:a + 2] - q_c[:, a:a + 2], axis=-1).max()
        dyaw = _yaw(q[:, a + 3:a + 7]) - _yaw(q_c[:, a + 3:a + 7])
        yaw = np.degrees(np.abs(np.angle(np.exp(1j * dyaw)))).max()
        out.append((moved, pos, yaw, np.abs(q[:first] - q_c[:first]).max()))
    return np.array(out)


def test_pushed_t_follows_the_c_engine(traj, params, scene):
    """Eight scripted pushes replayed by MuJoCo's C engine with the same model, state and
    controls: the same path (round-off) up to the first contact; after it MJX's and C's contact
    points differ and the paths part, for the T no more than for the box under the same pushes
    (same draws of sizes and masses), within a centimetre over the 1 s push."""
    box_cfg = SimConfig()
    box_scene = build_scene(box_cfg)
    box_params = _craft(box_scene, ro.sample_batch(jax.random.key(0), box_cfg, N, T))
    box_traj = ro.rollout(box_cfg, box_params, T)
    t_div = _divergence(scene, params, traj)
    box_div = _divergence(box_scene, box_params, box_traj)
    for name, d in (("T", t_div), ("box", box_div)):
        print(f"\npushed {name}: moved {np.median(d[:, 0]) * 100:.1f} cm (median of 8); MJX vs C "
              f"max position error median {np.median(d[:, 1]) * 1000:.2f} mm, worst "
              f"{d[:, 1].max() * 1000:.1f} mm; yaw median {np.median(d[:, 2]):.2f} deg")
    assert np.all(np.asarray(traj.contact_true)[list(PUSHES)].sum(axis=1) >= 10)
    assert t_div[:, 3].max() < 2e-4  # contact-free: float32 round-off only
    assert np.median(t_div[:, 0]) > 0.01  # pushed, not grazed
    assert np.median(t_div[:, 1]) <= np.median(box_div[:, 1])
    assert np.median(t_div[:, 2]) <= max(np.median(box_div[:, 2]), 2.0)
    assert np.median(t_div[:, 1]) < 0.01


def test_contact_over_all_parts(traj, params, scene):
    """contact_true counts the finger touching any part: it equals C MuJoCo's finger-object
    contacts at the recorded states, and touches of the stem (part 1) alone are among them."""
    body = scene.object_compound[0]
    agree, stem_only = [], 0
    for i in range(N):
        m = ro.mj_model_for(scene, params, i)
        d = mujoco.MjData(m)
        for t in range(T):
            d.qpos[:] = np.asarray(traj.qpos[i, t], np.float64)
            d.qvel[:] = np.asarray(traj.qvel[i, t], np.float64)
            mujoco.mj_forward(m, d)
            touched = {int(c.geom1 + c.geom2 - scene.finger_geom) for c in d.contact[:d.ncon]
                       if scene.finger_geom in (c.geom1, c.geom2) and c.dist < 0}
            touched &= set(body.geoms)
            agree.append(bool(touched) == bool(traj.contact_true[i, t]))
            stem_only += touched == {body.geoms[1]} and bool(traj.contact_true[i, t])
    print(f"\nT: contact_true agrees with C contacts on {np.mean(agree):.3f} of frames; "
          f"{stem_only} stem-only contacts; label agreement "
          f"{np.mean(np.asarray(traj.contact) == np.asarray(traj.contact_true)):.3f}, contact "
          f"fraction {np.mean(np.asarray(traj.contact_true)):.3f}")
    assert np.mean(agree) >= 0.97 and stem_only >= 1
    assert np.mean(np.asarray(traj.contact) == np.asarray(traj.contact_true)) >= 0.95
    ok = np.asarray(traj.status) == ro.STATUS_OK
    assert ok.all(), traj.summary()
