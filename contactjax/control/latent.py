"""A learned model as a planner's model: latent rollouts and the latent goal cost.

Everything goes through the public model API (`contactjax.encode / rollout / decode /
split_state`), so the gated residual model and the black box, or any other `api.Model`, plan
the same way:

    goal = goal_of(model, episode.goal_frames)      # LatentGoal [B]
    model_fn = rollout_fn(model, action_dt)         # (x0 [D], u [N, T, A]) -> [N, T+1, D]
    cost_fn = cost_fn_of(model, cost)               # (x, u, goal) -> [N]

A planned action is held for `action_dt` seconds (PlannerConfig.action_repeat frames), so the
latent ODE is solved on the planner's own time grid, one control interval per action; all N
candidate sequences are one batched solve (`api.rollout` of x0 [N, D]).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from contactjax._types import Array
from contactjax.config import CostConfig
from contactjax.model import api


class LatentGoal(NamedTuple):
    """The goal in the model's terms: x [..., 2d] the goal latent; mask_m, mask_e [..., H, W]
    its decoded mask probabilities (for CostConfig.mask_weight)."""

    x: Array
    mask_m: Array
    mask_e: Array


def goal_of(model: api.Model, goal_frames: Array) -> LatentGoal:
    """Encodes goal frames [B, K, H, W, C] into LatentGoal [B]."""
    x = api.encode(model, goal_frames)
    dec = api.decode(model, x)
    return LatentGoal(x=x, mask_m=dec.mask_m, mask_e=dec.mask_e)


def with_solver(model: api.Model, ode: str) -> api.Model:
    """The model with its latent solver for planning: "model" (unchanged) or "rk4" (one RK4
    step per control interval)."""
    if ode == "model":
        return model
    if ode != "rk4":
        raise ValueError(f"ode={ode!r} is invalid; expected 'model' or 'rk4'")
    spec = model.spec
    solver = dataclasses.replace(spec.ode, method="rk4", rk4_substeps=1)
    return dataclasses.replace(model, spec=dataclasses.replace(spec, ode=solver))


def rollout_fn(model: api.Model, action_dt: float) -> Callable[[Array, Array], Array]:
    """The planner's model: (x0 [2d], actions [N, T, A]) -> latents [N, T + 1, 2d].

    A failed solve leaves NaN at the times it did not reach (api.rollout under jit), which the
    planners count as infinite cost.
    """
    def model_fn(x0: Array, actions: Array) -> Array:
        n, t = actions.shape[:2]
        ts = np.arange(t + 1, dtype=np.float32) * np.float32(action_dt)
        return api.rollout(model, jnp.broadcast_to(x0, (n, x0.shape[-1])), actions, ts).x

    return model_fn


def time_weights(horizon: int, terminal_weight: float) -> Array:
    """[T] weights of the planned times 1..T: 1, ..., 1, terminal_weight, summing to 1."""
    w = np.ones(horizon, np.float32)
    w[-1] = terminal_weight
    return jnp.asarray(w / w.sum())


def cost_fn_of(model: api.Model, cost: CostConfig) -> Callable[[Array, Array, LatentGoal], Array]:
    """The latent cost (CostConfig's docstring): (x [N, T+1, 2d], u [N, T, A], goal) -> [N]."""
    def cost_fn(x: Array, actions: Array, goal: LatentGoal) -> Array:
        x_m, x_e = api.split_state(model, x[:, 1:])
        g_m, g_e = api.split_state(model, goal.x)
        d = model.spec.latent_dim
        per_t = (cost.w_m * jnp.sum(jnp.square(x_m - g_m), -1)
                 + cost.w_e * jnp.sum(jnp.square(x_e - g_e), -1)) / d  # [N, T]
        c = per_t @ time_weights(actions.shape[1], cost.terminal_weight)
        c = c + cost.action_weight * jnp.mean(jnp.square(actions), axis=(1, 2))
        if cost.mask_weight > 0:
            dec = api.decode(model, x[:, -1])
            c = c + cost.mask_weight * (
                cost.w_m * jnp.mean(jnp.square(dec.mask_m - goal.mask_m), axis=(-2, -1))
                + cost.w_e * jnp.mean(jnp.square(dec.mask_e - goal.mask_e), axis=(-2, -1)))
        return c

    return cost_fn


def predicted_masks(model: api.Model, x: Array) -> Array:
    """[..., 2, H, W] decoded (manipulator, object) mask probabilities of latents x [..., 2d]."""
    dec = api.decode(model, x)
    return jnp.stack([dec.mask_m, dec.mask_e], axis=-3)


__all__ = ["LatentGoal", "cost_fn_of", "goal_of", "predicted_masks", "rollout_fn",
           "time_weights", "with_solver"]
