"""Control tasks (reach, push, push_pose): seeded start/goal sets, pose errors, success.

A goal is reachable by construction (as DINO-WM makes its goals): from the start, the dataset's
own control generator runs for TaskConfig.goal_frames frames in MJX, the scripted
approach-and-push of object 0 for the push tasks, the smooth random (OU) controls for reach,
and the state it ends in is the goal. Each start draws `candidates` such rollouts and keeps the
first that moved the object (push tasks) or the pusher (reach) at least min_goal_dist_m and was
not flagged by the simulator (else the farthest unflagged one), so that a goal is rarely met at
the start. The set is a pure function of (config, task): `evaluation_set(env, task)` gives the
same episodes in every process.

The goal is shown to a learned model as K copies of the rendered goal frame (the goal scene
held still): a goal is a configuration, not a motion, so its latent should carry no velocity.

Yaw errors are taken modulo the object's symmetry (`yaw_period`): a box turned by 180 degrees
(90 when its sampled footprint is square) looks the same, a sphere has no visible yaw, a lying
capsule repeats every 180 degrees; a mesh is taken as asymmetric.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array, PRNGKey
from contactjax.config import TaskConfig
from contactjax.control.env import Env
from contactjax.render.labels import FrameState, image_channels, render_states
from contactjax.sim import rollout as ro

# A box is "square in xy" when its two footprint half-sizes agree to this relative tolerance.
SQUARE_RTOL = 1e-3


class Pose(NamedTuple):
    """The task-relevant pose (any leading axes).

    obj_xy: [..., 2] object 0's centre (m); obj_yaw: [...] its yaw (rad);
    pusher_xy: [..., 2] (m); pusher_yaw: [...] (rad); finger: [...] finger hinge angle (rad).
    """

    obj_xy: Array
    obj_yaw: Array
    pusher_xy: Array
    pusher_yaw: Array
    finger: Array


class Episode(NamedTuple):
    """Start/goal pairs (leading [n] in a set).

    Fields:
      index: [n] int32 position in the evaluation set.
      start: sim.rollout.TrajParams [n] (plan None): the start state and the episode's physics.
      goal_qpos: [n, nq] the goal state's qpos.
      goal: Pose [n] of the goal state.
      goal_frames: [n, K, H, W, C] float32, the goal as a learned model's input.
      goal_mask_m, goal_mask_e: [n, H, W] bool, the goal's true masks (drawn in videos).
      yaw_period: [n] float32 radians after which object 0 looks the same (0: any yaw).
      goal_dist: [n] float32 metres the goal rollout moved the object (push tasks) or the
        pusher (reach).
      goal_actions: [n, goal_frames, 5] the controls of the goal rollout: replayed open loop
        from the start they reach the goal (how the goal was made; never shown to a planner).
    """

    index: Array
    start: ro.TrajParams
    goal_qpos: Array
    goal: Pose
    goal_frames: Array
    goal_mask_m: Array
    goal_mask_e: Array
    yaw_period: Array
    goal_dist: Array
    goal_actions: Array


def quat_yaw(q: Array) -> Array:
    """Yaw (rotation about world z) of wxyz quaternions q [..., 4] (ZYX Euler convention)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def pose_of(st: ro._Static, qpos: Array) -> Pose:
    """The Pose of states qpos [..., nq]."""
    a = st.object_qpos_adr[0]
    px, py, _, pyaw = st.pusher_qpos_adr
    return Pose(obj_xy=qpos[..., a:a + 2], obj_yaw=quat_yaw(qpos[..., a + 3:a + 7]),
                pusher_xy=jnp.stack([qpos[..., px], qpos[..., py]], axis=-1),
                pusher_yaw=qpos[..., pyaw], finger=qpos[..., st.finger_qpos_adr])


def yaw_period(kind: str, size: Array) -> Array:
    """Radians after which an object of this kind and geom size looks the same (0: any yaw)."""
    if kind == "sphere":
        return jnp.zeros(size.shape[:-1], jnp.float32)
    if kind == "capsule":
        return jnp.full(size.shape[:-1], math.pi, jnp.float32)
    if kind == "box":
        square = jnp.abs(size[..., 0] - size[..., 1]) <= SQUARE_RTOL * jnp.maximum(
            size[..., 0], size[..., 1])
        return jnp.where(square, math.pi / 2, math.pi).astype(jnp.float32)
    return jnp.full(size.shape[:-1], 2 * math.pi, jnp.float32)


def wrap_angle(delta: Array, period: Array) -> Array:
    """delta folded into [-period/2, period/2); 0 where period is 0 (any angle matches)."""
    p = jnp.where(period > 0, period, 1.0)
    folded = jnp.mod(delta + 0.5 * p, p) - 0.5 * p
    return jnp.where(period > 0, folded, 0.0)


def errors(pose: Pose, goal: Pose, period: Array) -> dict[str, Array]:
    """Pose errors of `pose` against `goal` (same leading axes; period broadcast).

    Returns:
      {"pos_m": object centre distance, "yaw_rad": |object yaw error| modulo period,
       "pusher_pos_m", "pusher_yaw_rad" (modulo 2 pi), "finger_rad"}, each [...].
    """
    return {
        "pos_m": jnp.linalg.norm(pose.obj_xy - goal.obj_xy, axis=-1),
        "yaw_rad": jnp.abs(wrap_angle(pose.obj_yaw - goal.obj_yaw, period)),
        "pusher_pos_m": jnp.linalg.norm(pose.pusher_xy - goal.pusher_xy, axis=-1),
        "pusher_yaw_rad": jnp.abs(wrap_angle(pose.pusher_yaw - goal.pusher_yaw, 2 * math.pi)),
        "finger_rad": jnp.abs(pose.finger - goal.finger),
    }


