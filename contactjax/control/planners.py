"""Receding-horizon planners over any model: CEM, MPPI, gradient shooting and CEM -> gradient.

A planner sees the model only through an objective, the cost of candidate action sequences:

    objective = make_objective(model_fn, cost_fn, x0, goal)
    #   model_fn(x0, actions [N, T, A]) -> predicted states (a pytree, leading [N, T + 1])
    #   cost_fn(states, actions [N, T, A], goal) -> [N] costs
    result = plan(cfg, objective, mean0, key)      # mean0 [T, A]: the warm start
    mean0 = shift(result.actions, cfg.execute)     # the next step's warm start

so the learned residual model, the black box (a latent rollout, control/latent.py) and the true
MJX dynamics (control/oracle.py) share this code. Every function is pure and jit/vmap-able
(vmap over episodes); each CEM / MPPI iteration is one batched call of the objective.

  cem       cross-entropy method (Rubinstein 1999; de Boer et al. 2005): sample from
            N(mean, std^2) clipped to [-1, 1], refit mean and std to the `elites` lowest
            costs, blended with the previous by `momentum`; returns the lowest-cost sequence
            seen (the warm start is sample 0 of every iteration, so a plan never gets worse).
  mppi      model-predictive path integral control (Williams et al. 2017) in TD-MPC2's form
            (Hansen et al. 2024): the elites weighted by exp(-(cost - min) / (temperature *
            gap)), gap = the elites' mean cost minus their minimum (scale-free), give the new
            mean and std; returns the final mean.
  grad      shooting by gradient descent on the action sequence: u = tanh(z) keeps it in
            (-1, 1), Adam (Kingma & Ba 2015; contactjax.nn.optim) with a cosine-decayed rate;
            the gradient comes through the model (for a latent model, the ODE solver's
            adjoint); returns the lowest-cost iterate.
  cem_grad  cem, then grad started from its plan.

Non-finite costs (a failed ODE solve, a diverged simulation) count as +inf: such a sequence is
never an elite and never returned.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from contactjax._types import Array, PRNGKey
from contactjax.config import PlannerConfig
from contactjax.nn import optim

Objective = Callable[[Array], Array]
"""objective(actions [N, T, A]) -> costs [N]."""

BIG = 1e30  # the cost of a non-finite rollout
TANH_EDGE = 1.0 - 1e-3  # warm starts are clipped to this before atanh


class PlanResult(NamedTuple):
    """A planner's output: actions [T, A] in [-1, 1]; cost [] of those actions."""

    actions: Array
    cost: Array


def make_objective(model_fn: Callable[[Any, Array], Any],
                   cost_fn: Callable[[Any, Array, Any], Array], x0: Any, goal: Any) -> Objective:
    """The objective of a model and a cost from state x0 toward `goal` (module docstring)."""
    def objective(actions: Array) -> Array:
        return cost_fn(model_fn(x0, actions), actions, goal)

    return objective


def _finite(c: Array) -> Array:
    return jnp.where(jnp.isfinite(c), c, BIG)


def _sample(key: PRNGKey, mean: Array, std: Array, n: int) -> Array:
    """[n, T, A] clipped Gaussian samples; sample 0 is the mean itself."""
    eps = jax.random.normal(key, (n, *mean.shape), mean.dtype)
    a = jnp.clip(mean + std * eps, -1.0, 1.0)
    return a.at[0].set(jnp.clip(mean, -1.0, 1.0))


def _elites(cfg: PlannerConfig, a: Array, c: Array) -> tuple[Array, Array]:
    """(elite sequences [k, T, A], their costs [k]), lowest cost first."""
    neg, idx = jax.lax.top_k(-c, cfg.elites)
    return a[idx], -neg


def cem(cfg: PlannerConfig, objective: Objective, mean0: Array, key: PRNGKey) -> PlanResult:
    """The cross-entropy method (module docstring).

    Args:
      cfg: samples, elites, iterations, init_std, min_std, momentum.
      objective: costs [N] of action sequences [N, T, A].
      mean0: [T, A] warm start; key: PRNG key.
    """
    def it(carry, k):
        mean, std, best_a, best_c = carry
        a = _sample(k, mean, std, cfg.samples)
        c = _finite(objective(a))
        el, el_c = _elites(cfg, a, c)
        m = cfg.momentum
        mean = m * mean + (1 - m) * el.mean(axis=0)
        std = jnp.maximum(m * std + (1 - m) * el.std(axis=0), cfg.min_std)
        better = el_c[0] < best_c
        return (mean, std, jnp.where(better, el[0], best_a),
                jnp.where(better, el_c[0], best_c)), None

    std0 = jnp.full_like(mean0, cfg.init_std)
    init = (mean0, std0, jnp.clip(mean0, -1.0, 1.0), jnp.asarray(BIG, mean0.dtype))
    (_, _, best_a, best_c), _ = jax.lax.scan(it, init, jax.random.split(key, cfg.iterations))
    return PlanResult(best_a, best_c)


