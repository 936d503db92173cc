"""Batched MJX rollouts of the pusher scene: randomized trajectories, sensors, contact labels.

`simulate(key, config, n_traj, n_frames)` samples per-trajectory object sizes, masses, frictions,
initial poses and control plans, then runs `jit(vmap(lax.scan(...)))` on the default device:
physics at 1 / timestep Hz, one recorded frame every `frame_skip` steps, controls held in between.

Timing convention: frame t records the state (qpos_t, qvel_t) and every quantity derived from it
(body poses and velocities, geom poses, contacts, sensors) together with the control ctrl_t that is
applied from frame t to t + 1. Acceleration-stage sensors (force, torque, touch) therefore
describe the state at frame t under ctrl_t. This is what MuJoCo's `mj_step` computes in its
forward pass before integrating, so no extra `forward` call is needed: the state is saved before
the first physics step of each frame and the derived fields are read from that step's output.

Contact label (`contact`): the proposal's force/torque rule. The finger's force sensor measures
the force F_s its parent exerts on it. Newton's law for the finger, m (a_c - g) = F_s + F_c,
gives the contact force F_c = m (a_c - g) - F_s, where the no-contact baseline m (a_c - g) follows
from the finger's own kinematics (its centre-of-mass acceleration a_c, as a real robot would get
from its encoders, and its known mass). The label is |F_c| > SimConfig.contact_threshold, or with
`contact_label="touch"` the fingertip touch sensor > touch_threshold.

Divergence: each trajectory gets `status` bit flags (STATUS_NAN, STATUS_BLOWUP,
STATUS_OFF_TABLE); `simulate` returns every trajectory (none is dropped) and warns with the counts
of flagged ones (`on_failure="raise"` raises instead); `Trajectories.summary()` gives the counts.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from contactjax._types import Array, PRNGKey
from contactjax.config import SimConfig
from contactjax.sim import controls
from contactjax.sim.facts import SceneFacts, scene_facts
from contactjax.sim.scene import XY_REACH, Scene, build_scene
from contactjax.sim.shapes import primitive_inertia

STATUS_OK = 0
STATUS_NAN = 1  # a non-finite qpos/qvel
STATUS_BLOWUP = 2  # |qvel| above BLOWUP_QVEL
STATUS_OFF_TABLE = 4  # an object left the workspace disc or fell below the table
STATUS_FLAGS = {"nan": STATUS_NAN, "blowup": STATUS_BLOWUP, "off_table": STATUS_OFF_TABLE}
BLOWUP_QVEL = 100.0  # m/s or rad/s: far beyond anything the actuators can produce
FALL_Z = -0.05  # an object centre below this (m) has left the table

# pusher start: on a ring around the origin, at the best of a few candidate angles (most clearance
# from the objects)
PUSHER_RING = (0.12, 0.18)
PUSHER_CANDIDATES = 8
FINGER_START = 0.3  # rad, initial finger angle drawn from [-FINGER_START, FINGER_START]


class TrajParams(NamedTuple):
    """Per-trajectory randomization (one trajectory; batch axes lead when batched).

    Fields:
      obj_size: [n_obj, 3] geom_size of each object (box half sizes; sphere (r, 0, 0); capsule
        (r, half_len, 0); mesh: nominal, fixed; compound: (s, 0, 0), the scale of its layout).
      obj_mass: [n_obj] kg; obj_inertia: [n_obj, 3] principal inertia (body inertial frame).
      obj_friction: [n_obj] sliding friction coefficient.
      qpos0: [nq] initial position; qvel0: [nv] initial velocity.
      plan: the ControlPlan.
    """

    obj_size: Array
    obj_mass: Array
    obj_inertia: Array
    obj_friction: Array
    qpos0: Array
    qvel0: Array
    plan: controls.ControlPlan


class Trajectories(NamedTuple):
    """Simulated trajectories, N trajectories by T frames (see the module docstring for timing).

    Fields:
      time: [T] seconds since the start.
      qpos: [N, T, nq]; qvel: [N, T, nv]; ctrl: [N, T, 5] (applied from frame t to t + 1).
      xpos: [N, T, nbody, 3], xquat: [N, T, nbody, 4] world pose of each body frame (wxyz).
      lin_vel: [N, T, nbody, 3] world linear velocity of each body frame's origin; ang_vel:
        [N, T, nbody, 3] world angular velocity; a point p of a body moves with
        lin_vel + ang_vel x (p - xpos).
      geom_xpos: [N, T, ngeom, 3], geom_xmat: [N, T, ngeom, 3, 3] world geom poses.
      geom_size: [N, ngeom, 3] per-trajectory geom sizes.
      force: [N, T, 3], torque: [N, T, 3] finger force/torque sensor (site frame); touch: [N, T].
      force_residual: [N, T, 3] contact force on the finger, world frame (sensor minus baseline).
      contact_true: [N, T] bool, finger-object contact in MJX's contact list.
      contact: [N, T] bool, the label (SimConfig.contact_label rule).
      status: [N] int32 bit flags STATUS_*.
    """

    time: Array
    qpos: Array
    qvel: Array
    ctrl: Array
    xpos: Array
    xquat: Array
    lin_vel: Array
    ang_vel: Array
    geom_xpos: Array
    geom_xmat: Array
    geom_size: Array
    force: Array
    torque: Array
    touch: Array
    force_residual: Array
    contact_true: Array
    contact: Array
    status: Array

    def summary(self) -> dict[str, int]:
        """Counts of trajectories: total, ok, and per status flag."""
        status = np.asarray(self.status)
        out = {"total": int(status.size), "ok": int((status == STATUS_OK).sum())}
        for name, bit in STATUS_FLAGS.items():
            out[name] = int(((status & bit) != 0).sum())
        return out


# ---------------------------------------------------------------------------- randomization


def _geom_inertia(kind: str, size: Array, mass: Array, unit_inertia) -> Array:
    """[3] principal inertia of a solid primitive of this size and mass (its geom frame), or of
    a mesh (`unit_inertia`: per unit mass) or a compound (per unit mass at scale 1, size[0] = s)
    about its body's principal axes."""
    if kind == "compound":
        return mass * size[0] ** 2 * jnp.asarray(unit_inertia)
    if kind == "mesh":
        return mass * jnp.asarray(unit_inertia)
    return primitive_inertia(kind, size, mass, jnp)