def success(task: TaskConfig, err: dict[str, Array]) -> Array:
    """[...] bool: the task's success rule (TaskConfig's docstring) on `errors` output."""
    yaw_tol = math.radians(task.yaw_tol_deg)
    if task.name == "reach":
        return ((err["pusher_pos_m"] <= task.pos_tol_m) & (err["pusher_yaw_rad"] <= yaw_tol)
                & (err["finger_rad"] <= math.radians(task.finger_tol_deg)))
    ok = err["pos_m"] <= task.pos_tol_m
    if task.name == "push_pose":
        ok = ok & (err["yaw_rad"] <= yaw_tol)
    return ok


# ---------------------------------------------------------------------------- goal sets


def _goal_plans(params: ro.TrajParams, task: TaskConfig) -> ro.TrajParams:
    """The sampled plans made scripted pushes of object 0 (push tasks) or random (reach)."""
    n = params.qpos0.shape[0]
    scripted = task.name != "reach"
    plan = params.plan._replace(scripted=jnp.full((n,), scripted),
                                target=jnp.zeros((n,), jnp.int32))
    return params._replace(plan=plan)


def _last_frame_state(traj: ro.Trajectories) -> FrameState:
    """FrameState [n] of each trajectory's last frame, at rest (no flow is needed)."""
    return FrameState(geom_xpos=traj.geom_xpos[:, -1], geom_xmat=traj.geom_xmat[:, -1],
                      geom_size=traj.geom_size, xpos=traj.xpos[:, -1],
                      lin_vel=jnp.zeros_like(traj.lin_vel[:, -1]),
                      ang_vel=jnp.zeros_like(traj.ang_vel[:, -1]))


def _choose(moved: np.ndarray, ok: np.ndarray, min_dist: float) -> np.ndarray:
    """[n] candidate index per start: the first ok one with moved >= min_dist, else the
    farthest ok one, else the first (moved, ok: [n, C])."""
    good = ok & (moved >= min_dist)
    first = np.argmax(good, axis=1)
    farthest = np.argmax(np.where(ok, moved, -np.inf), axis=1)
    return np.where(good.any(axis=1), first, np.where(ok.any(axis=1), farthest, 0))


def sample_episodes(env: Env, task: TaskConfig, key: PRNGKey, n: int) -> Episode:
    """`n` start/goal pairs of `task` drawn from `key` (host function; module docstring).

    Args:
      env: from control.env.make_env.
      task: the TaskConfig.
      key: PRNG key; the same key gives the same episodes.
      n: number of episodes >= 1.

    Returns:
      Episode with leading [n].

    Raises:
      TypeError: task is not a TaskConfig.
      ValueError: n < 1.
    """
    if not isinstance(task, TaskConfig):
        raise TypeError(f"task: expected a TaskConfig, got {type(task).__name__}")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n={n!r} is invalid; expected an integer >= 1")
    sim, c = env.config.sim, task.candidates
    frames = task.goal_frames + 1  # the goal is the state after goal_frames controls
    params = _goal_plans(ro.sample_batch(key, sim, n * c, frames), task)
    traj = ro.rollout(sim, params, frames)
    st = env.st
    p0, p1 = pose_of(st, traj.qpos[:, 0]), pose_of(st, traj.qpos[:, -1])
    xy0, xy1 = (p0.pusher_xy, p1.pusher_xy) if task.name == "reach" else (p0.obj_xy, p1.obj_xy)
    moved = np.asarray(jnp.linalg.norm(xy1 - xy0, axis=-1)).reshape(n, c)
    ok = (np.asarray(traj.status) == ro.STATUS_OK).reshape(n, c)
    pick = np.arange(n) * c + _choose(moved, ok, task.min_goal_dist_m)
    take = lambda x: jnp.asarray(np.asarray(x)[pick])  # noqa: E731
    traj = jax.tree.map(take, traj._replace(time=jnp.zeros((n * c,))))
    fr = render_states(env.render, _last_frame_state(traj))
    image = image_channels(fr, env.config.render.channels)
    k = env.config.data.K
    goal_frames = jnp.broadcast_to(image[:, None], (n, k, *image.shape[1:]))
    start = jax.tree.map(take, params._replace(plan=None))
    return Episode(
        index=jnp.arange(n, dtype=jnp.int32), start=start, goal_qpos=traj.qpos[:, -1],
        goal=pose_of(st, traj.qpos[:, -1]), goal_frames=goal_frames, goal_mask_m=fr.mask_m,
        goal_mask_e=fr.mask_e,
        yaw_period=yaw_period(st.kinds[0], start.obj_size[:, 0]),
        goal_dist=jnp.asarray(moved.reshape(-1)[pick], jnp.float32),
        goal_actions=traj.ctrl[:, :-1])


def evaluation_set(env: Env, task: TaskConfig) -> Episode:
    """The task's fixed evaluation set: `task.episodes` pairs from key(task.seed)."""
    return sample_episodes(env, task, jax.random.key(task.seed), task.episodes)


def take(episodes: Episode, idx: np.ndarray) -> Episode:
    """The episodes at indices idx [b] (host)."""
    return jax.tree.map(lambda x: x[np.asarray(idx)], episodes)


__all__ = ["Episode", "Pose", "errors", "evaluation_set", "pose_of", "quat_yaw",
           "sample_episodes", "success", "take", "wrap_angle", "yaw_period"]
