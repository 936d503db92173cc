"""Gradients of the adaptive solve: three modes behind one `adjoint=` parameter.

- "checkpoint": the adaptive checkpoint adjoint (ACA; Zhuang et al. 2020, "Adaptive Checkpoint
  Adjoint Method for Gradient Estimation in Neural ODE", ICML). The forward `while_loop` stores
  the state at the start of every accepted step (at most max_steps of them); the backward
  `while_loop` walks those steps in reverse, recomputes each one (6 stages: the FSAL stage's
  cotangent rides with the next step's first stage) and pulls the cotangent through it with
  `jax.vjp`. The gradient is the exact gradient of the discrete solution with the accepted
  step sizes held constant (the controller's decisions are not differentiated). Memory:
  max_steps x state.
- "backsolve": the continuous adjoint (Pontryagin; Chen et al. 2018, "Neural Ordinary
  Differential Equations", NeurIPS). The backward pass integrates the augmented system
  [y, a, dL/dargs] from ts[-1] to ts[0] with the same adaptive solver, landing on every save time
  to add that output's cotangent and to reset y to the stored forward value (the outputs are kept
  anyway). The backward pair is Dormand–Prince or, on request, Bogacki–Shampine 3(2): half the
  sequential evaluations per step where the landings bound the steps. Memory independent of
  the number of steps. Its gradients are APPROXIMATE: they are the solution of the adjoint ODE
  to the solver's tolerance, not the gradient of the computed forward solution, and y is
  re-integrated backwards, which can drift on unstable dynamics.
- "direct": plain reverse-mode through the solver's loop, run as a bounded `lax.scan` of max_steps
  iterations (finished iterations skipped with `lax.cond`). Same gradient as "checkpoint" (up to
  rounding); memory and time grow with max_steps, not with the steps taken.

Everything differentiated must be passed in `args`: inexact leaves of args get gradients; integer
and boolean leaves are passed through. ts gets a zero cotangent.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from contactjax._types import PyTree
from contactjax.ode._loop import SUCCESS, VF, Options, Record, Solution, integrate
from contactjax.ode.dopri5 import DOPRI5, ButcherTableau, dense_weights
from contactjax.ode.runge_kutta import rk_stages


def _is_diff(x: Any) -> bool:
    """Inexact array-likes get gradients; ints, bools and non-array leaves are passed through."""
    try:
        return bool(jnp.issubdtype(jnp.result_type(x), jnp.inexact))
    except TypeError:
        return False


def partition(tree: PyTree) -> tuple[list, list, Any]:
    """(differentiable leaves or None, other leaves or None, treedef)."""
    leaves, treedef = jax.tree.flatten(tree)
    diff = [x if _is_diff(x) else None for x in leaves]
    other = [None if _is_diff(x) else x for x in leaves]
    return diff, other, treedef


def combine_parts(diff: list, other: list, treedef: Any) -> PyTree:
    """Inverse of partition."""
    return jax.tree.unflatten(treedef, [d if o is None else o for d, o in zip(diff, other,
                                                                              strict=True)])


def solve_direct(vf: VF, y0: PyTree, ts: jax.Array, args: Any, opts: Options) -> Solution:
    """Reverse-mode-differentiable solve: the loop is a bounded scan."""
    sol, _, _ = integrate(vf, y0, ts, args, opts, loop="scan")
    return sol


def solve_checkpoint(vf: VF, y0: PyTree, ts: jax.Array, args: Any, opts: Options) -> Solution:
    """Forward while_loop; backward through stored accepted steps (ACA)."""
    diff, other, treedef = partition(args)

    def vf_parts(y, t, seg, d):
        return vf(y, t, seg, combine_parts(d, other, treedef))

    @jax.custom_vjp
    def run(y0, ts, d):
        sol, _, _ = integrate(vf_parts, y0, ts, d, opts)
        return sol

    def fwd(y0, ts, d):
        sol, y_end, rec = integrate(vf_parts, y0, ts, d, opts, record=True)
        return sol, (rec, ts, d, y_end, sol.t_final)

    def bwd(res, cot):
        return _checkpoint_bwd(vf_parts, opts, res, cot.ys)

    run.defvjp(fwd, bwd)
    return run(y0, ts, diff)


class _Backward(NamedTuple):
    """What every step of the checkpoint adjoint's backward loop reads."""

    vf: VF           # the field of (y, t, seg, differentiable args)
    rec: Record      # the forward's accepted steps
    tab: ButcherTableau
    land: bool       # save times are step ends (opts.land)
    ybar: PyTree     # the cotangent of Solution.ys, [N, ...] leaves
    d: list          # the differentiable leaves of args