def _rbound(kind: str, size: Array, nominal: Array) -> Array:
    """Bounding radius of the object (a compound: `nominal` is its radius at scale 1)."""
    if kind == "box":
        return jnp.linalg.norm(size)
    if kind == "sphere":
        return size[0]
    if kind == "capsule":
        return size[0] + size[1]
    if kind == "compound":
        return size[0] * nominal
    return nominal


def _sample_size(key, kind, lo_hi, aspect, nominal):
    lo, hi = lo_hi
    if kind == "box":
        return jax.random.uniform(key, (3,), minval=lo, maxval=hi)
    if kind == "sphere":
        return jnp.stack([jax.random.uniform(key, (), minval=lo, maxval=hi), 0.0, 0.0])
    if kind == "capsule":
        k1, k2 = jax.random.split(key)
        r = jax.random.uniform(k1, (), minval=lo, maxval=hi)
        h = jax.random.uniform(k2, (), minval=lo * aspect, maxval=hi * aspect)
        return jnp.stack([r, h, 0.0])
    if kind == "compound":  # one uniform scale for the whole layout
        return jnp.stack([jax.random.uniform(key, (), minval=lo, maxval=hi), 0.0, 0.0])
    return jnp.asarray(nominal, jnp.float32)


def _rest_height(kind: str, size: Array, rest_z: float) -> Array:
    if kind == "box":
        return size[2]
    if kind in ("sphere", "capsule"):  # the capsule lies on its side
        return size[0]
    if kind == "compound":  # rest_z: the centre of mass's height at scale 1
        return size[0] * rest_z
    return jnp.asarray(rest_z)


