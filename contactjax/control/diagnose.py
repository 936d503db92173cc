"""Why an episode failed, by measurement: the model's prediction of what it did, and the oracle.

For a learned controller, after its episodes ran, the model predicts the whole executed action
sequence open loop from the episode's first observation (`predicted_outcome`). Positions come
from decoded object masks, the way the model itself sees the table: the centroid of a mask's
probabilities, cast from the camera onto the horizontal plane at the object's height
(`mask_xy`). Per episode (push tasks; None for reach, whose success is the pusher's pose):

    step_obj_err_m        per replanning step, |object xy in the masks the model predicted
                          for the state after the executed actions - true xy there|, the
                          episode's mean (closed_loop.run_episodes; the model's error where
                          the closed loop uses it)
    model_outcome_err_m   |model's final object xy - true final object xy|   (model error)
    model_goal_err_m      |model's final object xy - its decoded goal's xy|  (what the model
                          believes is left to do)
    goal_decode_err_m     |decoded goal's xy - true goal xy|                 (representation)
    mask_xy_err_m         |true final mask's xy - true final object xy|      (this measure's
                          own error: the centroid of the visible pixels is not the centre)

`failure_class` then sorts a failed episode, given the oracle's success from the same start:

    sim      the simulator flagged it (NaN, blow-up, object off the table);
    task     the oracle failed from the same start too: the task or the planner, not the model;
    model    the model's prediction of the executed plan missed the true outcome by more than
             the task's tolerance (model_outcome_err_m > pos_tol): it could not tell where its
             plan took the object, although the oracle reached the goal from this start;
    planner  the model predicted the outcome within the tolerance, so on the model the plan
             was known to fall short, and the oracle did better: the planner or the latent cost;
    unknown  no oracle episode from this start, or no position (reach).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from contactjax._types import Array
from contactjax.control.env import Env
from contactjax.model import api
from contactjax.render.camera import Camera, backproject, pixel_centres

CLASSES = ("sim", "task", "model", "planner", "unknown")


def mask_xy(cam: Camera, prob: Array, z: Array) -> Array:
    """[..., 2] the world xy where the camera ray through the centroid of mask probabilities
    prob [..., H, W] meets the plane at height z [...] (NaN for an empty mask)."""
    uv = pixel_centres(cam.width, cam.height)  # [H, W, 2]
    mass = jnp.sum(prob, axis=(-2, -1))
    c = jnp.einsum("...hw,hwk->...k", prob, uv) / jnp.where(mass > 0, mass, 1.0)[..., None]
    far = backproject(cam, c, jnp.ones_like(mass))  # a point on the ray at depth 1
    origin = cam.position
    s = (z - origin[2]) / (far[..., 2] - origin[2])
    xy = origin[:2] + s[..., None] * (far[..., :2] - origin[:2])
    return jnp.where((mass > 1e-3)[..., None], xy, jnp.nan)


@functools.partial(jax.jit, static_argnames="frame_dt")
def predicted_outcome(model: api.Model, cam: Camera, x0: Array, actions: Array, frames: Array,
                      goal_x: Array, z: Array, frame_dt: float) -> tuple[Array, Array]:
    """The model's open-loop prediction of executed actions, as object positions.

    Args:
      model: the api.Model; cam: the environment's camera.
      x0: [B, 2d] the encoding of each episode's first observation.
      actions: [B, L, 5] the per-frame actions executed (L >= every episode's frames).
      frames: [B] int, the frame each episode ended at.
      goal_x: [B, 2d] the goal latents; z: [B] the object's height (m).
      frame_dt: seconds per frame.

    Returns:
      (xy [B, 2] of the predicted object at each episode's final frame, xy [B, 2] of the
      decoded goal's object).
    """
    ts = jnp.arange(actions.shape[1] + 1, dtype=jnp.float32) * frame_dt
    x = api.rollout(model, x0, actions, ts).x  # [B, L + 1, 2d]
    x_end = jnp.take_along_axis(x, frames[:, None, None], axis=1)[:, 0]
    dec = api.decode(model, jnp.concatenate([x_end, goal_x], axis=0))
    xy = mask_xy(cam, dec.mask_e, jnp.concatenate([z, z], axis=0))
    return xy[:x0.shape[0]], xy[x0.shape[0]:]


def outcome_fields(env: Env, model: api.Model, x0: Array, actions: np.ndarray,
                   frames: np.ndarray, goal_x: Array, episodes: Any, final: dict[str, np.ndarray],
                   task: str) -> list[dict]:
    """The per-episode fields of the module docstring (None for reach).

    Args:
      env, model: the environment and the api.Model.
      x0, actions, frames, goal_x: as for `predicted_outcome`.
      episodes: the tasks.Episode [B] (the start's object height, the true goal).
      final: closed_loop.Tracker.final as numpy: the final frame's obj_x, obj_y, mask_x,
        mask_y [B].
      task: the task's name.
    """
    b = actions.shape[0]
    if task == "reach":
        return [dict.fromkeys(("model_outcome_err_m", "model_goal_err_m", "goal_decode_err_m",
                               "mask_xy_err_m")) for _ in range(b)]
    z = episodes.start.qpos0[:, env.facts.object_qpos_adr[0] + 2]
    pred, goal_model = jax.tree.map(np.asarray, predicted_outcome(
        model, env.render.camera, x0, jnp.asarray(actions), jnp.asarray(frames), goal_x, z,
        env.frame_dt))
    xy = lambda a, c: np.stack([final[a], final[c]], axis=-1)  # noqa: E731
    final_xy, final_mask_xy = xy("obj_x", "obj_y"), xy("mask_x", "mask_y")
    norm = lambda a, c: np.linalg.norm(a - c, axis=-1)  # noqa: E731
    fields = {"model_outcome_err_m": norm(pred, final_xy),
              "model_goal_err_m": norm(pred, goal_model),
              "goal_decode_err_m": norm(goal_model, np.asarray(episodes.goal.obj_xy)),
              "mask_xy_err_m": norm(final_mask_xy, final_xy)}
    return [{k: (float(v[i]) if np.isfinite(v[i]) else None) for k, v in fields.items()}
            for i in range(b)]


def failure_class(record: dict, oracle_success: bool | None, pos_tol_m: float) -> str | None:
    """The class (module docstring) of a failed episode's record; None for a success."""
    if record["success"]:
        return None
    if record["status"] != 0:
        return "sim"
    if oracle_success is None:
        return "unknown"
    if not oracle_success:
        return "task"
    miss = record.get("model_outcome_err_m")
    if miss is None:
        return "unknown"
    return "model" if miss > pos_tol_m else "planner"


def classify(records: Sequence[dict], oracle: dict[int, bool], pos_tol_m: float
             ) -> dict[str, int]:
    """{class: count} over a setup's failed episodes, given {index: oracle success}."""
    counts = dict.fromkeys(CLASSES, 0)
    for r in records:
        c = failure_class(r, oracle.get(r["index"]), pos_tol_m)
        if c is not None:
            counts[c] += 1
    return counts


__all__ = ["CLASSES", "classify", "failure_class", "mask_xy", "outcome_fields",
           "predicted_outcome"]
