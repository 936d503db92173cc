"""Control tasks (reach, push, push_pose): seeded start/goal sets, pose errors, success, and
`reset` (sample a set from a key and start it in the env).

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

Push-T's rule (TaskConfig.coverage > 0, `push_pose` only): success is the share of the goal
footprint's area that the object's footprint covers, top-down. Each episode carries its object's
`Footprint` in the body frame: its box parts (the layout at the episode's sampled size, as the
simulator places them) and a grid of FOOTPRINT_GRID^2
points over their bounding rectangle, weighted 1 inside a part. Coverage of a pose is the
weighted share of the goal's points (placed at the goal pose) that fall inside a part at that
pose: the overlap area over the goal area, to the grid's resolution (both footprints have the
same area).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array, PRNGKey
from contactjax.config import TaskConfig
from contactjax.control.env import Env, EnvState, Obs, reset_to
from contactjax.render.labels import FrameState, image_channels, render_states
from contactjax.sim import rollout as ro
from contactjax.sim.facts import SceneFacts

# A box is "square in xy" when its two footprint half-sizes agree to this relative tolerance.
SQUARE_RTOL = 1e-3
FOOTPRINT_GRID = 48  # footprint sample points per side (coverage to ~1/48 of the extent)
_BOX = 6  # mujoco.mjtGeom.mjGEOM_BOX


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


class Footprint(NamedTuple):
    """Object 0's top-down footprint in its body frame (leading [n] in a set).

    parts: [G, 6] its box parts (centre x, y, cos and sin of the yaw, half sizes hx, hy);
    points: [P, 2] a grid over the parts' bounding rectangle; weight: [P] 1 inside a part.
    """

    parts: Array
    points: Array
    weight: Array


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
      footprint: Footprint [n] of object 0 (Push-T's coverage), or None when the object has a
        part that is not a box turned about z only.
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
    footprint: Footprint | None = None


def quat_yaw(q: Array) -> Array:
    """Yaw (rotation about world z) of wxyz quaternions q [..., 4] (ZYX Euler convention)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def pose_of(facts: SceneFacts, qpos: Array) -> Pose:
    """The Pose of states qpos [..., nq] (addresses from the scene's `facts`)."""
    a = facts.object_qpos_adr[0]
    px, py, _, pyaw = facts.pusher_qpos_adr
    return Pose(obj_xy=qpos[..., a:a + 2], obj_yaw=quat_yaw(qpos[..., a + 3:a + 7]),
                pusher_xy=jnp.stack([qpos[..., px], qpos[..., py]], axis=-1),
                pusher_yaw=qpos[..., pyaw], finger=qpos[..., facts.finger_qpos_adr])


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


def _rotate(c: Array, s: Array, xy: Array) -> Array:
    """xy [..., 2] rotated by the angle of (cos c, sin s) (broadcast)."""
    return jnp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def footprint_of(parts: Array) -> Footprint:
    """The Footprint of one object from its box parts [G, 6] in its body frame (centre x, y,
    cos and sin of the part's yaw, half sizes hx, hy)."""
    half = parts[:, 4:]
    # the parts' bounding rectangle: each box's extent along body x and y
    c, s = jnp.abs(parts[:, 2:3]), jnp.abs(parts[:, 3:4])
    ext = jnp.concatenate([c * half[:, :1] + s * half[:, 1:], s * half[:, :1] + c * half[:, 1:]],
                          -1)
    lo, hi = jnp.min(parts[:, :2] - ext, axis=0), jnp.max(parts[:, :2] + ext, axis=0)
    u = (jnp.arange(FOOTPRINT_GRID) + 0.5) / FOOTPRINT_GRID
    gx, gy = jnp.meshgrid(lo[0] + u * (hi[0] - lo[0]), lo[1] + u * (hi[1] - lo[1]))
    points = jnp.stack([gx.ravel(), gy.ravel()], -1)
    return Footprint(parts=parts, points=points,
                     weight=_inside(parts, points).astype(jnp.float32))


def _inside(parts: Array, points: Array) -> Array:
    """[P] bool: points [P, 2] (body frame) inside any box part [G, 6]."""
    d = points[:, None, :] - parts[None, :, :2]
    local = _rotate(parts[None, :, 2], -parts[None, :, 3], d)
    return jnp.any(jnp.all(jnp.abs(local) <= parts[None, :, 4:], axis=-1), axis=-1)


def coverage(fp: Footprint, pose: Pose, goal: Pose) -> Array:
    """[...] the share of the goal footprint's area covered by the object's at `pose`.

    fp, pose and goal share their leading axes (one object's Footprint per episode)."""
    def one(fp, xy, yaw, gxy, gyaw):
        world = _rotate(jnp.cos(gyaw), jnp.sin(gyaw), fp.points) + gxy
        body = _rotate(jnp.cos(yaw), -jnp.sin(yaw), world - xy)
        return jnp.sum(fp.weight * _inside(fp.parts, body)) / jnp.maximum(fp.weight.sum(), 1.0)

    f = one
    for _ in range(pose.obj_yaw.ndim):
        f = jax.vmap(f)
    return f(fp, pose.obj_xy, pose.obj_yaw, goal.obj_xy, goal.obj_yaw)