def sample_params(key: PRNGKey, scene: Scene, n_frames: int) -> TrajParams:
    """Samples one trajectory's randomization (use `jax.vmap` over keys for a batch).

    Objects: size, mass, friction, xy and yaw uniform within their ObjectConfig ranges, resting on
    the table; with several objects the x range is split into equal bins, one object per bin, so
    they do not overlap. Pusher: on a ring around the origin at the candidate angle farthest from
    every object, random yaw and finger angle, at rest.

    Args:
      key: PRNG key.
      scene: the Scene (static).
      n_frames: T, length of the control plan.

    Returns:
      TrajParams of one trajectory.
    """
    st = scene_facts(scene)
    return _sample_params(key, st, jnp.asarray(scene.model.qpos0, jnp.float32),
                          jnp.asarray(scene.model.geom_size, jnp.float32), n_frames)


def _sample_params(key, st: SceneFacts, qpos_ref, geom_size_ref, n_frames) -> TrajParams:
    n_obj = len(st.kinds)
    keys = jax.random.split(key, 4 + n_obj)
    k_plan, k_ring, k_angle, k_pose = keys[:4]
    sizes, masses, inertias, frictions, xys, rb = [], [], [], [], [], []
    qpos = qpos_ref
    for i in range(n_obj):
        ks = jax.random.split(keys[4 + i], 5)
        kind = st.kinds[i]
        size = _sample_size(ks[0], kind, st.size_ranges[i], st.capsule_aspect[i],
                            geom_size_ref[st.object_geoms[i]])
        mass = jax.random.uniform(ks[1], (), minval=st.mass_ranges[i][0],
                                  maxval=st.mass_ranges[i][1])
        comp = st.compound[i]
        inertia_geom = _geom_inertia(kind, size, mass, st.mesh_inertia[i] if comp is None
                                     else comp.inertia)
        inertia = (inertia_geom[jnp.asarray(st.inertia_perm[i])]
                   if kind not in ("mesh", "compound") else inertia_geom)
        fr = jax.random.uniform(ks[2], (), minval=st.friction_ranges[i][0],
                                maxval=st.friction_ranges[i][1])
        lo, hi = st.xy_ranges[i]
        width = (hi - lo) / n_obj
        x = jax.random.uniform(ks[3], (), minval=lo + i * width, maxval=lo + (i + 1) * width)
        y = jax.random.uniform(jax.random.fold_in(ks[3], 1), (), minval=lo, maxval=hi)
        yaw = jax.random.uniform(ks[4], (), minval=st.yaw_ranges[i][0],
                                 maxval=st.yaw_ranges[i][1])
        z = _rest_height(kind, size, st.rest_z[i] if comp is None else comp.rest_z)
        a = st.object_qpos_adr[i]
        qpos = qpos.at[a:a + 7].set(jnp.stack(
            [x, y, z, jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)]))
        sizes.append(size)
        masses.append(mass)
        inertias.append(inertia)
        frictions.append(fr)
        xys.append(jnp.stack([x, y]))
        rb.append(_rbound(kind, size, 0.05 if comp is None else comp.radius))
    # pusher start: best clearance among candidate angles on the ring
    radius = jax.random.uniform(k_ring, (), minval=PUSHER_RING[0], maxval=PUSHER_RING[1])
    phi = jax.random.uniform(k_angle, (PUSHER_CANDIDATES,), minval=-jnp.pi, maxval=jnp.pi)
    cand = radius * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)  # [C, 2]
    obj_xy, obj_rb = jnp.stack(xys), jnp.stack(rb)
    clearance = jnp.min(jnp.linalg.norm(cand[:, None] - obj_xy[None], axis=-1) - obj_rb[None],
                        axis=1)
    start = cand[jnp.argmax(clearance)]
    k_yaw, k_fing = jax.random.split(k_pose)
    px, py, pz, pyaw = st.pusher_qpos_adr
    qpos = qpos.at[px].set(start[0]).at[py].set(start[1]).at[pz].set(0.0)
    qpos = qpos.at[pyaw].set(jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi))
    qpos = qpos.at[st.finger_qpos_adr].set(
        jax.random.uniform(k_fing, (), minval=-FINGER_START, maxval=FINGER_START))
    plan = controls.sample_plan(k_plan, st.control, n_frames, st.frame_dt, n_obj)
    return TrajParams(
        obj_size=jnp.stack(sizes).astype(jnp.float32),
        obj_mass=jnp.stack(masses).astype(jnp.float32),
        obj_inertia=jnp.stack(inertias).astype(jnp.float32),
        obj_friction=jnp.stack(frictions).astype(jnp.float32),
        qpos0=qpos.astype(jnp.float32),
        qvel0=jnp.zeros(st.nv, jnp.float32),
        plan=plan,
    )


