"""Fixed-structure stepping: a static number of embedded-pair steps per save interval.

For solves whose adaptive steps are bounded by the save times rather than by accuracy (one
control per frame: the model's rollouts take exactly one accepted step per interval), the
step-size machinery buys nothing and its `while_loop` costs a host round trip per iteration on a
GPU (XLA's while thunk reads the predicate on the host; a loop of known trip count, as a
`lax.scan`, does not). Here each save interval [ts[i], ts[i+1]] is split into `steps` equal
steps of the Dormand–Prince 5(4) (Dormand & Prince 1980) or Bogacki–Shampine 3(2) (1989) pair,
run as one `lax.scan` over intervals: no while loop, no controller.

The embedded error estimate is kept as a check: every step's mixed rtol/atol RMS norm
(`controller.error_norm`, the adaptive controller's accept test is norm <= 1) is computed, the
largest is returned in `Stats.max_error`, and the status is TOLERANCE_EXCEEDED when it exceeds 1
(the adaptive solver would have rejected that step), so the caller can fall back or report.

With `reset` (piecewise-constant controls) the FSAL stage at an interval's end (needed by the
error estimate) and f after the control switch (the next interval's first stage) depend on the
end state alone, so they run as one batched evaluation, as in `_loop`: 6 sequential evaluations
of f per Dormand–Prince step, 3 per Bogacki–Shampine step.

Gradients:
- "checkpoint": the discrete adjoint (custom_vjp) as a reverse `lax.scan` over intervals; the
  forward keeps only the interval-start states (they are the outputs ys), the backward
  recomputes each interval's stages from them and pulls the cotangent through with `jax.vjp`:
  the exact gradient of the computed discrete solution. Memory: the N outputs. The chain
  through the stages pulls back y's cotangent only; the parameters' is one vjp of f batched
  over the interval's stages (`_interval_vjp`), which takes the parameter gradients' matmuls
  (one per layer and stage) out of the sequential chain.
- "direct": plain reverse-mode through the forward scan (every stage's activations stored);
  the same gradient, more memory, no recomputation.
The error estimate is not differentiated (stop_gradient), as in the adaptive solver.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from contactjax._types import Array, PyTree
from contactjax.ode._loop import (
    INVALID_TS,
    NONFINITE,
    SUCCESS,
    TOLERANCE_EXCEEDED,
    VF,
    Solution,
    Stats,
)
from contactjax.ode.adjoint import combine_parts, partition
from contactjax.ode.controller import error_norm
from contactjax.ode.dopri5 import ButcherTableau
from contactjax.ode.runge_kutta import combine, rk_stages, rk_step, weighted_sum


class FixedOptions(NamedTuple):
    """Static options of a fixed-structure solve (hashable).

    rtol, atol: the tolerance of the error check; steps: equal steps per save interval (>= 1);
    tableau: an embedded FSAL pair; reset: evaluate f afresh after every save time (the vector
    field jumps there: piecewise-constant controls).
    """

    rtol: float
    atol: float
    steps: int
    tableau: ButcherTableau
    reset: bool = False


class _Carry(NamedTuple):
    t: Array  # time of the current step's start
    y: PyTree
    f: PyTree  # f at (t, y) in the current segment: the step's first stage
    err: Array  # the largest error norm so far


def _propagated_stages(tab: ButcherTableau) -> int:
    """How many leading stages y1 = y + h Σ b_j k_j reads (FSAL pairs have b_s = 0)."""
    return max(j for j, b in enumerate(tab.b) if b != 0.0) + 1


def _fsal_step(fn: Any, c: _Carry, h: Array, opts: FixedOptions) -> _Carry:
    """One step whose last stage f(t + h, y1) is the next step's first (same segment)."""
    y1, y_err, ks = rk_step(fn, c.t, c.y, c.f, h, opts.tableau)
    err = lax.stop_gradient(error_norm(y_err, c.y, y1, opts.rtol, opts.atol))
    return _Carry(c.t + h, y1, ks[-1], jnp.maximum(c.err, err))


