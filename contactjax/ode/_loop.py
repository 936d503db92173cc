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


class _Ctx(NamedTuple):
    """What every attempted step reads: the field, the save times and the static choices."""

    fn: Callable[[PyTree, Array, Array], PyTree]  # fn(y, t, seg) = vf(y, t, seg, args)
    ts: Array
    t_end: Array
    idx: Array  # arange(N)
    direction: Array  # +1 forward in time, -1 backward
    opts: Options
    save: bool
    record: bool
    jump: Callable[[PyTree, Array], PyTree] | None
    # Landing with a reset needs f twice at the step's end: the FSAL stage f(t+h, y1) for the
    # error estimate, and f after the landing (jumped state, next interval) for the next step.
    # Both depend on y1 alone (b_s = 0), so they run as one batched evaluation: a step has 6
    # sequential evaluations instead of 7 (the GPU cost of a small f is its launches).
    pair_last: bool

    @property
    def n(self) -> int:
        return self.ts.shape[0]

    @property
    def eps(self) -> Any:
        return jnp.finfo(self.ts.dtype).eps


class _Trial(NamedTuple):
    """One attempted step: where it aims, its size, its result and error estimate."""

    target: Array  # the next save time (land mode) or ts[-1]
    lands: Array  # the step was clipped to end on target
    h_use: Array  # |h| of this attempt
    hs: Array  # signed h
    y1: PyTree
    y_err: PyTree
    ks: list
    y_jump: PyTree | None  # jump(y1) (pair_last only)
    f_reset: PyTree | None  # f after the landing (pair_last only)


class _Decision(NamedTuple):
    """The controller's verdict on a trial."""

    err: Array
    accept: Array
    h_next: Array
    prev_err: Array
    t1: Array  # the step's end time
    landed: Array
    finished: Array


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
    _check_tableau(opts, save or record)
    c, s0 = _setup(vf, y0, ts, args, opts, save=save, record=record, jump=jump)
    if loop == "while":
        s = lax.while_loop(lambda s: ~s.done, lambda s: _attempt(c, s), s0)
    elif loop == "scan":
        def body(s, _):
            return lax.cond(s.done, lambda s: s, lambda s: _attempt(c, s), s), None

        s, _ = lax.scan(body, s0, None, length=opts.max_steps)
    else:  # pragma: no cover - internal
        raise ValueError(f"loop must be 'while' or 'scan', got {loop!r}")
    return Solution(ys=s.ys, status=s.status, stats=s.stats, t_final=s.t), s.y, s.record


def _check_tableau(opts: Options, interpolates: bool) -> None:
    """Dense output needs DOPRI5's weights; every loop step needs an embedded FSAL pair."""
    tab = opts.tableau
    if tab != DOPRI5 and not opts.land and interpolates:
        raise ValueError("integrate: dense output needs the Dormand–Prince tableau (land on "
                         "every save time with another pair)")
    if tab.b_err is None or not tab.fsal:
        raise ValueError("integrate: the tableau must be an embedded FSAL pair")


def _setup(vf: VF, y0: PyTree, ts: Array, args: Any, opts: Options, *, save: bool,
           record: bool, jump: Callable | None) -> tuple[_Ctx, _State]:
    """The loop's context and its first state: f0, Hairer's initial step, empty buffers."""
    n = ts.shape[0]
    dtype = ts.dtype
    t0, t_end = ts[0], ts[-1]
    direction = jnp.where(t_end >= t0, 1.0, -1.0).astype(dtype)
    span = jnp.abs(t_end - t0)
    seg0 = jnp.zeros((), jnp.int32)

    def fn(y, t, seg):
        return vf(y, t, seg, args)

    f0 = fn(y0, t0, seg0)
    h0 = initial_step(lambda y, t: fn(y, t, seg0), t0, y0, f0, direction, opts.tableau.order,
                      opts.rtol, opts.atol, span)
    h0 = lax.stop_gradient(h0)
    ok_ts = jnp.all(direction * jnp.diff(ts) > 0)
    status0 = jnp.where(~ok_ts, INVALID_TS,
                        jnp.where(_all_finite(f0), SUCCESS, NONFINITE)).astype(jnp.int32)
    ys0 = None
    if save:
        ys0 = jax.tree.map(
            lambda y: jnp.full((n, *y.shape), jnp.nan, y.dtype).at[0].set(y), y0)
    rec0 = _empty_record(y0, n, opts.max_steps, dtype) if record else None
    i32 = jnp.int32
    s0 = _State(
        t=t0, y=y0, f=f0, h=h0.astype(dtype), prev_err=jnp.asarray(1.0, dtype),
        rejected_last=jnp.array(False), seg=seg0, next_i=jnp.ones((), i32), ys=ys0,
        done=status0 != SUCCESS, status=status0,
        stats=Stats(jnp.zeros((), i32), jnp.zeros((), i32), jnp.zeros((), i32),
                    jnp.asarray(2, i32), jnp.zeros((), dtype)),
        record=rec0)
    c = _Ctx(fn=fn, ts=ts, t_end=t_end, idx=jnp.arange(n), direction=direction, opts=opts,
             save=save, record=record, jump=jump, pair_last=opts.land and opts.reset)
    return c, s0