def errors(pose: Pose, goal: Pose, period: Array,
           footprint: Footprint | None = None) -> dict[str, Array]:
    """Pose errors of `pose` against `goal` (same leading axes; period broadcast).

    Returns:
      {"pos_m": object centre distance, "yaw_rad": |object yaw error| modulo period,
       "pusher_pos_m", "pusher_yaw_rad" (modulo 2 pi), "finger_rad", "coverage": the goal
       footprint's covered share (NaN without a footprint)}, each [...].
    """
    cover = (coverage(footprint, pose, goal) if footprint is not None
             else jnp.full(pose.obj_yaw.shape, jnp.nan))
    return {
        "coverage": cover,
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
    if task.coverage > 0:  # Push-T's rule (push_pose only, TaskConfig checks)
        return err["coverage"] >= task.coverage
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
    facts = env.facts
    p0, p1 = pose_of(facts, traj.qpos[:, 0]), pose_of(facts, traj.qpos[:, -1])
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
    footprint = _footprints(env, start, task)
    return Episode(
        index=jnp.arange(n, dtype=jnp.int32), start=start, goal_qpos=traj.qpos[:, -1],
        goal=pose_of(facts, traj.qpos[:, -1]), goal_frames=goal_frames, goal_mask_m=fr.mask_m,
        goal_mask_e=fr.mask_e,
        yaw_period=yaw_period(facts.kinds[0], start.obj_size[:, 0]),
        goal_dist=jnp.asarray(moved.reshape(-1)[pick], jnp.float32),
        goal_actions=traj.ctrl[:, :-1], footprint=footprint)


def _footprints(env: Env, start: ro.TrajParams, task: TaskConfig) -> Footprint | None:
    """Object 0's Footprint [n] at each episode's sampled size (`sim.rollout.object_geometry`),
    or None unless every part is a box turned about z only (the object lying as the layout
    draws it).

    Raises:
      ValueError: task.coverage > 0 and the object has no such footprint.
    """
    facts, mx = env.facts, env.mx
    g = np.asarray(facts.part_geoms(0))
    types, quat = np.asarray(mx.geom_type)[g], np.asarray(mx.geom_quat)[g]
    if not (np.all(types == _BOX) and np.all(np.abs(quat[:, 1:3]) < 1e-6)):
        if task.coverage > 0:
            raise ValueError(f"TaskConfig.coverage={task.coverage}: the coverage rule needs an "
                             f"object of box parts turned about z only; object 0 "
                             f"({facts.kinds[0]}) has geom types {types.tolist()} (6 = box)")
        return None
    geo = jax.vmap(lambda p: ro.object_geometry(mx, facts, p))(start)
    pos, half = geo["geom_pos"][:, g, :2], geo["geom_size"][:, g, :2]
    n = start.obj_size.shape[0]
    yaw = 2.0 * np.arctan2(quat[:, 3], quat[:, 0])
    rot = jnp.broadcast_to(jnp.asarray(np.stack([np.cos(yaw), np.sin(yaw)], -1), jnp.float32),
                           (n, len(g), 2))
    parts = jnp.concatenate([pos, rot, half], -1).astype(jnp.float32)
    return jax.vmap(footprint_of)(parts)


def evaluation_set(env: Env, task: TaskConfig) -> Episode:
    """The task's fixed evaluation set: `task.episodes` pairs from key(task.seed)."""
    return sample_episodes(env, task, jax.random.key(task.seed), task.episodes)


def take(episodes: Episode, idx: np.ndarray) -> Episode:
    """The episodes at indices idx [b] (host)."""
    return jax.tree.map(lambda x: x[np.asarray(idx)], episodes)


def reset(env: Env, key: PRNGKey, task: TaskConfig, batch: int) -> tuple[EnvState, Obs, Episode]:
    """Samples `batch` start/goal pairs of a task from `key` (`sample_episodes`) and starts
    them (`env.reset_to`); a host function.

    Returns:
      (EnvState, Obs, Episode [batch]).

    Raises:
      TypeError, ValueError: see `sample_episodes`.
    """
    episodes = sample_episodes(env, task, key, batch)
    state, obs = reset_to(env, episodes.start)
    return state, obs, episodes


__all__ = ["Episode", "FOOTPRINT_GRID", "Footprint", "Pose", "coverage", "errors",
           "evaluation_set", "footprint_of", "pose_of", "quat_yaw", "reset", "sample_episodes",
           "success", "take", "wrap_angle", "yaw_period"]