def _last_step(vf: VF, args: Any, i: Array, c: _Carry, h: Array, t_end: Array, n_seg: int,
               opts: FixedOptions) -> _Carry:
    """The interval's last step, its FSAL stage taken at t_end exactly. With a reset the FSAL
    stage and f in segment i + 1 (both of y1 alone) run as one batched evaluation and the
    carry's f is the latter."""
    tab = opts.tableau
    fn = lambda y, t: vf(y, t, i, args)  # noqa: E731
    ks = rk_stages(fn, c.t, c.y, c.f, h, tab, n_stages=len(tab.c) - 1)
    y1 = combine(c.y, h, tab.b, ks)
    if opts.reset:
        pair = jax.vmap(lambda y, s: vf(y, t_end, s, args))(
            jax.tree.map(lambda a: jnp.stack([a, a]), y1),
            jnp.stack([i, jnp.minimum(i + 1, n_seg - 1)]))
        k_last, f_next = (jax.tree.map(lambda v, j=j: v[j], pair) for j in (0, 1))
    else:
        k_last = f_next = fn(y1, t_end)
    y_err = weighted_sum(h, tab.b_err, [*ks, k_last])
    err = lax.stop_gradient(error_norm(y_err, c.y, y1, opts.rtol, opts.atol))
    return _Carry(t_end, y1, f_next, jnp.maximum(c.err, err))


def _interval(vf: VF, args: Any, ts: Array, i: Array, c: _Carry, opts: FixedOptions) -> _Carry:
    """`opts.steps` equal steps across [ts[i], ts[i+1]] from the carry at ts[i]."""
    n_seg = ts.shape[0] - 1
    h = (ts[i + 1] - ts[i]) / opts.steps
    fn = lambda y, t: vf(y, t, i, args)  # noqa: E731
    if opts.steps > 1:
        c, _ = lax.scan(lambda cc, _: (_fsal_step(fn, cc, h, opts), None), c, None,
                        length=opts.steps - 1)
    return _last_step(vf, args, i, c, h, ts[i + 1], n_seg, opts)


def _forward(vf: VF, y0: PyTree, ts: Array, args: Any, opts: FixedOptions) -> Solution:
    """The whole solve as a scan over the N - 1 intervals."""
    n = ts.shape[0]
    dtype = ts.dtype
    f0 = vf(y0, ts[0], jnp.zeros((), jnp.int32), args)
    c0 = _Carry(ts[0], y0, f0, jnp.zeros((), dtype))

    def body(c, i):
        c = _interval(vf, args, ts, i, c._replace(t=ts[i]), opts)
        return c, c.y

    c, rest = lax.scan(body, c0, jnp.arange(n - 1, dtype=jnp.int32))
    ys = jax.tree.map(lambda a, r: jnp.concatenate([a[None], r]), y0, rest)
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(ys)]
    finite = jnp.all(jnp.stack(leaves)) & jnp.isfinite(c.err)
    ok_ts = jnp.all(jnp.sign(ts[-1] - ts[0]) * jnp.diff(ts) > 0)
    status = jnp.where(~ok_ts, INVALID_TS, jnp.where(
        ~finite, NONFINITE, jnp.where(c.err > 1.0, TOLERANCE_EXCEEDED, SUCCESS)))
    steps = jnp.asarray((n - 1) * opts.steps, jnp.int32)
    per_step = len(opts.tableau.c) - 1  # FSAL: the first stage is the previous step's last
    fevals = 1 + (n - 1) * (opts.steps * per_step + (1 if opts.reset else 0))
    stats = Stats(steps, steps, jnp.zeros((), jnp.int32), jnp.asarray(fevals, jnp.int32),
                  c.err.astype(dtype))
    return Solution(ys=ys, status=status.astype(jnp.int32), stats=stats, t_final=ts[-1])


def _propagate(vf: VF, y: PyTree, ts: Array, i: Array, args: Any, opts: FixedOptions,
               eps: PyTree) -> tuple[PyTree, tuple[PyTree, Array]]:
    """y at ts[i+1] from y at ts[i], the forward's arithmetic on the solution path only (the
    first stage re-evaluated instead of carried, the FSAL stage and error estimate skipped),
    with every stage derivative k = f(Y, T) + eps[j, s].

    eps: pytree like y with leading [steps, S] (S stages per step, zeros: the cotangent w.r.t.
    eps is that of each stage derivative). Returns (y1, (Y: leading [steps, S], T: [steps, S]))
    with the stage inputs Y and times T.
    """
    tab = opts.tableau
    n_stages = _propagated_stages(tab)
    h = (ts[i + 1] - ts[i]) / opts.steps

    def step(carry, eps_j):
        t, yy = carry
        inputs = []

        def fn(y_s, t_s):  # records each stage's input (trace time) and perturbs its output
            s = len(inputs)
            inputs.append((y_s, t_s))
            return jax.tree.map(lambda k, e: k + e[s], vf(y_s, t_s, i, args), eps_j)

        ks = rk_stages(fn, t, yy, fn(yy, t), h, tab, n_stages=n_stages)
        y_in = jax.tree.map(lambda *a: jnp.stack(a), *[y_s for y_s, _ in inputs])
        return (t + h, combine(yy, h, tab.b[:n_stages], ks)), (
            y_in, jnp.stack([t_s for _, t_s in inputs]))

    carry = (ts[i], y)
    if opts.steps == 1:
        carry, stages = step(carry, jax.tree.map(lambda e: e[0], eps))
        stages = jax.tree.map(lambda a: a[None], stages)
    else:
        carry, stages = lax.scan(step, carry, eps)
    return carry[1], stages