def _invweights(st: SceneFacts, i: int, mass: Array, inertia: Array) -> tuple[Array, Array]:
    """(translational, rotational) inverse weights of free object i, as mj_setConst computes them.

    A free body whose centre of mass is its frame origin has a block-diagonal mass matrix
    diag(m I, R diag(I) R^T), so mean(diag M^-1) is 1/m over the translations and mean(1/I) over
    the rotations. A mesh keeps its shape (fixed scale), so its values scale with 1/m.
    """
    if st.kinds[i] == "mesh":
        t, r = st.mesh_invweight[i]
        return t / mass, r / mass
    return 1.0 / mass, jnp.mean(1.0 / inertia)


def _compound_geoms(mx: mjx.Model, st: SceneFacts, p: TrajParams) -> dict:
    """geom_size / geom_pos / geom_rbound / geom_friction of mx with every compound object's
    parts at its scale s = obj_size[i, 0] (parts of fixed scale keep their nominal geometry)."""
    size, pos, rbound, friction = mx.geom_size, mx.geom_pos, mx.geom_rbound, mx.geom_friction
    for i, c in enumerate(st.compound):
        if c is None:
            continue
        s = p.obj_size[i, 0]
        friction = friction.at[np.asarray(c.geoms), 0].set(p.obj_friction[i])
        if not c.scalable:
            continue
        if c.resized:
            size = size.at[np.asarray(c.resized)].set(s * jnp.asarray(c.resized_size))
        pos = pos.at[np.asarray(c.geoms)].set(s * jnp.asarray(c.pos))
        rbound = rbound.at[np.asarray(c.geoms)].set(s * jnp.asarray(c.rbound))
    return dict(geom_size=size, geom_pos=pos, geom_rbound=rbound, geom_friction=friction)


def object_geometry(mx: mjx.Model, st: SceneFacts, p: TrajParams) -> dict[str, Array]:
    """The geoms of one trajectory's draw: what `model_for` writes into its MJX model.

    A single-geom object's geom has size obj_size[i]; a compound object's parts are its
    `CompoundLayout` at scale s = obj_size[i, 0] (a layout with a mesh part keeps its nominal
    geometry); every object geom gets friction obj_friction[i]. Object i's geoms are
    `st.part_geoms(i)`, posed in its body frame by geom_pos and mx.geom_quat (which no draw
    changes). Works on one trajectory (`jax.vmap` it over a batch).

    Returns:
      {"geom_size": [ngeom, 3], "geom_pos": [ngeom, 3], "geom_rbound": [ngeom],
       "geom_friction": [ngeom, 3]}: mx's arrays with the object geoms replaced.
    """
    out = _compound_geoms(mx, st, p)
    # single-geom objects: one geom each, sized by obj_size
    single = [i for i, c in enumerate(st.compound) if c is None]
    g = np.asarray([st.object_geoms[i] for i in single], np.int64)
    rbound_nominal = out["geom_rbound"][g]
    rbound = jnp.stack([_rbound(st.kinds[i], p.obj_size[i], rbound_nominal[k])
                        for k, i in enumerate(single)]) if single else rbound_nominal
    idx = np.asarray(single, np.int64)
    every = len(single) == len(st.kinds)
    single_size = p.obj_size if every else p.obj_size[idx]
    single_fr = p.obj_friction if every else p.obj_friction[idx]
    out["geom_size"] = out["geom_size"].at[g].set(single_size)
    out["geom_rbound"] = out["geom_rbound"].at[g].set(rbound)
    out["geom_friction"] = out["geom_friction"].at[g, 0].set(single_fr)
    return out


