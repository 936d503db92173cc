"""The adaptive Dormand–Prince loop shared by every solve mode (forward, adjoints, controls).

One attempted step per loop iteration: the RK step, the error norm, the PI decision, the dense
output written to every save time the accepted step passed, the statistics and the status. The same
body runs in a `lax.while_loop` (forward only, and the custom-VJP modes) or in a bounded
`lax.scan` with `lax.cond` skipping finished iterations (reverse-mode differentiable: "direct").

The vector field here is `vf(y, t, seg, args)`; `seg` is the number of save times the solver has
landed on so far (the control interval when integrating across controls).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from contactjax._types import Array, PyTree
from contactjax.ode.controller import PIController, error_norm, initial_step, propose
from contactjax.ode.dopri5 import DOPRI5, ButcherTableau, dense_weights
from contactjax.ode.runge_kutta import combine, rk_stages, rk_step, weighted_sum

# Result codes (Solution.status). Anything non-zero is a failure.
SUCCESS = 0
MAX_STEPS_REACHED = 1
STEP_SIZE_UNDERFLOW = 2
NONFINITE = 3
INVALID_TS = 4
TOLERANCE_EXCEEDED = 5  # fixed stepping only: the embedded error estimate exceeded rtol/atol

STATUS_MESSAGES = {
    SUCCESS: "success",
    MAX_STEPS_REACHED: "max_steps reached before the last save time (increase max_steps, loosen "
                       "rtol/atol, or the problem is stiff for an explicit solver)",
    STEP_SIZE_UNDERFLOW: "the step size underflowed (the solution is blowing up or the problem "
                         "is too stiff for an explicit solver)",
    NONFINITE: "a NaN or inf appeared in the state or the vector field",
    INVALID_TS: "ts is not strictly monotone",
    TOLERANCE_EXCEEDED: "a fixed step's embedded error estimate exceeded the tolerance (stats."
                        "max_error > 1): raise steps_per_interval or use adaptive stepping",
}

VF = Callable[[PyTree, Array, Array, Any], PyTree]


class Stats(NamedTuple):
    """Solver statistics (int32 scalars, or [B] under vmap).

    num_steps: attempted steps; num_accepted / num_rejected: their split;
    num_fevals: evaluations of the vector field;
    max_error: float, the largest scaled error norm (`controller.error_norm`) of the steps kept:
      <= 1 for the adaptive methods, > 1 flags TOLERANCE_EXCEEDED for fixed stepping, NaN for
      RK4 (no error estimate).
    """

    num_steps: Array
    num_accepted: Array
    num_rejected: Array
    num_fevals: Array
    max_error: Array


class Solution(NamedTuple):
    """What a solve returns; every field can be read inside jit.

    ys: pytree like y0 with a leading [N] axis: y at every ts (NaN where the solve failed before
        reaching that time); status: int32 result code (0 success, see STATUS_MESSAGES);
    stats: Stats; t_final: the time the solver reached (ts[-1] on success).
    """

    ys: PyTree
    status: Array
    stats: Stats
    t_final: Array


class Record(NamedTuple):
    """Accepted steps stored by the checkpoint adjoint's forward pass (M = max_steps).

    t: [M] step start times; h: [M] signed step sizes; y: pytree with leading [M], the states at
    step starts; seg: [M] int32 segment of each step; save_step: [N] int32 index of the accepted
    step whose dense output gave ys[i] (-1: ys[0] = y0 itself, or never reached);
    save_theta: [N] θ of that interpolation; n_accepted: int32.
    """

    t: Array
    h: Array
    y: PyTree
    seg: Array
    save_step: Array
    save_theta: Array
    n_accepted: Array


class _State(NamedTuple):
    t: Array
    y: PyTree
    f: PyTree
    h: Array  # |h| proposed for the next attempt
    prev_err: Array
    rejected_last: Array
    seg: Array
    next_i: Array  # index of the next save time to land on (land mode)
    ys: PyTree
    done: Array
    status: Array
    stats: Stats
    record: Record | None


class Options(NamedTuple):
    """Static options of one adaptive solve (hashable)."""

    rtol: float
    atol: float
    max_steps: int
    controller: PIController = PIController()  # noqa: B008 - immutable NamedTuple
    land: bool = False  # step exactly onto every save time (else: dense output)
    reset: bool = False  # re-evaluate f after landing (the state or vector field jumps there)
    # an embedded FSAL pair; dense output (land=False with save) needs DOPRI5
    tableau: ButcherTableau = DOPRI5


def _where(c: Array, a: PyTree, b: PyTree) -> PyTree:
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def _all_finite(tree: PyTree) -> Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def integrate(vf: VF, y0: PyTree, ts: Array, args: Any, opts: Options, *,
              loop: str = "while", save: bool = True, record: bool = False,
              jump: Callable[[PyTree, Array], PyTree] | None = None,
              ) -> tuple[Solution, PyTree, Record | None]:
    """Adaptive Dormand–Prince 5(4) from ts[0] through ts[-1].

    Args:
      vf: vf(y, t, seg, args) -> dy/dt, a pytree like y.
      y0: initial state pytree; ts: [N] strictly monotone save times (N >= 2), y0's dtype.
      args: passed to vf; opts: Options.
      loop: "while" (lax.while_loop) or "scan" (bounded lax.scan, reverse-mode differentiable;
        the controller's decisions are then held constant under differentiation).
      save: fill Solution.ys; record: also return the accepted steps (checkpoint adjoint).
      jump: jump(y, i) applied when landing on ts[i] (land mode), e.g. the adjoint's cotangent.

    Returns:
      (Solution, final state y, Record or None).
    """
    tab = opts.tableau
    if tab != DOPRI5 and not opts.land and (save or record):
        raise ValueError("integrate: dense output needs the Dormand–Prince tableau (land on "
                         "every save time with another pair)")
    if tab.b_err is None or not tab.fsal:
        raise ValueError("integrate: the tableau must be an embedded FSAL pair")
    n = ts.shape[0]
    dtype = ts.dtype
    eps = jnp.finfo(dtype).eps
    t0, t_end = ts[0], ts[-1]
    direction = jnp.where(t_end >= t0, 1.0, -1.0).astype(dtype)
    span = jnp.abs(t_end - t0)
    seg0 = jnp.zeros((), jnp.int32)
    ctrl = opts.controller

    def fn(y, t, seg):
        return vf(y, t, seg, args)

    f0 = fn(y0, t0, seg0)
    h0 = initial_step(lambda y, t: fn(y, t, seg0), t0, y0, f0, direction, tab.order,
                      opts.rtol, opts.atol, span)
    h0 = lax.stop_gradient(h0)
    ok_ts = jnp.all(direction * jnp.diff(ts) > 0)
    status0 = jnp.where(~ok_ts, INVALID_TS,
                        jnp.where(_all_finite(f0), SUCCESS, NONFINITE)).astype(jnp.int32)
    ys0 = None
    if save:
        ys0 = jax.tree.map(
            lambda y: jnp.full((n, *y.shape), jnp.nan, y.dtype).at[0].set(y), y0)
    rec0 = None
    if record:
        m = opts.max_steps
        rec0 = Record(
            t=jnp.zeros((m,), dtype), h=jnp.zeros((m,), dtype),
            y=jax.tree.map(lambda y: jnp.zeros((m, *y.shape), y.dtype), y0),
            seg=jnp.zeros((m,), jnp.int32), save_step=jnp.full((n,), -1, jnp.int32),
            save_theta=jnp.zeros((n,), dtype), n_accepted=jnp.zeros((), jnp.int32))
    i32 = jnp.int32
    s0 = _State(
        t=t0, y=y0, f=f0, h=h0.astype(dtype), prev_err=jnp.asarray(1.0, dtype),
        rejected_last=jnp.array(False), seg=seg0, next_i=jnp.ones((), i32), ys=ys0,
        done=status0 != SUCCESS, status=status0,
        stats=Stats(jnp.zeros((), i32), jnp.zeros((), i32), jnp.zeros((), i32),
                    jnp.asarray(2, i32), jnp.zeros((), dtype)),
        record=rec0)
    idx = jnp.arange(n)
    per_step_fevals = len(tab.c) - 1 + (1 if opts.reset else 0)
    # Landing with a reset needs f twice at the step's end: the FSAL stage f(t+h, y1) for the
    # error estimate, and f after the landing (jumped state, next interval) for the next step.
    # Both depend on y1 alone (b_s = 0), so they run as one batched evaluation: a step has 6
    # sequential evaluations instead of 7 (the GPU cost of a small f is its launches).
    pair_last = opts.land and opts.reset  # every pair here is FSAL (checked above)

    def attempt(s: _State) -> _State:
        target = ts[s.next_i] if opts.land else t_end
        remaining = direction * (target - s.t)
        tiny = 8 * eps * jnp.maximum(jnp.abs(s.t), jnp.abs(target))
        lands = s.h + tiny >= remaining
        h_use = jnp.where(lands, remaining, s.h)
        hs = direction * h_use
        if pair_last:
            ks = rk_stages(lambda y, t: fn(y, t, s.seg), s.t, s.y, s.f, hs, tab,
                           n_stages=len(tab.c) - 1)
            y1 = combine(s.y, hs, tab.b, ks)
            y_jump = jump(y1, s.next_i) if jump is not None else y1
            # the reset value is used only where the step lands, i.e. at (target, seg + 1)
            pair = jax.vmap(fn)(jax.tree.map(lambda a, b: jnp.stack([a, b]), y1, y_jump),
                                jnp.stack([s.t + hs, target]),
                                jnp.stack([s.seg, jnp.minimum(s.seg + 1, n - 2)]))
            ks.append(jax.tree.map(lambda v: v[0], pair))
            f_reset = jax.tree.map(lambda v: v[1], pair)
            y_err = weighted_sum(hs, tab.b_err, ks)
        else:
            y1, y_err, ks = rk_step(lambda y, t: fn(y, t, s.seg), s.t, s.y, s.f, hs, tab)
        err = error_norm(y_err, s.y, y1, opts.rtol, opts.atol)
        err = lax.stop_gradient(err)
        accept, h_next, prev_err = propose(ctrl, tab.order, h_use, err, s.prev_err,
                                           s.rejected_last)
        h_next = jnp.where(accept & lands, jnp.maximum(h_next, s.h), h_next)
        t1 = jnp.where(lands, target, s.t + hs)
        landed = accept & lands
        finished = landed & (s.next_i == n - 1) if opts.land else landed

        ys = s.ys
        rec = s.record
        if opts.land:
            mask = landed & (idx == s.next_i)
            theta = jnp.ones((n,), dtype)
        else:
            mask = accept & (direction * (ts - s.t) > 0) & (direction * (ts - t1) <= 0)
            theta = jnp.clip((ts - s.t) / hs, 0.0, 1.0)
        if save:
            if opts.land:
                ys = jax.tree.map(
                    lambda buf, v: jnp.where(mask.reshape((n,) + (1,) * v.ndim), v[None], buf),
                    ys, y1)
            else:
                w = dense_weights(theta) * mask[:, None]  # [N, 7]

                def write(buf, y, *kl):
                    shape = (n,) + (1,) * y.ndim
                    acc = w[:, 0].reshape(shape) * kl[0][None]
                    for j in range(1, len(kl)):
                        if j == 1:  # w_2 == 0 for Dormand–Prince
                            continue
                        acc = acc + w[:, j].reshape(shape) * kl[j][None]
                    val = y[None] + (hs * acc).astype(y.dtype)
                    return jnp.where(mask.reshape(shape), val, buf)

                ys = jax.tree.map(write, ys, s.y, *ks)
        if record:
            k = rec.n_accepted
            rec = Record(
                t=rec.t.at[k].set(s.t), h=rec.h.at[k].set(hs),
                y=jax.tree.map(lambda b, v: b.at[k].set(v), rec.y, s.y),
                seg=rec.seg.at[k].set(s.seg),
                save_step=jnp.where(mask, k, rec.save_step),
                save_theta=jnp.where(mask, theta, rec.save_theta),
                n_accepted=k + accept.astype(i32))

        y_new = _where(accept, y1, s.y)
        t_new = jnp.where(accept, t1, s.t)
        seg_new = s.seg + landed.astype(i32) if opts.land else s.seg
        if jump is not None:
            y_new = _where(landed, y_jump if pair_last else jump(y1, s.next_i), y_new)
        f_new = _where(accept, ks[-1], s.f)
        if pair_last:
            f_new = _where(landed, f_reset, f_new)
        elif opts.reset:
            f_new = _where(landed, fn(y_new, t_new, jnp.minimum(seg_new, n - 2)), f_new)

        stats = Stats(s.stats.num_steps + 1, s.stats.num_accepted + accept.astype(i32),
                      s.stats.num_rejected + (~accept).astype(i32),
                      s.stats.num_fevals + per_step_fevals,
                      jnp.where(accept, jnp.maximum(s.stats.max_error, err),
                                s.stats.max_error).astype(dtype))
        h_min = 8 * eps * jnp.maximum(jnp.abs(s.t), jnp.abs(t1))
        underflow = ~finished & (h_next < h_min)
        exhausted = ~finished & ~underflow & (stats.num_steps >= opts.max_steps)
        finite = jnp.isfinite(err)
        status = jnp.where(underflow, jnp.where(finite, STEP_SIZE_UNDERFLOW, NONFINITE),
                           jnp.where(exhausted, MAX_STEPS_REACHED, s.status)).astype(i32)
        return _State(
            t=t_new, y=y_new, f=f_new, h=lax.stop_gradient(h_next.astype(dtype)),
            prev_err=prev_err, rejected_last=~accept, seg=seg_new,
            next_i=s.next_i + landed.astype(i32) if opts.land else s.next_i,
            ys=ys, done=finished | underflow | exhausted, status=status, stats=stats, record=rec)

    if loop == "while":
        s = lax.while_loop(lambda s: ~s.done, attempt, s0)
    elif loop == "scan":
        def body(s, _):
            return lax.cond(s.done, lambda s: s, attempt, s), None

        s, _ = lax.scan(body, s0, None, length=opts.max_steps)
    else:  # pragma: no cover - internal
        raise ValueError(f"loop must be 'while' or 'scan', got {loop!r}")
    return Solution(ys=s.ys, status=s.status, stats=s.stats, t_final=s.t), s.y, s.record
