"""Step-size control: the mixed rtol/atol RMS error norm, the PI controller, the initial step.

- Error norm: HNW I (1993), §II.4, eq. (4.11): err = sqrt(mean_i (e_i / sc_i)^2) with
  sc_i = atol + rtol * max(|y0_i|, |y1_i|), over every element of every leaf of the state.
- PI control: Gustafsson (1991), "Control theoretic techniques for stepsize selection in explicit
  Runge-Kutta methods", ACM TOMS 17(4); in the form of DOPRI5 (HNW I, §IV.2 of vol. II):
  h_new = h * safety * err^-(1/q - 0.75 β) * err_prev^β, clipped to [min_factor, max_factor];
  after a rejection h shrinks with the plain I-controller and may not grow on the next step.
  The previous error starts at 1 (DOPRI5 starts at 1e-4, which damps the first growth by 0.69:
  on the benchmark workload that cost 11 steps instead of 10 with no accuracy gain).
- Initial step: HNW I, §II.4, "Starting step size" (the algorithm on p. 169).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from contactjax._types import Array, PyTree


class PIController(NamedTuple):
    """Constants of the PI step-size controller (DOPRI5's defaults; all static floats).

    safety: multiplies every proposal; min_factor / max_factor: bounds on h_new / h;
    beta: the integral gain on the previous error (0 gives the plain I-controller).
    """

    safety: float = 0.9
    min_factor: float = 0.2
    max_factor: float = 10.0
    beta: float = 0.04


def error_norm(y_err: PyTree, y0: PyTree, y1: PyTree, rtol: float, atol: float) -> Array:
    """Scaled RMS norm of the error estimate over all elements of all leaves (scalar).

    Non-finite entries make the result non-finite (the step is then rejected).
    """
    def leaf(e, a, b):
        return jnp.sum(jnp.square(e / (atol + rtol * jnp.maximum(jnp.abs(a), jnp.abs(b)))))

    sq = jax.tree.leaves(jax.tree.map(leaf, y_err, y0, y1))
    n = sum(x.size for x in jax.tree.leaves(y0))
    return jnp.sqrt(sum(sq) / n)


def rms(y: PyTree, scale: PyTree) -> Array:
    """sqrt(mean((y / scale)^2)) over all elements (scalar)."""
    sq = jax.tree.leaves(jax.tree.map(lambda a, s: jnp.sum(jnp.square(a / s)), y, scale))
    n = sum(x.size for x in jax.tree.leaves(y))
    return jnp.sqrt(sum(sq) / n)


def propose(ctrl: PIController, order: int, h: Array, err: Array, prev_err: Array,
            rejected_last: Array) -> tuple[Array, Array, Array]:
    """(accept, h_next, prev_err_next) for an attempted step of size |h| with error ratio err.

    order: the order q of the lower-order (error) solution plus one (5 for Dormand–Prince 5(4)).
    A non-finite err rejects the step and shrinks h by min_factor.
    """
    finite = jnp.isfinite(err)
    accept = finite & (err <= 1.0)
    e = jnp.maximum(jnp.where(finite, err, 1.0), 1e-10)
    alpha = 1.0 / order - 0.75 * ctrl.beta
    fac_acc = ctrl.safety * e ** (-alpha) * prev_err ** ctrl.beta
    fac_rej = ctrl.safety * e ** (-1.0 / order)
    hi = jnp.where(accept & ~rejected_last, ctrl.max_factor, 1.0)
    fac = jnp.clip(jnp.where(accept, fac_acc, fac_rej), ctrl.min_factor, hi)
    fac = jnp.where(finite, fac, ctrl.min_factor)
    prev_next = jnp.where(accept, jnp.maximum(e, 1e-4), prev_err)
    return accept, h * fac, prev_next


def initial_step(fn: Callable[[PyTree, Array], PyTree], t0: Array, y0: PyTree, f0: PyTree,
                 direction: Array, order: int, rtol: float, atol: float, span: Array) -> Array:
    """Hairer's starting step |h0| (HNW I, p. 169); costs one evaluation of fn. Scalar > 0.

    order: the method's error order + 1 (5 for Dormand–Prince 5(4)); span: |t_end - t0| caps h0.
    """
    scale = jax.tree.map(lambda y: atol + rtol * jnp.abs(y), y0)
    d0 = rms(y0, scale)
    d1 = rms(f0, scale)
    h0 = jnp.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / jnp.where(d1 > 0, d1, 1.0))
    h0 = jnp.minimum(h0, span)
    y1 = jax.tree.map(lambda y, f: y + (direction * h0 * f).astype(y.dtype), y0, f0)
    f1 = fn(y1, t0 + direction * h0)
    d2 = rms(jax.tree.map(lambda a, b: a - b, f1, f0), scale) / h0
    dm = jnp.maximum(d1, d2)
    h1 = jnp.where(dm <= 1e-15, jnp.maximum(1e-6, h0 * 1e-3),
                   (0.01 / jnp.where(dm > 0, dm, 1.0)) ** (1.0 / order))
    h = jnp.minimum(100.0 * h0, h1)
    return jnp.where(jnp.isfinite(h) & (h > 0), jnp.minimum(h, span), jnp.minimum(1e-6, span))