def _checkpoint_bwd(vf_parts: VF, opts: Options, res: tuple, ybar: PyTree) -> tuple:
    """The cotangents of (y0, ts, differentiable args) from that of Solution.ys."""
    rec, ts, d, y_end, t_end = res
    bk = _Backward(vf_parts, rec, opts.tableau, opts.land, ybar, d)
    # k_7 of step k is k_1 of step k+1 (FSAL), so its cotangent is pulled through with step
    # k+1's k_1 and the backward recomputes 6 stages, not 7. In land mode w_7(1) = b_7 = 0.
    # The last step's k_7 = f(y_end) gets one vjp here.
    last = rec.n_accepted - 1
    if not opts.land:
        _, vjp_end = jax.vjp(
            lambda y, dd: vf_parts(y, t_end, rec.seg[jnp.maximum(last, 0)], dd), y_end, d)
        a0, g0 = vjp_end(_cot_last_stage(bk, last))
    else:
        a0 = jax.tree.map(jnp.zeros_like, y0_like(ybar))
        g0 = jax.tree.map(jnp.zeros_like, d)
    _, a, g = lax.while_loop(lambda c: c[0] >= 0, lambda c: _backward_step(bk, c),
                             (last, a0, g0))
    a = jax.tree.map(lambda a_, yb: a_ + yb[0], a, ybar)
    return a, jnp.zeros_like(ts), g


