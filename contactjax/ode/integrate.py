"""Public ODE solves: `odeint` / `solve`, their controls variants, result codes.

The options come in three frozen objects (contactjax.ode.options), as in diffrax's
`diffeqsolve(..., solver, stepsize_controller, adjoint)`: `method=Method(...)`,
`controller=StepController(...)`, `adjoint=Adjoint(...)`; `config_kwargs(cfg.ode)` builds them
from an ODEConfig.

Methods (`Method.name`):
- "dopri5": adaptive Dormand–Prince 5(4) (Dormand & Prince 1980) with FSAL, the embedded error
  estimate, the mixed rtol/atol RMS norm, a PI step-size controller (Gustafsson 1991; HNW), Hairer's
  initial step (HNW I, §II.4) and Dormand–Prince dense output to the save times (HNW I, §II.6).
- "bosh3": adaptive Bogacki–Shampine 3(2) (1989), FSAL, the same error norm and controller, for
  solves that land on every save time (`solve_controls`, `solve(..., dense=False)`; it has no
  dense output here). Half the sequential evaluations per step of "dopri5": the cheaper choice
  when the landings, not accuracy, bound the steps (dense save times, one control per frame).
- "rk4": classic fixed-step Runge–Kutta (Kutta 1901) with `rk4_substeps` equal steps per save
  interval: cheap and fully predictable (MPC); no error control.

Stepping (`StepController.stepping`, the embedded pairs only): "adaptive" (default) as above;
"fixed" takes `steps_per_interval` equal steps of the pair per save interval in one `lax.scan`
(no while loop, no controller; contactjax.ode.fixed) and keeps the embedded error estimate as a
check: `Stats.max_error` is the largest step's scaled error norm and the status is
TOLERANCE_EXCEEDED when it exceeds 1. With `fallback=True` such a solve is redone adaptively
(`lax.cond`: the adaptive branch runs only when taken, except under vmap, where a batched
predicate runs both).

Failure is data: `solve` returns a Solution (ys, status, stats, t_final) readable inside jit;
`odeint` returns ys and raises ODESolveError when called outside jit on a failed solve. Inside jit
`odeint` cannot raise (and we do not use checkify): save times the solver did not reach are NaN, so
a failed solve poisons the loss; call `solve` and branch on `sol.status` to handle it explicitly.

Matmul precision: every evaluation of the vector field is traced under
`jax.default_matmul_precision(precision)`, "highest" by default. On GPU JAX's default float32
matmul is TF32-like (10-bit mantissa): the error estimate then sees that noise, the controller
takes ~60% more steps and the error stalls near 1e-3 (shared/GPU.md). `precision=None` leaves the
ambient setting alone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from contactjax._types import Array, ArrayLike, PyTree
from contactjax.ode._loop import (
    INVALID_TS,
    MAX_STEPS_REACHED,
    NONFINITE,
    STATUS_MESSAGES,
    STEP_SIZE_UNDERFLOW,
    SUCCESS,
    TOLERANCE_EXCEEDED,
    Options,
    Solution,
    Stats,
)
from contactjax.ode.adjoint import solve_backsolve, solve_checkpoint, solve_direct
from contactjax.ode.controller import PIController
from contactjax.ode.dopri5 import DOPRI5
from contactjax.ode.fixed import FixedOptions, solve_fixed
from contactjax.ode.options import Adjoint, Method, StepController, config_kwargs
from contactjax.ode.runge_kutta import BOSH3, RK4, combine, rk_stages

__all__ = [
    "INVALID_TS", "MAX_STEPS_REACHED", "NONFINITE", "STATUS_MESSAGES", "STEP_SIZE_UNDERFLOW",
    "SUCCESS", "TOLERANCE_EXCEEDED", "Adjoint", "Method", "ODESolveError", "PIController",
    "Solution", "Stats", "StepController", "config_kwargs", "odeint", "odeint_controls",
    "solve", "solve_controls",
]

PAIRS = {"dopri5": DOPRI5, "bosh3": BOSH3}  # the adaptive methods' embedded pairs
DOPRI5_METHOD = Method()
DEFAULT_CONTROLLER = StepController()
CHECKPOINT = Adjoint()
PRECISIONS = (None, "default", "high", "highest", "bfloat16", "tensorfloat32", "float32")


class ODESolveError(RuntimeError):
    """A solve failed (raised by the non-jitted wrappers; inside jit read Solution.status)."""


# ------------------------------------------------------------------------------ validation


def _check_options(method: Any, controller: Any, adjoint: Any, precision: Any, *,
                   dense: bool) -> None:
    """Host-side checks of the option objects' types and of how they combine."""
    for name, v, cls in (("method", method, Method), ("controller", controller, StepController),
                         ("adjoint", adjoint, Adjoint)):
        if not isinstance(v, cls):
            raise TypeError(f"{name} must be a contactjax.ode.{cls.__name__}, got "
                            f"{type(v).__name__}: {v!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    fixed = controller.stepping == "fixed"
    if fixed and method.name not in PAIRS:
        raise ValueError(f"stepping='fixed' needs an embedded pair, method one of "
                         f"{tuple(PAIRS)}; got method={method.name!r} (rk4 always steps fixed: "
                         f"rk4_substeps)")
    if fixed and adjoint.kind not in ("checkpoint", "direct"):
        raise ValueError(f"stepping='fixed' supports adjoint 'checkpoint' or 'direct', got "
                         f"adjoint={adjoint.kind!r}")
    if method.name == "bosh3" and dense and (not fixed or controller.fallback):
        raise ValueError("method='bosh3' has no dense output: pass dense=False (land on every "
                         "save time) or use method='dopri5'")


def _prepare(func: Callable, y0: PyTree, ts: ArrayLike, args: tuple,
             u_example: PyTree | None = None) -> tuple[PyTree, Array]:
    """Host-side checks of func, y0, ts and func's output; returns (y0, ts) as arrays."""
    if not callable(func):
        raise TypeError(f"func must be callable, got {type(func).__name__}")
    y0 = _check_y0(y0)
    ts_arr = _check_ts(ts, jnp.result_type(*jax.tree.leaves(y0)))
    out = _output_shape(func, y0, ts_arr, args if u_example is None else (u_example, *args))
    s_in, s_out = jax.tree.structure(y0), jax.tree.structure(out)
    if s_in != s_out:
        raise ValueError(f"func must return a pytree with the structure of y0: y0 is {s_in}, "
                         f"func returned {s_out}")
    for a, b in zip(jax.tree.leaves(y0), jax.tree.leaves(out), strict=True):
        if a.shape != b.shape:
            raise ValueError(f"func returned a leaf of shape {b.shape} where y0 has shape "
                             f"{a.shape}")
    return y0, ts_arr


def _check_y0(y0: PyTree) -> PyTree:
    """y0 with array leaves, or an error unless it has at least one floating leaf, all floating."""
    if not jax.tree.leaves(y0):
        raise ValueError("y0 must be a pytree with at least one array leaf, got "
                         f"{jax.tree.structure(y0)}")
    y0 = jax.tree.map(jnp.asarray, y0)
    for x in jax.tree.leaves(y0):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise TypeError(f"every leaf of y0 must be floating point, got dtype {x.dtype} "
                            f"(shape {x.shape}); cast it, e.g. y0.astype(jnp.float32)")
    return y0


def _check_ts(ts: ArrayLike, dtype: Any) -> Array:
    """ts as a [N] array of y0's dtype; concrete ts must be finite and strictly monotone."""
    ts_np = _concrete(ts)
    if ts_np is None:  # traced: checked inside the solve (status INVALID_TS)
        ts_arr = jnp.asarray(ts).astype(dtype)
    else:
        if ts_np.ndim != 1 or ts_np.shape[0] < 2:
            raise ValueError(f"ts must be a 1-D array of at least 2 times, got shape "
                             f"{ts_np.shape}")
        if not np.all(np.isfinite(ts_np)):
            raise ValueError(f"ts must be finite, got {ts_np}")
        d = np.diff(ts_np.astype(np.float64))
        if not (np.all(d > 0) or np.all(d < 0)):
            raise ValueError("ts must be strictly monotone (increasing or decreasing), got "
                             f"{ts_np}")
        ts_arr = jnp.asarray(ts_np, dtype)
    if ts_arr.ndim != 1 or ts_arr.shape[0] < 2:
        raise ValueError(f"ts must be a 1-D array of at least 2 times, got shape {ts_arr.shape}")
    return ts_arr


def _output_shape(func: Callable, y0: PyTree, ts: Array, fargs: tuple) -> PyTree:
    """jax.eval_shape of func(y0, ts[0], *fargs), its failure re-raised with context."""
    try:
        leaves, treedef = jax.tree.flatten(fargs)
        is_arr = [isinstance(x, jax.Array | np.ndarray | np.generic | float | int | complex)
                  for x in leaves]

        def shaped(y, t, arrs):  # non-array leaves (configs, callables) are closed over
            it = iter(arrs)
            full = [next(it) if a else x for a, x in zip(is_arr, leaves, strict=True)]
            return func(y, t, *jax.tree.unflatten(treedef, full))

        return jax.eval_shape(shaped, y0, ts[0], [x for a, x in zip(is_arr, leaves,
                                                                    strict=True) if a])
    except Exception as e:  # noqa: BLE001 - re-raised with context
        raise type(e)(f"func(y0, ts[0], *args) failed while checking shapes: {e}") from e


def _concrete(x: Any) -> np.ndarray | None:
    """x as a NumPy array, or None when it is traced (inside jit/vmap/grad)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _with_precision(func: Callable, precision: str | None) -> Callable:
    if precision is None:
        return func

    def f(*a):
        with jax.default_matmul_precision(precision):
            return func(*a)

    return f


def _cast_like(out: PyTree, y: PyTree) -> PyTree:
    return jax.tree.map(lambda o, x: o.astype(x.dtype), out, y)


def _run(vf: Callable, y0: PyTree, ts: Array, args: Any, method: Method,
         controller: StepController, adjoint: Adjoint, *, land: bool, reset: bool) -> Solution:
    """Dispatches a checked solve to RK4, the adaptive loop's gradient modes or fixed stepping."""
    if method.name == "rk4":
        return _solve_rk4(vf, y0, ts, args, method.rk4_substeps,
                          checkpoint=adjoint.kind == "checkpoint")
    c = controller
    opts = Options(rtol=float(c.rtol), atol=float(c.atol), max_steps=int(c.max_steps),
                   controller=c.pi, land=land, reset=reset, tableau=PAIRS[method.name])

    def adaptive():
        if adjoint.kind == "backsolve":
            return solve_backsolve(vf, y0, ts, args, opts,
                                   back_tableau=PAIRS[adjoint.backsolve_method])
        impl = {"checkpoint": solve_checkpoint, "direct": solve_direct}[adjoint.kind]
        return impl(vf, y0, ts, args, opts)

    if c.stepping == "adaptive":
        return adaptive()
    fopts = FixedOptions(rtol=float(c.rtol), atol=float(c.atol), steps=int(c.steps_per_interval),
                         tableau=PAIRS[method.name], reset=reset)
    sol = solve_fixed(vf, y0, ts, args, fopts, adjoint=adjoint.kind)
    if not c.fallback:
        return sol
    return lax.cond(sol.status == TOLERANCE_EXCEEDED, adaptive, lambda: sol)


def _solve_rk4(vf: Callable, y0: PyTree, ts: Array, args: Any, substeps: int, *,
               checkpoint: bool) -> Solution:
    """Fixed-step RK4, `substeps` equal steps per save interval, as a scan over intervals."""
    n = ts.shape[0]

    def interval(y, i):
        t_a = ts[i]
        h = (ts[i + 1] - t_a) / substeps

        def sub(y, j):
            t = t_a + j * h
            fn = lambda yy, tt: vf(yy, tt, i, args)  # noqa: E731
            ks = rk_stages(fn, t, y, fn(y, t), h, RK4)
            return combine(y, h, RK4.b, ks), None

        y, _ = lax.scan(sub, y, jnp.arange(substeps))
        return y, y

    if checkpoint:
        interval = jax.checkpoint(interval)
    _, rest = lax.scan(interval, y0, jnp.arange(n - 1))
    ys = jax.tree.map(lambda a, r: jnp.concatenate([a[None], r]), y0, rest)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(ys)]))
    ok_ts = jnp.all(jnp.sign(ts[-1] - ts[0]) * jnp.diff(ts) > 0)
    status = jnp.where(~ok_ts, INVALID_TS, jnp.where(finite, SUCCESS, NONFINITE)).astype(jnp.int32)
    steps = jnp.asarray((n - 1) * substeps, jnp.int32)
    stats = Stats(steps, steps, jnp.zeros((), jnp.int32), 4 * steps,
                  jnp.full((), jnp.nan, ts.dtype))  # RK4 has no error estimate
    return Solution(ys=ys, status=status, stats=stats, t_final=ts[-1])