def model_for(mx: mjx.Model, st: SceneFacts, p: TrajParams) -> mjx.Model:
    """The MJX model of one trajectory: the object fields of `mx` replaced by `p`'s values
    (masses, inertias, inverse weights, and the geoms of `object_geometry`)."""
    b = np.asarray(st.object_bodies)
    iw = [_invweights(st, i, p.obj_mass[i], p.obj_inertia[i]) for i in range(len(st.kinds))]
    body_iw = jnp.stack([jnp.stack([t, r]) for t, r in iw])
    dof_iw = mx.dof_invweight0
    for i, (t, r) in enumerate(iw):
        a = st.object_dof_adr[i]
        dof_iw = dof_iw.at[a:a + 3].set(t).at[a + 3:a + 6].set(r)
    body_mass = mx.body_mass.at[b].set(p.obj_mass)
    subtree = mx.body_subtreemass.at[b].set(p.obj_mass)
    subtree = subtree.at[0].set(jnp.sum(body_mass))
    return mx.replace(
        body_mass=body_mass,
        body_subtreemass=subtree,
        body_inertia=mx.body_inertia.at[b].set(p.obj_inertia),
        body_invweight0=mx.body_invweight0.at[b].set(body_iw),
        dof_invweight0=dof_iw,
        **object_geometry(mx, st, p),
    )


def mj_model_for(scene: Scene, params: TrajParams, index: int | None = None) -> mujoco.MjModel:
    """A C MjModel with one trajectory's randomization written in (mj_setConst recomputed).

    For the C engine (tests, `mujoco.rollout` benchmarks). `params` is one trajectory's
    TrajParams, or a batch with `index` selecting one.
    """
    p = jax.tree.map(lambda x: np.asarray(x if index is None else x[index], np.float64), params)
    m = mujoco.MjModel.from_xml_string(scene.xml)
    m.body_pos[:] = scene.model.body_pos
    m.qpos0[:] = scene.model.qpos0
    for i in range(scene.n_objects):
        b, g = scene.object_bodies[i], scene.object_geoms[i]
        m.body_mass[b] = p.obj_mass[i]
        m.body_inertia[b] = p.obj_inertia[i]
        body = scene.object_compound[i]
        if body is not None:
            _resize_compound(m, body, p.obj_size[i, 0], p.obj_friction[i])
            continue
        m.geom_size[g] = p.obj_size[i]
        m.geom_friction[g, 0] = p.obj_friction[i]
        kind = scene.config.objects[i].kind
        if kind != "mesh":
            m.geom_rbound[g] = float(_rbound(kind, jnp.asarray(p.obj_size[i]), 0.0))
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


def _resize_compound(m: mujoco.MjModel, body, s: float, friction: float) -> None:
    """Writes a compound object's parts at scale s into the C model (as `model_for` does)."""
    g = np.asarray(body.geoms)
    m.geom_friction[g, 0] = friction
    if not body.scalable:
        return
    m.geom_pos[g] = s * body.pos
    m.geom_rbound[g] = s * body.rbound
    for k, gk in enumerate(g):
        if body.kinds[k] != "mesh":
            m.geom_size[gk] = s * body.size[k]


# ---------------------------------------------------------------------------- the rollout


def contact_label(force_residual: Array, touch: Array, rule: str, contact_threshold: float,
                  touch_threshold: float) -> Array:
    """The contact label c of one or many frames.

    Args:
      force_residual: [..., 3] finger contact force estimate F_c = m (a_c - g) - F_sensor (N).
      touch: [...] fingertip touch-sensor reading (N).
      rule: "force" (|F_c| > contact_threshold, the proposal's F/T rule) or "touch"
        (touch > touch_threshold).

    Returns:
      [...] bool.

    Raises:
      ValueError: unknown rule.
    """
    if rule == "force":
        return jnp.linalg.norm(force_residual, axis=-1) > contact_threshold
    if rule == "touch":
        return touch > touch_threshold
    raise ValueError(f"rule={rule!r} is invalid; expected 'force' or 'touch'")


