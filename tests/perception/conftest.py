"""A hand-made 5-frame trajectory of the pusher scene (C MuJoCo poses, analytic render), so the
perception tests need no MJX simulation: the box translates and spins at constant rates, the
pusher moves beside it. The box starts at a yaw of 0.1 rad, where the camera sees its top and
two of its sides (at 0.3 rad one side is nearly edge-on and no plane fixes the slide along
it: benchmarks/RESULTS.md, "Perception labels")."""

from __future__ import annotations

import dataclasses
import os

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from contactjax.config import Config, DataConfig, RenderConfig
from contactjax.render.labels import FrameState, make_render_scene, render_states
from contactjax.sim.scene import build_scene

T = 5
DT = 0.025
V_OBJ = np.array([0.06, -0.03, 0.0])  # m/s: 1.7 mm per frame
W_OBJ = 0.4  # rad/s about z: 0.57 deg per frame


@dataclasses.dataclass(frozen=True)
class Made:
    config: Config
    scene: object
    rscene: object
    frames: object  # render.labels.Frames [T, ...]
    qpos: np.ndarray  # [T, nq]
    qvel: np.ndarray  # [T, nv]
    joints: np.ndarray  # [T, 5]
    joint_vel: np.ndarray  # [T, 5]
    obj_xpos: np.ndarray  # [T, 3]
    obj_xquat: np.ndarray  # [T, 4]
    force: np.ndarray  # [T, 3] finger force sensor (site frame)


def _frame_state(m, d) -> FrameState:
    """The FrameState of C MuJoCo data; velocities of the body frames' origins (mjOBJ_XBODY:
    render.labels.frame_state_from_mjdata's mjOBJ_BODY gives the centre of mass's)."""
    vel = np.zeros((m.nbody, 6))
    for b in range(m.nbody):
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, b, vel[b], 0)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return FrameState(geom_xpos=f32(d.geom_xpos), geom_xmat=f32(d.geom_xmat.reshape(-1, 3, 3)),
                      geom_size=f32(m.geom_size), xpos=f32(d.xpos), lin_vel=f32(vel[:, 3:]),
                      ang_vel=f32(vel[:, :3]))


def _quat_z(a):
    return np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])


@pytest.fixture(scope="session")
def made() -> Made:
    return make_trajectory(64)


@pytest.fixture(scope="session")
def made32() -> Made:
    """The same trajectory seen at 32x32 (the quick preset's image size)."""
    return make_trajectory(32)


def make_trajectory(size: int, yaw0: float = 0.1) -> Made:
    """The hand-made trajectory, rendered at size x size."""
    config = Config(render=RenderConfig(width=size, height=size, chunk=64),
                    data=DataConfig(n_traj=1, eval_traj=1, n_frames=T, H=2, shard_traj=1,
                                    batch_size=1))
    scene = build_scene(config.sim)
    m = scene.model
    rscene = make_render_scene(m, scene.geoms, scene.camera_name, config.render)
    d = mujoco.MjData(m)
    a = int(scene.object_qpos_adr[0])
    da = int(scene.object_dof_adr[0])
    jadr = np.concatenate([scene.pusher_qpos_adr, [scene.finger_qpos_adr]]).astype(int)
    jdof = np.array([int(m.jnt_dofadr[np.flatnonzero(m.jnt_qposadr == q)[0]]) for q in jadr])
    j_vel = np.array([-0.1, 0.05, 0.0, 0.4, -0.8])
    states, qpos, qvel, force = [], [], [], []
    for t in range(T):
        d.qpos[:] = m.qpos0
        d.qvel[:] = 0.0
        d.qpos[a:a + 3] = np.array([0.02, 0.01, 0.04]) + V_OBJ * DT * t
        d.qpos[a + 3:a + 7] = _quat_z(yaw0 + W_OBJ * DT * t)
        d.qvel[da:da + 3] = V_OBJ
        d.qvel[da + 5] = W_OBJ
        d.qpos[jadr] = np.array([-0.16, 0.1, 0.0, 0.5, 0.2]) + j_vel * DT * t
        d.qvel[jdof] = j_vel
        mujoco.mj_forward(m, d)
        states.append(_frame_state(m, d))
        qpos.append(d.qpos.copy())
        qvel.append(d.qvel.copy())
        force.append(d.sensordata[scene.force_adr:scene.force_adr + 3].copy())
    stack = lambda *xs: jnp.stack(xs)  # noqa: E731
    st = type(states[0])(*[stack(*[getattr(s, f) for s in states]) for f in states[0]._fields])
    frames = render_states(rscene, st)
    qpos, qvel = np.array(qpos), np.array(qvel)
    b = int(scene.object_bodies[0])
    xpos = np.asarray(st.xpos)[:, b]
    xquat = np.array([_quat_z(yaw0 + W_OBJ * DT * t) for t in range(T)])
    return Made(config=config, scene=scene, rscene=rscene, frames=frames, qpos=qpos, qvel=qvel,
                joints=qpos[:, jadr].astype(np.float32), joint_vel=qvel[:, jdof].astype(np.float32),
                obj_xpos=xpos, obj_xquat=xquat, force=np.array(force))


@pytest.fixture(scope="session")
def open3d():
    """The open3d module (ICP's reference); skips the test without it or, with
    CONTACTJAX_REQUIRE_OPEN3D=1 as in CI, fails it."""
    try:
        import open3d as o3d
    except (ImportError, OSError) as e:  # OSError: a missing system library (libusb)
        msg = (f"open3d is not importable ({e}): pip install open3d-cpu, and apt-get install "
               f"libusb-1.0-0")
        if os.environ.get("CONTACTJAX_REQUIRE_OPEN3D") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return o3d