def _empty_record(y0: PyTree, n: int, m: int, dtype: Any) -> Record:
    """A Record of M = max_steps zeroed steps and no save time interpolated yet."""
    return Record(
        t=jnp.zeros((m,), dtype), h=jnp.zeros((m,), dtype),
        y=jax.tree.map(lambda y: jnp.zeros((m, *y.shape), y.dtype), y0),
        seg=jnp.zeros((m,), jnp.int32), save_step=jnp.full((n,), -1, jnp.int32),
        save_theta=jnp.zeros((n,), dtype), n_accepted=jnp.zeros((), jnp.int32))


def _attempt(c: _Ctx, s: _State) -> _State:
    """One iteration: try a step, let the controller decide, write the outputs, advance."""
    tr = _try_step(c, s)
    d = _decide(c, s, tr)
    mask, theta = _save_points(c, s, tr, d)
    ys = _write_saves(c, s, tr, mask, theta) if c.save else s.ys
    rec = _write_record(s, tr, d, mask, theta) if c.record else s.record
    y_new, t_new, seg_new, f_new = _advance(c, s, tr, d)
    stats, status, done = _account(c, s, d)
    return _State(
        t=t_new, y=y_new, f=f_new, h=lax.stop_gradient(d.h_next.astype(c.ts.dtype)),
        prev_err=d.prev_err, rejected_last=~d.accept, seg=seg_new,
        next_i=s.next_i + d.landed.astype(jnp.int32) if c.opts.land else s.next_i,
        ys=ys, done=done, status=status, stats=stats, record=rec)


def _try_step(c: _Ctx, s: _State) -> _Trial:
    """The RK step from s.t, clipped to land on its target when it would reach it."""
    opts, tab = c.opts, c.opts.tableau
    target = c.ts[s.next_i] if opts.land else c.t_end
    remaining = c.direction * (target - s.t)
    tiny = 8 * c.eps * jnp.maximum(jnp.abs(s.t), jnp.abs(target))
    lands = s.h + tiny >= remaining
    h_use = jnp.where(lands, remaining, s.h)
    hs = c.direction * h_use
    if not c.pair_last:
        y1, y_err, ks = rk_step(lambda y, t: c.fn(y, t, s.seg), s.t, s.y, s.f, hs, tab)
        return _Trial(target, lands, h_use, hs, y1, y_err, ks, None, None)
    ks = rk_stages(lambda y, t: c.fn(y, t, s.seg), s.t, s.y, s.f, hs, tab,
                   n_stages=len(tab.c) - 1)
    y1 = combine(s.y, hs, tab.b, ks)
    y_jump = c.jump(y1, s.next_i) if c.jump is not None else y1
    # the reset value is used only where the step lands, i.e. at (target, seg + 1)
    pair = jax.vmap(c.fn)(jax.tree.map(lambda a, b: jnp.stack([a, b]), y1, y_jump),
                          jnp.stack([s.t + hs, target]),
                          jnp.stack([s.seg, jnp.minimum(s.seg + 1, c.n - 2)]))
    ks.append(jax.tree.map(lambda v: v[0], pair))
    f_reset = jax.tree.map(lambda v: v[1], pair)
    y_err = weighted_sum(hs, tab.b_err, ks)
    return _Trial(target, lands, h_use, hs, y1, y_err, ks, y_jump, f_reset)


def _decide(c: _Ctx, s: _State, tr: _Trial) -> _Decision:
    """The error norm and the PI controller's accept / next-step decision (not differentiated)."""
    opts = c.opts
    err = error_norm(tr.y_err, s.y, tr.y1, opts.rtol, opts.atol)
    err = lax.stop_gradient(err)
    accept, h_next, prev_err = propose(opts.controller, opts.tableau.order, tr.h_use, err,
                                       s.prev_err, s.rejected_last)
    # a step clipped to land may not shrink the next proposal below the unclipped one
    h_next = jnp.where(accept & tr.lands, jnp.maximum(h_next, s.h), h_next)
    t1 = jnp.where(tr.lands, tr.target, s.t + tr.hs)
    landed = accept & tr.lands
    finished = landed & (s.next_i == c.n - 1) if opts.land else landed
    return _Decision(err, accept, h_next, prev_err, t1, landed, finished)


