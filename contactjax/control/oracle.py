"""The oracle: the same planners with MJX itself as the model and the cost on the true pose.

The oracle's state is the privileged simulator state of an episode (its mjx.Data and its
physics parameters); its model advances it with `sim.rollout.step_frame`, the very step the
environment takes, so its predictions are exact and whatever it fails at is the planner's
fault, not a model's. Its cost mirrors the latent cost (CostConfig): the object's error
weighted by w_e and the pusher's by w_m, each scaled by the task's tolerances:

    object: |xy - goal|^2 / pos_tol^2  (+ yaw_err^2 / yaw_tol^2 for push_pose)
    pusher: |xy - goal|^2 / pos_tol^2  (+ yaw and finger terms for reach)

with a smooth periodic yaw error (P / pi) sin(pi delta / P) for a symmetry period P (equal to
delta near 0), so that the cost is smooth for gradient planners too.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from contactjax._types import Array
from contactjax.config import CostConfig, TaskConfig
from contactjax.control import tasks
from contactjax.control.env import Env
from contactjax.control.latent import time_weights
from contactjax.sim import rollout as ro


class OracleState(NamedTuple):
    """One episode's true state: data (mjx.Data) and params (sim.rollout.TrajParams)."""

    data: mjx.Data
    params: ro.TrajParams


class PoseGoal(NamedTuple):
    """The oracle's goal: pose (tasks.Pose) and yaw_period [] of the object (0: any yaw)."""

    pose: tasks.Pose
    yaw_period: Array


def rollout_fn(env: Env, action_repeat: int) -> Callable[[OracleState, Array], tasks.Pose]:
    """The oracle's model: (OracleState, actions [N, T, 5]) -> tasks.Pose [N, T + 1], each
    action held `action_repeat` frames of the environment's physics."""
    root_ids = np.asarray(env.root_ids)

    def model_fn(x0: OracleState, actions: Array) -> tasks.Pose:
        m_i = ro.model_for(env.mx, env.facts, x0.params)

        def act(d, u):
            def frame(d, _):
                return ro.step_frame(m_i, env.facts, root_ids, d, u, record=False)[0], None

            d, _ = jax.lax.scan(frame, d, None, length=action_repeat)
            return d, d.qpos

        def one(u_seq):
            _, qpos = jax.lax.scan(act, x0.data, u_seq)
            return jnp.concatenate([x0.data.qpos[None], qpos], axis=0)

        return tasks.pose_of(env.facts, jax.vmap(one)(actions))

    return model_fn


def smooth_yaw_error(delta: Array, period: Array) -> Array:
    """(P / pi) sin(pi delta / P): smooth, P-periodic, = delta near 0; 0 where P = 0."""
    p = jnp.where(period > 0, period, 1.0)
    return jnp.where(period > 0, p / math.pi * jnp.sin(math.pi * delta / p), 0.0)


def pose_cost(task: TaskConfig, cost: CostConfig, pose: tasks.Pose, goal: PoseGoal) -> Array:
    """[...] the oracle's per-time cost of poses (module docstring)."""
    g = goal.pose
    pos2 = lambda a, b: jnp.sum(jnp.square(a - b), -1) / task.pos_tol_m ** 2  # noqa: E731
    yaw_tol, finger_tol = math.radians(task.yaw_tol_deg), math.radians(task.finger_tol_deg)
    obj = pos2(pose.obj_xy, g.obj_xy)
    if task.name == "push_pose":
        obj = obj + jnp.square(smooth_yaw_error(pose.obj_yaw - g.obj_yaw, goal.yaw_period)
                               / yaw_tol)
    pusher = pos2(pose.pusher_xy, g.pusher_xy)
    if task.name == "reach":
        pusher = (pusher
                  + jnp.square(smooth_yaw_error(pose.pusher_yaw - g.pusher_yaw, 2 * math.pi)
                               / yaw_tol)
                  + jnp.square((pose.finger - g.finger) / finger_tol))
    return cost.w_e * obj + cost.w_m * pusher


def cost_fn_of(task: TaskConfig, cost: CostConfig
               ) -> Callable[[tasks.Pose, Array, PoseGoal], Array]:
    """The oracle's cost: (Pose [N, T+1], actions [N, T, A], PoseGoal) -> [N]."""
    def cost_fn(pose: tasks.Pose, actions: Array, goal: PoseGoal) -> Array:
        future = jax.tree.map(lambda a: a[:, 1:], pose)
        per_t = pose_cost(task, cost, future, goal)  # [N, T]
        c = per_t @ time_weights(actions.shape[1], cost.terminal_weight)
        return c + cost.action_weight * jnp.mean(jnp.square(actions), axis=(1, 2))

    return cost_fn


__all__ = ["OracleState", "PoseGoal", "cost_fn_of", "pose_cost", "rollout_fn",
           "smooth_yaw_error"]