def body_velocities(d, root_ids: np.ndarray) -> tuple[Array, Array]:
    """(lin_vel, ang_vel): [nbody, 3] world velocity of each body frame's origin and world
    angular velocity, from MJX's com-based cvel (needs d.cvel and d.subtree_com)."""
    c0 = d.subtree_com[root_ids]  # [nbody, 3] reference point of cvel
    w = d.cvel[:, :3]
    return d.cvel[:, 3:] + jnp.cross(w, d.xpos - c0), w


def frame_kinematics(m_i: mjx.Model, d: mjx.Data, root_ids: np.ndarray) -> dict:
    """Poses and velocities of state d (what a frame's record holds, without sensors): xpos,
    xquat, lin_vel, ang_vel [nbody, 3|4], geom_xpos [ngeom, 3], geom_xmat [ngeom, 3, 3].

    Position and velocity stages only (no constraint solve), for rendering a state that no
    step has passed through yet (the last state of an env step).
    """
    d = mjx.com_vel(m_i, mjx.com_pos(m_i, mjx.kinematics(m_i, d)))
    lin_vel, ang_vel = body_velocities(d, root_ids)
    return dict(xpos=d.xpos, xquat=d.xquat, lin_vel=lin_vel, ang_vel=ang_vel,
                geom_xpos=d.geom_xpos, geom_xmat=d.geom_xmat)


def _record(st: SceneFacts, root_ids: np.ndarray, d_pre, d_fwd, u) -> dict:
    """Frame fields from the pre-step state `d_pre` and the forward pass `d_fwd` at that state."""
    c0 = d_fwd.subtree_com[root_ids]  # [nbody, 3] reference point of cvel / cacc
    lin_vel, w = body_velocities(d_fwd, root_ids)
    # finger: acceleration of its centre of mass (gravity included, as MuJoCo's cacc starts from
    # -g at the world), a_c = a_ref + alpha x (p - c0) + w x v_p (mj_objectAcceleration)
    f = st.finger_body
    p = d_fwd.xipos[f]
    cacc = d_fwd._impl.cacc
    alpha, a_ref = cacc[f, :3], cacc[f, 3:]
    v_p = d_fwd.cvel[f, 3:] + jnp.cross(w[f], p - c0[f])
    a_c = a_ref + jnp.cross(alpha, p - c0[f]) + jnp.cross(w[f], v_p)
    force = d_fwd.sensordata[st.force_adr:st.force_adr + 3]
    torque = d_fwd.sensordata[st.torque_adr:st.torque_adr + 3]
    touch = d_fwd.sensordata[st.touch_adr]
    force_world = d_fwd.site_xmat[st.finger_site] @ force
    residual = st.finger_mass * a_c - force_world
    con = d_fwd._impl.contact
    gg = con.geom
    obj = jnp.asarray(st.object_all_geoms)
    is_f0 = (gg[:, 0] == st.finger_geom) & jnp.isin(gg[:, 1], obj)
    is_f1 = (gg[:, 1] == st.finger_geom) & jnp.isin(gg[:, 0], obj)
    active = con.dist < con.includemargin
    contact_true = jnp.any((is_f0 | is_f1) & active)
    label = contact_label(residual, touch, st.contact_label, st.contact_threshold,
                          st.touch_threshold)
    return dict(
        qpos=d_pre.qpos, qvel=d_pre.qvel, ctrl=u,
        xpos=d_fwd.xpos, xquat=d_fwd.xquat, lin_vel=lin_vel, ang_vel=w,
        geom_xpos=d_fwd.geom_xpos, geom_xmat=d_fwd.geom_xmat,
        force=force, torque=torque, touch=touch, force_residual=residual,
        contact_true=contact_true, contact=label,
    )