def _raise_if_failed(sol: Solution, where: str) -> None:
    try:
        status = np.asarray(sol.status)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return  # traced (jit/vmap/grad): the caller reads sol.status; unreached ys are NaN
    if np.all(status == SUCCESS):
        return
    st = int(status.flat[np.flatnonzero(status != SUCCESS)[0]])
    stats = jax.tree.map(lambda x: np.asarray(x).tolist(), sol.stats)
    n_bad = int(np.sum(status != SUCCESS))
    raise ODESolveError(
        f"{where} failed: {STATUS_MESSAGES.get(st, st)} (status {st}"
        f"{f', {n_bad} of {status.size} batch members' if status.ndim else ''}); reached "
        f"t={np.asarray(sol.t_final).tolist()}; steps={stats.num_steps}, accepted="
        f"{stats.num_accepted}, rejected={stats.num_rejected}, fevals={stats.num_fevals}, "
        f"max error norm={stats.max_error}. "
        "Inside jit use `solve` and check `sol.status`.")


# ------------------------------------------------------------------------------ public API


def solve(func: Callable, y0: PyTree, ts: ArrayLike, *args: Any, method: Method = DOPRI5_METHOD,
          controller: StepController = DEFAULT_CONTROLLER, adjoint: Adjoint = CHECKPOINT,
          dense: bool = True, precision: str | None = "highest") -> Solution:
    """Solves dy/dt = func(y, t, *args) and returns y at every ts with status and statistics.

    Never raises on numerical failure (works inside jit); bad inputs raise before tracing.

    Args:
      func: func(y, t, *args) -> dy/dt, a pytree with y's structure and shapes.
      y0: initial state at ts[0], any pytree of floating arrays (e.g. x0: [B, D] integrates the
        batch as one system with a shared step size; vmap over odeint for per-sample steps).
      ts: [N] strictly monotone save times (increasing or decreasing), N >= 2.
      *args: extra arguments of func (parameters, controls); gradients flow to their inexact
        leaves in every adjoint mode.
      method: Method("dopri5") (adaptive), Method("bosh3") (adaptive, dense=False only) or
        Method("rk4", rk4_substeps=n) (fixed step, n per save interval).
      controller: StepController(rtol, atol, max_steps, pi, stepping, steps_per_interval,
        fallback). stepping="fixed" takes `steps_per_interval` equal steps of the method's pair
        per save interval, no step-size control (contactjax.ode.fixed; adjoint "checkpoint" or
        "direct"; `dense` does not apply); the error estimate is checked, not acted on: status
        TOLERANCE_EXCEEDED when a step's scaled error norm (stats.max_error) exceeds 1, redone
        adaptively with fallback=True.
      adjoint: Adjoint("checkpoint" | "backsolve" | "direct", backsolve_method=) (contactjax.ode.
        adjoint explains each). backsolve_method "bosh3" integrates backsolve's backward pass,
        which lands on every save time, with Bogacki–Shampine 3(2): half the sequential
        evaluations per step, as many steps where the save times are dense, more where sparse.
      dense: True interpolates the save times with Dormand–Prince dense output; False clips the
        steps to land on every save time (more steps when save times are dense).
      precision: matmul precision used while tracing func (see module docstring), or None.

    Returns:
      Solution(ys: pytree with leading [N]; status: int32; stats: Stats; t_final).

    Raises:
      ValueError / TypeError: non-monotone or non-1-D ts, an option that is not a Method /
        StepController / Adjoint (each checks its own fields when made: rtol/atol <= 0,
        max_steps < 1, unknown method/adjoint/stepping), unknown precision, non-floating y0,
        func output not matching y0, stepping="fixed" with rk4 or backsolve, bosh3 with dense.
    """
    _check_options(method, controller, adjoint, precision, dense=dense)
    y0, ts = _prepare(func, y0, ts, args)
    f = _with_precision(func, precision)

    def vf(y, t, seg, a):
        return _cast_like(f(y, t, *a), y)

    return _run(vf, y0, ts, tuple(args), method, controller, adjoint, land=not dense,
                reset=False)