def _save_points(c: _Ctx, s: _State, tr: _Trial, d: _Decision) -> tuple[Array, Array]:
    """([N] mask of the save times this step gives, [N] θ of each within the step)."""
    n = c.n
    if c.opts.land:
        return d.landed & (c.idx == s.next_i), jnp.ones((n,), c.ts.dtype)
    mask = d.accept & (c.direction * (c.ts - s.t) > 0) & (c.direction * (c.ts - d.t1) <= 0)
    return mask, jnp.clip((c.ts - s.t) / tr.hs, 0.0, 1.0)


def _write_saves(c: _Ctx, s: _State, tr: _Trial, mask: Array, theta: Array) -> PyTree:
    """s.ys with the masked save times set: the step's end (land) or its dense output."""
    n = c.n
    if c.opts.land:
        return jax.tree.map(
            lambda buf, v: jnp.where(mask.reshape((n,) + (1,) * v.ndim), v[None], buf),
            s.ys, tr.y1)
    w = dense_weights(theta) * mask[:, None]  # [N, 7]
    hs = tr.hs

    def write(buf, y, *kl):
        shape = (n,) + (1,) * y.ndim
        acc = w[:, 0].reshape(shape) * kl[0][None]
        for j in range(1, len(kl)):
            if j == 1:  # w_2 == 0 for Dormand–Prince
                continue
            acc = acc + w[:, j].reshape(shape) * kl[j][None]
        val = y[None] + (hs * acc).astype(y.dtype)
        return jnp.where(mask.reshape(shape), val, buf)

    return jax.tree.map(write, s.ys, s.y, *tr.ks)


def _write_record(s: _State, tr: _Trial, d: _Decision, mask: Array, theta: Array) -> Record:
    """s.record with this step stored at slot n_accepted (kept only if it was accepted)."""
    rec = s.record
    k = rec.n_accepted
    return Record(
        t=rec.t.at[k].set(s.t), h=rec.h.at[k].set(tr.hs),
        y=jax.tree.map(lambda b, v: b.at[k].set(v), rec.y, s.y),
        seg=rec.seg.at[k].set(s.seg),
        save_step=jnp.where(mask, k, rec.save_step),
        save_theta=jnp.where(mask, theta, rec.save_theta),
        n_accepted=k + d.accept.astype(jnp.int32))


def _advance(c: _Ctx, s: _State, tr: _Trial, d: _Decision
             ) -> tuple[PyTree, Array, Array, PyTree]:
    """(y, t, seg, f) after the attempt: moved on if accepted, jumped and reset on landing."""
    opts = c.opts
    y_new = _where(d.accept, tr.y1, s.y)
    t_new = jnp.where(d.accept, d.t1, s.t)
    seg_new = s.seg + d.landed.astype(jnp.int32) if opts.land else s.seg
    if c.jump is not None:
        y_new = _where(d.landed, tr.y_jump if c.pair_last else c.jump(tr.y1, s.next_i), y_new)
    f_new = _where(d.accept, tr.ks[-1], s.f)
    if c.pair_last:
        f_new = _where(d.landed, tr.f_reset, f_new)
    elif opts.reset:
        f_new = _where(d.landed, c.fn(y_new, t_new, jnp.minimum(seg_new, c.n - 2)), f_new)
    return y_new, t_new, seg_new, f_new


def _account(c: _Ctx, s: _State, d: _Decision) -> tuple[Stats, Array, Array]:
    """(stats, status, done) after the attempt: counts, underflow, the step budget."""
    i32, tab = jnp.int32, c.opts.tableau
    per_step_fevals = len(tab.c) - 1 + (1 if c.opts.reset else 0)
    stats = Stats(s.stats.num_steps + 1, s.stats.num_accepted + d.accept.astype(i32),
                  s.stats.num_rejected + (~d.accept).astype(i32),
                  s.stats.num_fevals + per_step_fevals,
                  jnp.where(d.accept, jnp.maximum(s.stats.max_error, d.err),
                            s.stats.max_error).astype(c.ts.dtype))
    h_min = 8 * c.eps * jnp.maximum(jnp.abs(s.t), jnp.abs(d.t1))
    underflow = ~d.finished & (d.h_next < h_min)
    exhausted = ~d.finished & ~underflow & (stats.num_steps >= c.opts.max_steps)
    finite = jnp.isfinite(d.err)
    status = jnp.where(underflow, jnp.where(finite, STEP_SIZE_UNDERFLOW, NONFINITE),
                       jnp.where(exhausted, MAX_STEPS_REACHED, s.status)).astype(i32)
    return stats, status, d.finished | underflow | exhausted