def init_data(mx: mjx.Model, st: SceneFacts, p: TrajParams) -> tuple[mjx.Model, mjx.Data]:
    """(m_i, d): one trajectory's MJX model and its data at p.qpos0, p.qvel0 (nothing computed)."""
    m_i = model_for(mx, st, p)
    return m_i, mjx.make_data(m_i).replace(qpos=p.qpos0, qvel=p.qvel0)


def step_frame(m_i: mjx.Model, st: SceneFacts, root_ids: np.ndarray, d: mjx.Data, u: Array, *,
               record: bool = True) -> tuple[mjx.Data, dict | None]:
    """One frame interval: `frame_skip` MJX steps with the control u held (the only place
    where the simulator advances a frame; `rollout`, the control env and its oracle use it).

    Args:
      m_i: one trajectory's model (`init_data`); st: the scene's static facts.
      root_ids: [nbody] body_rootid of the scene's MjModel.
      d: the state at frame t; u: [5] control in [-1, 1] applied from frame t to t + 1.
      record: also return frame t's record (the fields of `Trajectories` at t, without
        time/geom_size/status: poses, velocities, sensors, the contact label) from the first
        step's forward pass; False skips it (a planner's model needs only the next state).

    Returns:
      (the state at frame t + 1, the record of frame t or None).
    """
    d = d.replace(ctrl=u)
    if not record:
        return jax.lax.fori_loop(0, st.frame_skip, lambda k, d: mjx.step(m_i, d), d), None
    rec0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype),
                        jax.eval_shape(lambda d: _record(st, root_ids, d, d, d.ctrl), d))

    # one mjx.step in the program (compile time): the first step's forward pass is the
    # record of this frame, kept with a select
    def substep(k, carry):
        d, rec = carry
        d1 = mjx.step(m_i, d)
        new = _record(st, root_ids, d, d1, u)
        rec = jax.tree.map(lambda a, b: jnp.where(k == 0, a, b), new, rec)
        return d1, rec

    return jax.lax.fori_loop(0, st.frame_skip, substep, (d, rec0))


def status_flags(st: SceneFacts, qpos: Array, qvel: Array) -> Array:
    """[] int32 STATUS_* bits of states qpos [..., nq], qvel [..., nv] (reduced over all axes)."""
    finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
    blowup = jnp.any(jnp.abs(qvel) > BLOWUP_QVEL)
    obj_pos = jnp.stack([qpos[..., a:a + 3] for a in st.object_qpos_adr], axis=-2)  # [.., n, 3]
    off = jnp.any(jnp.linalg.norm(obj_pos[..., :2], axis=-1) > st.workspace_radius) | jnp.any(
        obj_pos[..., 2] < FALL_Z)
    return (jnp.where(finite, 0, STATUS_NAN) | jnp.where(blowup, STATUS_BLOWUP, 0)
            | jnp.where(off, STATUS_OFF_TABLE, 0)).astype(jnp.int32)


def _rollout_one(mx: mjx.Model, p: TrajParams, st: SceneFacts, root_ids: np.ndarray,
                 n_frames: int) -> dict:
    """One trajectory: scan over frames, frame_skip physics steps per frame."""
    m_i, d = init_data(mx, st, p)
    px, py = st.pusher_qpos_adr[:2]
    vx, vy = st.pusher_dof_adr[:2]
    obj_xy_idx = np.array([[a, a + 1] for a in st.object_qpos_adr])
    fq, fv = st.finger_qpos_adr, st.finger_dof_adr

    def frame(d, t):
        u = controls.control_at(p.plan, t, d.qpos[jnp.array([px, py])],
                                d.qvel[jnp.array([vx, vy])], d.qpos[fq], d.qvel[fv],
                                d.qpos[obj_xy_idx], st.push_gain, XY_REACH)
        return step_frame(m_i, st, root_ids, d, u)

    _, rec = jax.lax.scan(frame, d, jnp.arange(n_frames))
    rec["status"] = status_flags(st, rec["qpos"], rec["qvel"])
    rec["geom_size"] = m_i.geom_size
    return rec