def odeint(func: Callable, y0: PyTree, ts: ArrayLike, *args: Any, **kwargs: Any) -> PyTree:
    """y at every ts for dy/dt = func(y, t, *args); the arguments are those of `solve`.

    Returns:
      ys: pytree like y0 with a leading [N] axis.

    Raises:
      everything `solve` raises; ODESolveError outside jit when the solve failed (max_steps
      reached, step size underflow, NaN/inf). Inside jit unreached save times are NaN instead.
    """
    sol = solve(func, y0, ts, *args, **kwargs)
    _raise_if_failed(sol, "odeint")
    return sol.ys


def solve_controls(func: Callable, y0: PyTree, ts: ArrayLike, us: PyTree, *args: Any,
                   method: Method = DOPRI5_METHOD,
                   controller: StepController = DEFAULT_CONTROLLER,
                   adjoint: Adjoint = CHECKPOINT, precision: str | None = "highest") -> Solution:
    """Integrates dy/dt = func(y, t, u_i, *args) with u_i held on [ts[i], ts[i+1]].

    The solver lands exactly on every ts[i] and restarts there (a fresh f evaluation with the new
    control; the step size carries over), so no step straddles a control discontinuity.
    Differentiable with respect to us and args in every adjoint mode.

    Args:
      us: pytree whose leaves have a leading [N-1] axis (one control per interval).
      Others as in `solve` (dense output does not apply: every save time is a step end).
      With stepping="fixed" each control interval gets `steps_per_interval` equal steps.

    Returns:
      Solution with ys: leading [N] (ys[0] = y0).

    Raises:
      as `solve`; ValueError if a leaf of us does not have leading size N-1.
    """
    _check_options(method, controller, adjoint, precision, dense=False)
    if np.ndim(ts) != 1:
        raise ValueError(f"ts must be a 1-D array of at least 2 times, got shape {np.shape(ts)}")
    n = np.shape(ts)[0]
    u_leaves = jax.tree.leaves(us)
    if not u_leaves:
        raise ValueError("us must be a pytree with at least one array leaf")
    us = jax.tree.map(jnp.asarray, us)
    for u in jax.tree.leaves(us):
        if u.ndim < 1 or u.shape[0] != n - 1:
            raise ValueError(f"every leaf of us must have a leading axis of len(ts) - 1 = {n - 1} "
                             f"(one control per interval), got shape {u.shape}")
    u_example = jax.tree.map(lambda u: u[0], us)
    y0, ts = _prepare(func, y0, ts, args, u_example=u_example)
    f = _with_precision(func, precision)

    def vf(y, t, seg, a):
        us_, rest = a[0], a[1:]
        i = jnp.clip(seg, 0, n - 2)
        u = jax.tree.map(lambda x: lax.dynamic_index_in_dim(x, i, keepdims=False), us_)
        return _cast_like(f(y, t, u, *rest), y)

    return _run(vf, y0, ts, (us, *args), method, controller, adjoint, land=True, reset=True)


def odeint_controls(func: Callable, y0: PyTree, ts: ArrayLike, us: PyTree, *args: Any,
                    **kwargs: Any) -> PyTree:
    """ys for piecewise-constant controls; see `solve_controls` (raises like `odeint`)."""
    sol = solve_controls(func, y0, ts, us, *args, **kwargs)
    _raise_if_failed(sol, "odeint_controls")
    return sol.ys
