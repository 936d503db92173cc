"""Perception labels of RGB-D trajectories: manipulator from proprioception, object from depth.

For N trajectories of T frames (one jitted program; PerceptionConfig static):
1. every frame (in chunks of PerceptionConfig.chunk): forward kinematics of the joint states ->
   the manipulator's mask and flow (manipulator.py); the depth's point cloud and normals
   (pointcloud.py); change detection against the pre-scan and cluster filtering -> the object's
   mask (segmentation.py); the object's points, at most max_points of them (icp.select_points);
2. along each trajectory (a `lax.scan`, trajectories vmapped): ICP of frame t's object points
   onto frame t + 1's, started from the previous pair's motion (constant velocity) when that one
   succeeded, else from the identity (icp.py);
3. every frame: the object's flow from the motions before and after it (flow.py).
Flows are in pixels per frame interval, like the shards' flow_m / flow_e.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array
from contactjax.config import PerceptionConfig
from contactjax.perception import icp as icp_mod
from contactjax.perception.flow import Motion, identity_motion, object_flow
from contactjax.perception.manipulator import (
    N_JOINTS,
    ManipulatorRig,
    forward_kinematics,
    manipulator_view,
)
from contactjax.perception.pointcloud import Cloud, Prescan, check_depth, make_cloud
from contactjax.perception.segmentation import segment_object
from contactjax.render.camera import Camera


@dataclasses.dataclass(frozen=True, eq=False)
class Labeler:
    """Everything the labels need besides the frames: rig, pre-scan, settings.

    Fields: rig (ManipulatorRig), prescan (Prescan) are pytree leaves; cfg (PerceptionConfig)
    and frame_dt (seconds per frame) are static.
    """

    rig: ManipulatorRig
    prescan: Prescan
    cfg: PerceptionConfig
    frame_dt: float

    @property
    def camera(self) -> Camera:
        return self.rig.rscene.camera


jax.tree_util.register_dataclass(Labeler, data_fields=["rig", "prescan"],
                                 meta_fields=["cfg", "frame_dt"])


class PerceptionLabels(NamedTuple):
    """Labels of N trajectories x T frames from depth + proprioception.

    Fields:
      mask_m, mask_e: [N, T, H, W] bool manipulator / object masks.
      flow_m, flow_e: [N, T, H, W, 2] float32 pixels per frame interval inside the masks.
      visible: [N, T] bool, the object mask has a pixel.
      flow_ok: [N, T] bool, a motion before or after the frame was known (else flow_e = 0).
      motion: `Motion` [N, T - 1], the object's motion from frame t to t + 1 (ICP).
      icp_status: [N, T - 1] int32 (icp.STATUS_*); icp_iters: [N, T - 1] int32;
      icp_rmse_m: [N, T - 1] float32 inlier RMS distance.
      n_points: [N, T] int32 object pixels; cc_iters: [N, T] int32 component rounds.
      finger_com_vel: [N, T, 3]; site_xmat: [N, T, 3, 3] (for the F/T contact label).
    """

    mask_m: Array
    mask_e: Array
    flow_m: Array
    flow_e: Array
    visible: Array
    flow_ok: Array
    motion: Motion
    icp_status: Array
    icp_iters: Array
    icp_rmse_m: Array
    n_points: Array
    cc_iters: Array
    finger_com_vel: Array
    site_xmat: Array


class _Frame(NamedTuple):
    mask_m: Array
    flow_m: Array
    mask_e: Array
    cloud: Cloud
    points: icp_mod.PointSet
    cc_iters: Array
    finger_com_vel: Array
    site_xmat: Array


def _frame(lab: Labeler, depth: Array, qpos: Array, qvel: Array) -> _Frame:
    cfg = lab.cfg
    kin = forward_kinematics(lab.rig, qpos, qvel)
    mv = manipulator_view(lab.rig, kin, depth, cfg.manip_tol_m)
    cloud = make_cloud(lab.camera, depth, cfg.continuity_m, cfg.normal_agree_deg,
                       cfg.normal_min_quadrants)
    seg = segment_object(cloud, depth, lab.prescan, mv.points, mv.drawn, cfg)
    ps = icp_mod.select_points(seg.mask_e, cloud, cfg.max_points)
    return _Frame(mask_m=mv.mask_m, flow_m=mv.flow_m_px_per_s * lab.frame_dt, mask_e=seg.mask_e,
                  cloud=cloud, points=ps, cc_iters=seg.cc_iters,
                  finger_com_vel=kin.finger_com_vel, site_xmat=kin.site_xmat)


def _track(lab: Labeler, fr: _Frame) -> tuple[Motion, icp_mod.IcpResult]:
    """ICP along the time axis of [N, T] frames: motions [N, T - 1]."""
    cfg, cam = lab.cfg, lab.camera
    reg = jax.vmap(functools.partial(icp_mod.icp, cfg, cam))
    n = fr.mask_e.shape[0]
    at = lambda tree, t: jax.tree.map(lambda a: a[:, t], tree)  # noqa: E731

    def step(prev: Motion, t):
        rot0 = jnp.where(prev.ok[:, None, None], prev.rot, jnp.eye(3))
        trans0 = jnp.where(prev.ok[:, None], prev.trans, 0.0)
        res = reg(at(fr.points, t), at(fr.points, t + 1), at(fr.cloud, t + 1),
                  fr.mask_e[:, t + 1], rot0, trans0)
        ok = (res.status == icp_mod.STATUS_CONVERGED) | (res.status == icp_mod.STATUS_MAX_ITERS)
        m = Motion(rot=res.rot, trans=res.trans, ok=ok)
        return m, (m, res)

    t_pairs = fr.mask_e.shape[1] - 1
    _, (motions, results) = jax.lax.scan(step, identity_motion((n,)), jnp.arange(t_pairs))
    swap = lambda a: jnp.swapaxes(a, 0, 1)  # noqa: E731  [T-1, N] -> [N, T-1]
    return jax.tree.map(swap, motions), jax.tree.map(swap, results)


def _flows(lab: Labeler, fr: _Frame, motion: Motion) -> tuple[Array, Array]:
    n, t = fr.mask_e.shape[:2]
    none = identity_motion((n, 1))
    prev = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=1), none, motion)
    nxt = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=1), motion, none)
    flat = lambda a: a.reshape(n * t, *a.shape[2:])  # noqa: E731
    f = jax.vmap(lambda p, m, a, b: object_flow(lab.camera, p, m, a, b, lab.frame_dt))
    flow, ok = f(flat(fr.cloud.points), flat(fr.mask_e), jax.tree.map(flat, prev),
                 jax.tree.map(flat, nxt))
    return flow.reshape(n, t, *flow.shape[1:]), ok.reshape(n, t)


@jax.jit
def _label(lab: Labeler, depth: Array, joint_qpos: Array, joint_qvel: Array
           ) -> PerceptionLabels:
    n, t = depth.shape[:2]
    flat = lambda a: a.reshape(n * t, *a.shape[2:])  # noqa: E731
    frames = jax.lax.map(lambda x: _frame(lab, *x),
                         (flat(depth), flat(joint_qpos), flat(joint_qvel)),
                         batch_size=min(lab.cfg.chunk, n * t))
    fr = jax.tree.map(lambda a: a.reshape(n, t, *a.shape[1:]), frames)
    motion, res = _track(lab, fr)
    flow_e, flow_ok = _flows(lab, fr, motion)
    return PerceptionLabels(
        mask_m=fr.mask_m, mask_e=fr.mask_e, flow_m=fr.flow_m, flow_e=flow_e,
        visible=jnp.any(fr.mask_e, axis=(-2, -1)), flow_ok=flow_ok, motion=motion,
        icp_status=res.status, icp_iters=res.iterations, icp_rmse_m=res.rmse_m,
        n_points=fr.points.count, cc_iters=fr.cc_iters, finger_com_vel=fr.finger_com_vel,
        site_xmat=fr.site_xmat)


def label_trajectories(lab: Labeler, depth_m: Array, joint_qpos: Array, joint_qvel: Array
                       ) -> PerceptionLabels:
    """Perception labels of N trajectories from depth and the manipulator's joint states.

    Args:
      lab: from `make_labeler`.
      depth_m: [N, T, H, W] z-depth in metres (0 = no return), T >= 2.
      joint_qpos: [N, T, 5] (x, y, z, yaw, finger) joint positions; joint_qvel: [N, T, 5]
        their velocities (`manipulator.joint_velocities` estimates them from positions).

    Returns:
      `PerceptionLabels`.

    Raises:
      ValueError: on shapes that do not match each other or the camera.
    """
    check_depth("depth_m", depth_m, lab.camera, lead=2)
    n, t = np.shape(depth_m)[:2]
    if t < 2:
        raise ValueError(f"depth_m: expected T >= 2 frames per trajectory, got {t}")
    for name, a in (("joint_qpos", joint_qpos), ("joint_qvel", joint_qvel)):
        if tuple(np.shape(a)) != (n, t, N_JOINTS):
            raise ValueError(f"{name}: expected shape ({n}, {t}, {N_JOINTS}), got "
                             f"{tuple(np.shape(a))}")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return _label(lab, f32(depth_m), f32(joint_qpos), f32(joint_qvel))


def make_labeler(rig: ManipulatorRig, prescan: Prescan, cfg: PerceptionConfig,
                 frame_dt: float) -> Labeler:
    """A `Labeler` (checks the pre-scan against the rig's camera). Its settings are `cfg` at
    the camera's image height (`PerceptionConfig.at_height`: pixel parameters scaled).

    Raises:
      TypeError: cfg is not a PerceptionConfig. ValueError: a bad pre-scan shape or frame_dt.
    """
    if not isinstance(cfg, PerceptionConfig):
        raise TypeError(f"cfg: expected a PerceptionConfig, got {type(cfg).__name__}")
    check_depth("prescan.depth_m", prescan.depth_m, rig.rscene.camera, lead=0)
    if not (isinstance(frame_dt, int | float) and frame_dt > 0):
        raise ValueError(f"frame_dt={frame_dt!r} is invalid; expected seconds > 0")
    return Labeler(rig=rig, prescan=prescan, cfg=cfg.at_height(rig.rscene.camera.height),
                   frame_dt=float(frame_dt))


__all__ = ["Labeler", "PerceptionLabels", "label_trajectories", "make_labeler"]