@functools.lru_cache(maxsize=8)
def _programs(config, n_frames: int):
    """(scene, static, jitted sampler, jitted rollout, mjx model) for a config.

    Cached per (config, n_frames); the batch size picks the compiled program inside each jit.
    Built under `ensure_compile_time_eval`, so a first call from inside a trace (e.g. the
    on-device data pool under jit) caches concrete arrays, never tracers.
    """
    with jax.ensure_compile_time_eval():
        return _build_programs(config, n_frames)


def _build_programs(config, n_frames: int):
    scene = build_scene(config)
    st = scene_facts(scene)
    root_ids = np.asarray(scene.model.body_rootid)
    qpos_ref = jnp.asarray(scene.model.qpos0, jnp.float32)
    size_ref = jnp.asarray(scene.model.geom_size, jnp.float32)
    sampler = jax.jit(jax.vmap(lambda k: _sample_params(k, st, qpos_ref, size_ref, n_frames)))
    roll = jax.jit(jax.vmap(lambda mx, p: _rollout_one(mx, p, st, root_ids, n_frames),
                            in_axes=(None, 0)))
    return scene, st, sampler, roll, mjx.put_model(scene.model)


def rollout(config, params: TrajParams, n_frames: int) -> Trajectories:
    """Runs given per-trajectory parameters (a batch with leading axis N) through MJX.

    Lower level than `simulate`: tests and experiments craft `params` (e.g. an object dropped from
    a height, or zero controls). Flagged trajectories are returned with their status; no warning.

    Args:
      config: the SimConfig.
      params: TrajParams with leading axis N (e.g. from `sample_batch`).
      n_frames: T.

    Returns:
      Trajectories [N, T].
    """
    _, st, _, roll, mx = _programs(config, n_frames)
    rec = roll(mx, params)
    time = jnp.arange(n_frames, dtype=jnp.float32) * st.frame_dt
    return Trajectories(time=time, **rec)


def sample_batch(key: PRNGKey, config, n_traj: int, n_frames: int) -> TrajParams:
    """`sample_params` for N trajectories, keys split from `key` (jitted, cached per config)."""
    sampler = _programs(config, n_frames)[2]
    return sampler(jax.random.split(key, n_traj))


def simulate(key: PRNGKey, config, n_traj: int, n_frames: int, *,
             on_failure: str = "warn") -> Trajectories:
    """Simulates N randomized trajectories of T frames of the pusher scene with MJX.

    Args:
      key: PRNG key; the same key gives identical trajectories.
      config: a SimConfig.
      n_traj: N >= 1; n_frames: T >= 1.
      on_failure: what to do when trajectories are flagged (NaN, blow-up, object off the table):
        "warn" (default; they are returned flagged in `status`), "raise", or "ignore".

    Returns:
      Trajectories with leading axes [N, T] (see its docstring for every field).

    Raises:
      TypeError: config is not a SimConfig.
      ValueError: bad n_traj / n_frames / on_failure, or with on_failure="raise" any flagged
        trajectory.
    """
    if not isinstance(config, SimConfig):
        raise TypeError(f"config: expected a SimConfig, got {type(config).__name__}")
    for name, v in (("n_traj", n_traj), ("n_frames", n_frames)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name}={v!r} is invalid; expected an integer >= 1")
    if on_failure not in ("warn", "raise", "ignore"):
        raise ValueError(f"on_failure={on_failure!r} is invalid; expected 'warn', 'raise' or "
                         "'ignore'")
    params = sample_batch(key, config, n_traj, n_frames)
    traj = rollout(config, params, n_frames)
    check_status(traj, on_failure)
    return traj


def check_status(traj: Trajectories, on_failure: str = "warn") -> None:
    """Warns (on_failure="warn") or raises ValueError ("raise") if any trajectory is flagged."""
    s = traj.summary()
    if s["ok"] < s["total"] and on_failure != "ignore":
        msg = (f"simulate: {s['total'] - s['ok']} of {s['total']} trajectories flagged "
               f"(nan={s['nan']}, blowup={s['blowup']}, off_table={s['off_table']}); see "
               "Trajectories.status")
        if on_failure == "raise":
            raise ValueError(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