def _save_weights(bk: _Backward, k: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Masks and dense weights of the save times interpolated in accepted step k (in land mode
    the save times are step ends: the weights are b)."""
    dtype = bk.rec.h.dtype
    m = ((bk.rec.save_step == k) & (k >= 0)).astype(dtype)  # [N]
    w = jnp.asarray(bk.tab.b, dtype)[None] if bk.land else dense_weights(bk.rec.save_theta)
    return m, w * m[:, None]  # [N, s]


def _cot_last_stage(bk: _Backward, k: jax.Array) -> PyTree:
    """h_k Σ_i w_7(θ_i) ȳ_i: the cotangent of step k's FSAL stage k_7 = f(y_{k+1})."""
    s = len(bk.tab.c)
    _, w = _save_weights(bk, k)
    h = jnp.where(k >= 0, bk.rec.h[jnp.maximum(k, 0)], 0.0)
    return jax.tree.map(lambda yb: h * jnp.tensordot(w[:, s - 1].astype(yb.dtype), yb, 1),
                        bk.ybar)


def _backward_step(bk: _Backward, c: tuple) -> tuple:
    """(k, a, g) -> (k - 1, a, g): the cotangent pulled back through accepted step k."""
    k, a, g = c
    rec, tab, ybar = bk.rec, bk.tab, bk.ybar
    b = tab.b
    s = len(tab.c)
    t_k, h_k, seg_k = rec.t[k], rec.h[k], rec.seg[k]
    y_k = jax.tree.map(lambda buf: buf[k], rec.y)
    m, w = _save_weights(bk, k)
    big_a = jax.tree.map(lambda yb: jnp.tensordot(m.astype(yb.dtype), yb, 1), ybar)
    big_c = jax.tree.map(lambda yb: jnp.tensordot(w.T.astype(yb.dtype), yb, 1), ybar)

    def stages(y, dd):
        fn = lambda yy, tt: bk.vf(yy, tt, seg_k, dd)  # noqa: E731
        return rk_stages(fn, t_k, y, fn(y, t_k), h_k, tab, n_stages=s - 1)

    _, vjp = jax.vjp(stages, y_k, bk.d)
    cot_ks = [jax.tree.map(lambda a_, c_, j=j: (h_k * (b[j] * a_ + c_[j])).astype(a_.dtype),
                           a, big_c) for j in range(s - 1)]
    if not bk.land:
        cot_ks[0] = jax.tree.map(jnp.add, cot_ks[0], _cot_last_stage(bk, k - 1))
    dy, dd = vjp(cot_ks)
    a = jax.tree.map(lambda a_, x, z: a_ + x + z, a, big_a, dy)
    g = jax.tree.map(lambda g_, z: g_ + z, g, dd)
    return k - 1, a, g


def y0_like(ys: PyTree) -> PyTree:
    """The [N, ...] -> [...] slice 0 of every leaf."""
    return jax.tree.map(lambda x: x[0], ys)


def solve_backsolve(vf: VF, y0: PyTree, ts: jax.Array, args: Any, opts: Options, *,
                    back_tableau: ButcherTableau = DOPRI5) -> Solution:
    """Forward while_loop; backward: the continuous adjoint integrated from ts[-1] to ts[0].

    back_tableau: the embedded pair of the backward solve (same rtol/atol and controller).
    """
    diff, other, treedef = partition(args)
    n = ts.shape[0]
    back_opts = opts._replace(land=True, reset=True, tableau=back_tableau)

    def vf_parts(y, t, seg, d):
        return vf(y, t, seg, combine_parts(d, other, treedef))

    @jax.custom_vjp
    def run(y0, ts, d):
        sol, _, _ = integrate(vf_parts, y0, ts, d, opts)
        return sol

    def fwd(y0, ts, d):
        sol, _, _ = integrate(vf_parts, y0, ts, d, opts)
        return sol, (sol.ys, ts, d, sol.status)

    def bwd(res, cot):
        ys, ts, d, status = res
        ybar = cot.ys
        ts_rev = ts[::-1]

        # The augmented system [y, a, g]: dy/dt = f, da/dt = -a^T df/dy, dg/dt = -a^T df/dargs.
        def aug(state, t, seg, dd):
            y, a, _ = state
            # Backwards, `seg` counts landings from ts[-1]: forward interval n - 2 - seg.
            fy, vjp = jax.vjp(lambda y_, p: vf_parts(y_, t, n - 2 - seg, p), y, dd)
            ay, ap = vjp(a)
            return fy, jax.tree.map(jnp.negative, ay), jax.tree.map(jnp.negative, ap)

        def jump(state, j):
            i = n - 1 - j
            _, a, g = state
            y_i = jax.tree.map(lambda buf: buf[i], ys)
            a = jax.tree.map(lambda a_, yb: a_ + yb[i], a, ybar)
            return y_i, a, g

        state0 = (jax.tree.map(lambda x: x[-1], ys), jax.tree.map(lambda x: x[-1], ybar),
                  jax.tree.map(jnp.zeros_like, d))
        bsol, final, _ = integrate(aug, state0, ts_rev, d, back_opts, save=False, jump=jump)
        _, a, g = final
        ok = (bsol.status == SUCCESS) & (status == SUCCESS)
        # A failed backward solve must not look like a gradient.
        a = jax.tree.map(lambda x: jnp.where(ok, x, jnp.nan), a)
        g = jax.tree.map(lambda x: jnp.where(ok, x, jnp.nan), g)
        return a, jnp.zeros_like(ts), g

    run.defvjp(fwd, bwd)
    return run(y0, ts, diff)

