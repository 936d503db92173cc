"""The manipulator's mask and flow from proprioception: known meshes, joint states, calibration.

On a real robot the manipulator's labels need no vision: its joint positions and velocities give
every geom's pose and every body's velocity by forward kinematics (MJX's `kinematics`, `com_pos`
and `com_vel` on the pusher scene's model, objects left at their reference pose), and the
renderer draws only the MANIPULATOR geoms through the calibrated camera. Its flow is the rigid
motion field J(p) v(p) of render/labels.py. What the camera sees differs from that rendering
where something is in front of the manipulator: a pixel whose measured depth is nearer than the
rendered manipulator surface by more than `manip_tol_m` shows the occluder, not the manipulator
(a pixel without a depth return keeps the rendered label).

Joint states are the pusher's (x, y, z, yaw, finger) in `sim.scene.ACTUATORS` order: metres for
the slides, radians for the hinges, their velocities in m/s and rad/s. They are joint
coordinates, not world coordinates: x, y, z move the pusher body's origin (the centre of its
box) from its reference position (0, 0, `sim.scene.PUSHER_HEIGHT`) = (0, 0, 0.17) m along the
world axes, yaw turns it about the world z axis, and the finger's hinge turns about the
pusher's y axis with 0 hanging straight down (a positive angle swings the tip towards the
pusher's -x). `pusher_joints` converts a world pose to them.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from contactjax._types import Array
from contactjax.perception.pointcloud import depth_to_points, table_with_roles
from contactjax.render.labels import FrameState, RenderScene, render_frame
from contactjax.sim.scene import N_CTRL, PUSHER_HEIGHT, Role, Scene

N_JOINTS = N_CTRL  # x, y, z, yaw, finger
FAR_Z = 10.0  # m: objects parked this high cannot touch the manipulator (contact.py)


@dataclasses.dataclass(frozen=True, eq=False)
class ManipulatorRig:
    """What forward kinematics and the manipulator-only rendering need (build with `make_rig`).

    Fields (pytree leaves): rscene (a RenderScene drawing only MANIPULATOR geoms), mx (the MJX
    model), data0 (an MJX Data at the reference pose), geom_size [G, 3], far_qpos [nq] (the
    reference pose with every free object lifted out of the manipulator's reach).
    Static: qpos_adr, dof_adr (5 each: x, y, z, yaw, finger), root_ids (body_rootid),
    finger_body, finger_site.
    """

    rscene: RenderScene
    mx: mjx.Model
    data0: mjx.Data
    geom_size: Array
    far_qpos: Array
    qpos_adr: tuple[int, ...]
    dof_adr: tuple[int, ...]
    root_ids: tuple[int, ...]
    finger_body: int
    finger_site: int


jax.tree_util.register_dataclass(
    ManipulatorRig, data_fields=["rscene", "mx", "data0", "geom_size", "far_qpos"],
    meta_fields=["qpos_adr", "dof_adr", "root_ids", "finger_body", "finger_site"])


def joint_addresses(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(qpos addresses [5], dof addresses [5]) of the x, y, z, yaw, finger joints."""
    m = scene.model
    adr = np.concatenate([scene.pusher_qpos_adr, [scene.finger_qpos_adr]]).astype(int)
    dof = np.array([int(m.jnt_dofadr[np.flatnonzero(np.asarray(m.jnt_qposadr) == a)[0]])
                    for a in adr])
    return adr, dof


def pusher_joints(position_m: Array, yaw_rad: Array, finger_rad: Array) -> Array:
    """The joint positions [..., 5] of a pusher whose body origin (its box's centre) is at the
    world point `position_m` [..., 3], turned by `yaw_rad` [...] about the world z axis, with
    the finger's hinge at `finger_rad` [...] (see the module docstring)."""
    p = jnp.asarray(position_m)
    offset = jnp.asarray([0.0, 0.0, PUSHER_HEIGHT], p.dtype)
    return jnp.concatenate([p - offset, jnp.asarray(yaw_rad, p.dtype)[..., None],
                            jnp.asarray(finger_rad, p.dtype)[..., None]], axis=-1)


def make_rig(scene: Scene, rscene: RenderScene) -> ManipulatorRig:
    """The `ManipulatorRig` of a pusher scene and its full RenderScene.

    Args:
      scene: from `sim.scene.build_scene`; rscene: `render.labels.make_render_scene` of it.
    """
    m = scene.model
    mx = mjx.put_model(m)
    adr, dof = joint_addresses(scene)
    jnt, dofs = adr.tolist(), dof.tolist()
    table = table_with_roles(rscene.table, (int(Role.MANIPULATOR),))
    far = np.array(m.qpos0, np.float64)
    for i, a in enumerate(scene.object_qpos_adr):
        far[a + 2] = FAR_Z + i
    return ManipulatorRig(
        rscene=dataclasses.replace(rscene, table=table), mx=mx, data0=mjx.make_data(mx),
        geom_size=jnp.asarray(m.geom_size, jnp.float32),
        far_qpos=jnp.asarray(far, jnp.float32), qpos_adr=tuple(jnt),
        dof_adr=tuple(dofs), root_ids=tuple(int(x) for x in m.body_rootid),
        finger_body=int(scene.finger_body), finger_site=int(scene.finger_site))


class Kinematics(NamedTuple):
    """Forward kinematics of one frame: the renderer's `FrameState` and the finger's frame.

    Fields:
      state: `FrameState` (geom poses, body poses and velocities).
      finger_com: [3] the finger's centre of mass (world); finger_com_vel: [3] its velocity;
      site_xmat: [3, 3] the F/T site's orientation (sensor axes in world coordinates).
    """

    state: FrameState
    finger_com: Array
    finger_com_vel: Array
    site_xmat: Array


def forward_kinematics(rig: ManipulatorRig, joint_qpos: Array, joint_qvel: Array) -> Kinematics:
    """Geom poses and body velocities of the manipulator from its joint state (one frame).

    Args:
      rig: from `make_rig`.
      joint_qpos: [5] (x, y, z, yaw, finger) joint positions; joint_qvel: [5] velocities.

    Returns:
      `Kinematics` (objects at their reference pose, at rest).
    """
    d = rig.data0
    qpos = d.qpos.at[jnp.asarray(rig.qpos_adr)].set(joint_qpos.astype(d.qpos.dtype))
    qvel = jnp.zeros_like(d.qvel).at[jnp.asarray(rig.dof_adr)].set(
        joint_qvel.astype(d.qvel.dtype))
    d = d.replace(qpos=qpos, qvel=qvel)
    d = mjx.kinematics(rig.mx, d)
    d = mjx.com_pos(rig.mx, d)
    d = mjx.com_vel(rig.mx, d)
    c0 = d.subtree_com[jnp.asarray(rig.root_ids)]
    w = d.cvel[:, :3]
    lin = d.cvel[:, 3:] + jnp.cross(w, d.xpos - c0)
    state = FrameState(geom_xpos=d.geom_xpos, geom_xmat=d.geom_xmat, geom_size=rig.geom_size,
                       xpos=d.xpos, lin_vel=lin, ang_vel=w)
    f = rig.finger_body
    com = d.xipos[f]
    return Kinematics(state=state, finger_com=com,
                      finger_com_vel=lin[f] + jnp.cross(w[f], com - d.xpos[f]),
                      site_xmat=d.site_xmat[rig.finger_site])


class ManipulatorView(NamedTuple):
    """The manipulator in one frame.

    Fields:
      mask_m: [H, W] bool, visible manipulator pixels (rendered and not occluded).
      flow_m_px_per_s: [H, W, 2] float32 its flow inside mask_m (else 0), pixels per second.
      points: [H, W, 3] the rendered manipulator's surface points; drawn: [H, W] bool.
    """

    mask_m: Array
    flow_m_px_per_s: Array
    points: Array
    drawn: Array


def manipulator_view(rig: ManipulatorRig, kin: Kinematics, depth_m: Array, tol_m: float
                     ) -> ManipulatorView:
    """The manipulator's mask and flow in one measured frame.

    Args:
      rig: from `make_rig`; kin: the frame's `forward_kinematics`.
      depth_m: [H, W] measured depth (0 = no return).
      tol_m: a measured point nearer than the rendered surface by more than this is an
        occluder.

    Returns:
      The `ManipulatorView`.
    """
    fr = render_frame(rig.rscene, kin.state)
    drawn = fr.mask_m
    occluded = (depth_m > 0) & (depth_m < fr.depth_m - tol_m)
    mask = drawn & ~occluded
    pts, _ = depth_to_points(rig.rscene.camera, jnp.where(drawn, fr.depth_m, 0.0))
    return ManipulatorView(mask_m=mask,
                           flow_m_px_per_s=jnp.where(mask[..., None], fr.flow_m_px_per_s, 0.0),
                           points=pts, drawn=drawn)


def joint_velocities(joint_qpos: Array, dt: float) -> Array:
    """Joint velocities [..., T, 5] by central differences of positions [..., T, 5] (one-sided
    at the ends), for recordings that log positions only."""
    q = jnp.asarray(joint_qpos)
    if q.shape[-2] < 2:
        return jnp.zeros_like(q)
    fwd = (q[..., 1:, :] - q[..., :-1, :]) / dt
    mid = (q[..., 2:, :] - q[..., :-2, :]) / (2.0 * dt)
    return jnp.concatenate([fwd[..., :1, :], mid, fwd[..., -1:, :]], axis=-2)


__all__ = ["Kinematics", "ManipulatorRig", "ManipulatorView", "N_JOINTS", "forward_kinematics",
           "joint_addresses", "joint_velocities", "make_rig", "manipulator_view",
           "pusher_joints"]