def mppi(cfg: PlannerConfig, objective: Objective, mean0: Array, key: PRNGKey) -> PlanResult:
    """MPPI with elites, TD-MPC2's form (module docstring); same arguments as `cem`."""
    def it(carry, k):
        mean, std = carry
        a = _sample(k, mean, std, cfg.samples)
        el, el_c = _elites(cfg, a, _finite(objective(a)))
        # temperature in units of the elites' mean cost gap, so one setting serves costs of
        # any scale (latent spaces of different models, the oracle's metric costs)
        gap = jnp.maximum(jnp.mean(el_c) - el_c[0], 1e-12)
        w = jax.nn.softmax(-(el_c - el_c[0]) / (cfg.temperature * gap))[:, None, None]
        new_mean = jnp.sum(w * el, axis=0)
        new_std = jnp.sqrt(jnp.sum(w * jnp.square(el - new_mean), axis=0))
        m = cfg.momentum
        return (m * mean + (1 - m) * new_mean,
                jnp.maximum(m * std + (1 - m) * new_std, cfg.min_std)), None

    std0 = jnp.full_like(mean0, cfg.init_std)
    (mean, _), _ = jax.lax.scan(it, (mean0, std0), jax.random.split(key, cfg.iterations))
    mean = jnp.clip(mean, -1.0, 1.0)
    return PlanResult(mean, _finite(objective(mean[None]))[0])


def gradient(cfg: PlannerConfig, objective: Objective, mean0: Array,
             key: PRNGKey | None = None) -> PlanResult:
    """Gradient shooting on u = tanh(z) with Adam (module docstring); `key` is unused."""
    del key
    with jax.ensure_compile_time_eval():  # adam checks its hyper-parameters on the host
        opt = optim.adam(cfg.grad_lr, schedule=optim.warmup_cosine(0, cfg.grad_iterations))
    f = lambda z: objective(jnp.tanh(z)[None])[0]  # noqa: E731
    value_and_grad = jax.value_and_grad(f)

    def it(carry, _):
        z, s, best_a, best_c = carry
        c, g = value_and_grad(z)
        c = _finite(c)
        better = c < best_c
        best_a, best_c = jnp.where(better, jnp.tanh(z), best_a), jnp.where(better, c, best_c)
        z, s, _ = opt.update(g, s, z)
        return (z, s, best_a, best_c), None

    z0 = jnp.arctanh(jnp.clip(mean0, -TANH_EDGE, TANH_EDGE))
    init = (z0, opt.init(z0), jnp.tanh(z0), jnp.asarray(BIG, mean0.dtype))
    (z, _, best_a, best_c), _ = jax.lax.scan(it, init, None, length=cfg.grad_iterations)
    c_last = _finite(f(z))
    last_better = c_last < best_c
    return PlanResult(jnp.where(last_better, jnp.tanh(z), best_a),
                      jnp.where(last_better, c_last, best_c))


def cem_gradient(cfg: PlannerConfig, objective: Objective, mean0: Array,
                 key: PRNGKey) -> PlanResult:
    """`cem`, then `gradient` from its plan."""
    first = cem(cfg, objective, mean0, key)
    refined = gradient(cfg, objective, first.actions)
    better = refined.cost < first.cost
    return PlanResult(jnp.where(better, refined.actions, first.actions),
                      jnp.minimum(refined.cost, first.cost))


PLANNERS: dict[str, Callable[..., PlanResult]] = {
    "cem": cem, "mppi": mppi, "grad": gradient, "cem_grad": cem_gradient}


def plan(cfg: PlannerConfig, objective: Objective, mean0: Array, key: PRNGKey) -> PlanResult:
    """The planner cfg.kind names (cem, mppi, grad, cem_grad) on `objective`.

    Args:
      cfg: a PlannerConfig.
      objective: costs [N] of action sequences [N, T, A] (`make_objective`).
      mean0: [T, A] warm start, T = cfg.horizon.
      key: PRNG key.

    Returns:
      PlanResult(actions [T, A] in [-1, 1], cost []).

    Raises:
      TypeError: cfg is not a PlannerConfig.
      ValueError: mean0 is not [cfg.horizon, A].
    """
    if not isinstance(cfg, PlannerConfig):
        raise TypeError(f"cfg: expected a PlannerConfig, got {type(cfg).__name__}")
    if jnp.ndim(mean0) != 2 or jnp.shape(mean0)[0] != cfg.horizon:
        raise ValueError(f"mean0: expected shape [horizon={cfg.horizon}, A], got "
                         f"{jnp.shape(mean0)}")
    return PLANNERS[cfg.kind](cfg, objective, mean0, key)


def shift(actions: Array, n: int) -> Array:
    """The warm start after executing the first n of actions [T, A]: the rest, then the last
    action repeated n times."""
    if not 0 <= n <= actions.shape[0]:
        raise ValueError(f"n={n} is invalid; expected 0 <= n <= {actions.shape[0]}")
    if n == 0:
        return actions
    tail = jnp.broadcast_to(actions[-1], (n, actions.shape[-1]))
    return jnp.concatenate([actions[n:], tail], axis=0)


__all__ = ["BIG", "Objective", "PLANNERS", "PlanResult", "cem", "cem_gradient", "gradient",
           "make_objective", "mppi", "plan", "shift"]