def _interval_vjp(vf: VF, y: PyTree, ts: Array, i: Array, d: Any, a: PyTree,
                  opts: FixedOptions) -> tuple[PyTree, Any]:
    """(a^T dy(ts[i+1])/dy(ts[i]), a^T dy(ts[i+1])/d) of one interval.

    The cotangent chain through the stages runs with the parameters d held constant, so each
    stage pulls back only y's cotangent; d's is then one vjp of f batched over all the
    interval's stages, Σ_s (∂f(Y_s, T_s; d)/∂d)^T k̄_s with k̄_s the cotangent of stage s's
    derivative: the parameter gradients' matmuls leave the sequential chain and run once per
    interval over every stage's rows.
    """
    n_stages = _propagated_stages(opts.tableau)
    eps = jax.tree.map(lambda x: jnp.zeros((opts.steps, n_stages, *x.shape), x.dtype), y)
    _, vjp, (y_st, t_st) = jax.vjp(
        lambda yy, e: _propagate(vf, yy, ts, i, d, opts, e), y, eps, has_aux=True)
    dy, k_bar = vjp(a)
    flat = lambda tree: jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), tree)  # noqa: E731
    _, vjp_d = jax.vjp(lambda dd: jax.vmap(lambda yy, tt: vf(yy, tt, i, dd))(
        flat(y_st), t_st.reshape(-1)), d)
    (dd,) = vjp_d(flat(k_bar))
    return dy, dd


def solve_fixed(vf: VF, y0: PyTree, ts: Array, args: Any, opts: FixedOptions, *,
                adjoint: str = "checkpoint") -> Solution:
    """Fixed-structure solve from ts[0] through ts[-1] (see the module docstring).

    Args:
      vf: vf(y, t, seg, args) -> dy/dt with seg the save interval (control) index.
      y0: initial state pytree; ts: [N] strictly monotone save times (N >= 2), y0's dtype.
      args: passed to vf (its inexact leaves get gradients).
      opts: FixedOptions.
      adjoint: "checkpoint" (reverse scan recomputing each interval) or "direct".

    Returns:
      Solution(ys: leading [N]; status: SUCCESS, TOLERANCE_EXCEEDED, NONFINITE or INVALID_TS;
      stats with max_error; t_final = ts[-1]).
    """
    tab = opts.tableau
    if tab.b_err is None or not tab.fsal:
        raise ValueError("solve_fixed: the tableau must be an embedded FSAL pair")
    if adjoint == "direct":
        return _forward(vf, y0, ts, args, opts)
    if adjoint != "checkpoint":
        raise ValueError(f"solve_fixed: adjoint must be 'checkpoint' or 'direct', got "
                         f"{adjoint!r}")
    diff, other, treedef = partition(args)

    def vf_parts(y, t, seg, d):
        return vf(y, t, seg, combine_parts(d, other, treedef))

    @jax.custom_vjp
    def run(y0, ts, d):
        return _forward(vf_parts, y0, ts, d, opts)

    def fwd(y0, ts, d):
        sol = _forward(vf_parts, y0, ts, d, opts)
        return sol, (sol.ys, ts, d)

    def bwd(res, cot):
        ys, ts, d = res
        ybar = cot.ys

        def back(carry, i):
            a, g = carry
            y_i = jax.tree.map(lambda buf: buf[i], ys)
            dy, dd = _interval_vjp(vf_parts, y_i, ts, i, d, a, opts)
            a = jax.tree.map(lambda x, yb: x + yb[i], dy, ybar)
            return (a, jax.tree.map(jnp.add, g, dd)), None

        a0 = jax.tree.map(lambda yb: yb[-1], ybar)
        g0 = jax.tree.map(jnp.zeros_like, d)
        idx = jnp.arange(ts.shape[0] - 1, dtype=jnp.int32)
        (a, g), _ = lax.scan(back, (a0, g0), idx, reverse=True)
        return a, jnp.zeros_like(ts), g

    run.defvjp(fwd, bwd)
    return run(y0, ts, diff)
