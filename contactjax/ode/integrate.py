"""Public ODE solves: `odeint` / `solve`, their controls variants, result codes.

Methods:
- "dopri5": adaptive Dormand–Prince 5(4) (Dormand & Prince 1980) with FSAL, the embedded error
  estimate, the mixed rtol/atol RMS norm, a PI step-size controller (Gustafsson 1991; HNW), Hairer's
  initial step (HNW I, §II.4) and Dormand–Prince dense output to the save times (HNW I, §II.6).
- "bosh3": adaptive Bogacki–Shampine 3(2) (1989), FSAL, the same error norm and controller, for
  solves that land on every save time (`solve_controls`, `solve(..., dense=False)`; it has no
  dense output here). Half the sequential evaluations per step of "dopri5": the cheaper choice
  when the landings, not accuracy, bound the steps (dense save times, one control per frame).
- "rk4": classic fixed-step Runge–Kutta (Kutta 1901) with `rk4_substeps` equal steps per save
  interval: cheap and fully predictable (MPC); no error control.

Stepping (the embedded pairs only): "adaptive" (default) as above; "fixed" takes
`steps_per_interval` equal steps of the pair per save interval in one `lax.scan` (no while loop,
no controller; contactjax.ode.fixed) and keeps the embedded error estimate as a check:
`Stats.max_error` is the largest step's scaled error norm and the status is TOLERANCE_EXCEEDED
when it exceeds 1. With `fallback=True` such a solve is redone adaptively (`lax.cond`: the
adaptive branch runs only when taken, except under vmap, where a batched predicate runs both).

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
from typing import Any, NamedTuple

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
from contactjax.ode.runge_kutta import BOSH3, RK4, combine, rk_stages

__all__ = [
    "INVALID_TS", "MAX_STEPS_REACHED", "NONFINITE", "STATUS_MESSAGES", "STEP_SIZE_UNDERFLOW",
    "SUCCESS", "TOLERANCE_EXCEEDED", "ODESolveError", "PIController", "Solution", "Stats",
    "odeint", "odeint_controls", "solve", "solve_controls", "config_kwargs",
]

METHODS = ("dopri5", "bosh3", "rk4")
ADJOINTS = ("checkpoint", "backsolve", "direct")
STEPPINGS = ("adaptive", "fixed")
PAIRS = {"dopri5": DOPRI5, "bosh3": BOSH3}  # the adaptive methods' embedded pairs
BACKSOLVE_METHODS = tuple(PAIRS)
DEFAULT_CONTROLLER = PIController()
PRECISIONS = (None, "default", "high", "highest", "bfloat16", "tensorfloat32", "float32")


class ODESolveError(RuntimeError):
    """A solve failed (raised by the non-jitted wrappers; inside jit read Solution.status)."""


def config_kwargs(cfg: Any) -> dict[str, Any]:
    """Keyword arguments of odeint/solve from a contactjax.config.ODEConfig."""
    return dict(method=cfg.method, adjoint=cfg.adjoint, rtol=cfg.rtol, atol=cfg.atol,
                max_steps=cfg.max_steps, rk4_substeps=cfg.rk4_substeps,
                backsolve_method=cfg.backsolve_method, stepping=cfg.stepping,
                steps_per_interval=cfg.steps_per_interval, fallback=cfg.fixed_fallback)


# ------------------------------------------------------------------------------ validation


def _check_number(name: str, v: Any, *, positive: bool = True) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
        raise TypeError(f"{name} must be a Python or NumPy real number (static), got "
                        f"{type(v).__name__}: {v!r}")
    v = float(v)
    if not np.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    return v


def _prepare(func: Callable, y0: PyTree, ts: ArrayLike, args: tuple, *, method: str,
             adjoint: str, rtol: Any, atol: Any, max_steps: Any, rk4_substeps: Any,
             precision: Any, backsolve_method: str,
             u_example: PyTree | None = None) -> tuple[PyTree, Array]:
    """Host-side checks of everything the docstrings promise; returns (y0, ts) as arrays."""
    if not callable(func):
        raise TypeError(f"func must be callable, got {type(func).__name__}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if adjoint not in ADJOINTS:
        raise ValueError(f"adjoint must be one of {ADJOINTS}, got {adjoint!r}")
    if backsolve_method not in BACKSOLVE_METHODS:
        raise ValueError(f"backsolve_method must be one of {BACKSOLVE_METHODS}, got "
                         f"{backsolve_method!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    _check_number("rtol", rtol)
    _check_number("atol", atol)
    for name, v in (("max_steps", max_steps), ("rk4_substeps", rk4_substeps)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    leaves = jax.tree.leaves(y0)
    if not leaves:
        raise ValueError("y0 must be a pytree with at least one array leaf, got "
                         f"{jax.tree.structure(y0)}")
    y0 = jax.tree.map(jnp.asarray, y0)
    for x in jax.tree.leaves(y0):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise TypeError(f"every leaf of y0 must be floating point, got dtype {x.dtype} "
                            f"(shape {x.shape}); cast it, e.g. y0.astype(jnp.float32)")
    dtype = jnp.result_type(*jax.tree.leaves(y0))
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
    fargs = args if u_example is None else (u_example, *args)
    try:
        leaves, treedef = jax.tree.flatten(fargs)
        is_arr = [isinstance(x, jax.Array | np.ndarray | np.generic | float | int | complex)
                  for x in leaves]

        def shaped(y, t, arrs):  # non-array leaves (configs, callables) are closed over
            it = iter(arrs)
            full = [next(it) if a else x for a, x in zip(is_arr, leaves, strict=True)]
            return func(y, t, *jax.tree.unflatten(treedef, full))

        out = jax.eval_shape(shaped, y0, ts_arr[0], [x for a, x in zip(is_arr, leaves,
                                                                        strict=True) if a])
    except Exception as e:  # noqa: BLE001 - re-raised with context
        raise type(e)(f"func(y0, ts[0], *args) failed while checking shapes: {e}") from e
    s_in, s_out = jax.tree.structure(y0), jax.tree.structure(out)
    if s_in != s_out:
        raise ValueError(f"func must return a pytree with the structure of y0: y0 is {s_in}, "
                         f"func returned {s_out}")
    for a, b in zip(jax.tree.leaves(y0), jax.tree.leaves(out), strict=True):
        if a.shape != b.shape:
            raise ValueError(f"func returned a leaf of shape {b.shape} where y0 has shape "
                             f"{a.shape}")
    return y0, ts_arr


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


class _Fixed(NamedTuple):
    """The fixed-stepping options of a solve (None in `_run`: adaptive)."""

    steps: int
    fallback: bool


def _check_stepping(method: str, adjoint: str, stepping: Any, steps_per_interval: Any,
                    fallback: Any) -> _Fixed | None:
    """Host-side checks of the stepping options; None for adaptive stepping."""
    if stepping not in STEPPINGS:
        raise ValueError(f"stepping must be one of {STEPPINGS}, got {stepping!r}")
    v = steps_per_interval
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
        raise ValueError(f"steps_per_interval must be an int >= 1, got {v!r}")
    if not isinstance(fallback, bool):
        raise TypeError(f"fallback must be a bool, got {type(fallback).__name__}: {fallback!r}")
    if stepping == "adaptive":
        return None
    if method not in PAIRS:
        raise ValueError(f"stepping='fixed' needs an embedded pair, method one of "
                         f"{tuple(PAIRS)}; got method={method!r} (rk4 always steps fixed: "
                         f"rk4_substeps)")
    if adjoint not in ("checkpoint", "direct"):
        raise ValueError(f"stepping='fixed' supports adjoint 'checkpoint' or 'direct', got "
                         f"adjoint={adjoint!r}")
    return _Fixed(int(v), fallback)


def _run(vf: Callable, y0: PyTree, ts: Array, args: Any, *, method: str, adjoint: str,
         rtol: float, atol: float, max_steps: int, rk4_substeps: int, land: bool, reset: bool,
         controller: PIController, backsolve_method: str, fixed: _Fixed | None = None
         ) -> Solution:
    if method == "rk4":
        return _solve_rk4(vf, y0, ts, args, rk4_substeps, checkpoint=adjoint == "checkpoint")
    opts = Options(rtol=float(rtol), atol=float(atol), max_steps=int(max_steps),
                   controller=controller, land=land, reset=reset, tableau=PAIRS[method])

    def adaptive():
        if adjoint == "backsolve":
            return solve_backsolve(vf, y0, ts, args, opts, back_tableau=PAIRS[backsolve_method])
        impl = {"checkpoint": solve_checkpoint, "direct": solve_direct}[adjoint]
        return impl(vf, y0, ts, args, opts)

    if fixed is None:
        return adaptive()
    fopts = FixedOptions(rtol=float(rtol), atol=float(atol), steps=fixed.steps,
                         tableau=PAIRS[method], reset=reset)
    sol = solve_fixed(vf, y0, ts, args, fopts, adjoint=adjoint)
    if not fixed.fallback:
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


def solve(func: Callable, y0: PyTree, ts: ArrayLike, *args: Any, method: str = "dopri5",
          rtol: float = 1e-5, atol: float = 1e-6, max_steps: int = 1024,
          adjoint: str = "checkpoint", dense: bool = True, precision: str | None = "highest",
          rk4_substeps: int = 2, controller: PIController = DEFAULT_CONTROLLER,
          backsolve_method: str = "dopri5", stepping: str = "adaptive",
          steps_per_interval: int = 1, fallback: bool = False) -> Solution:
    """Solves dy/dt = func(y, t, *args) and returns y at every ts with status and statistics.

    Never raises on numerical failure (works inside jit); bad inputs raise before tracing.

    Args:
      func: func(y, t, *args) -> dy/dt, a pytree with y's structure and shapes.
      y0: initial state at ts[0], any pytree of floating arrays (e.g. x0: [B, D] integrates the
        batch as one system with a shared step size; vmap over odeint for per-sample steps).
      ts: [N] strictly monotone save times (increasing or decreasing), N >= 2.
      *args: extra arguments of func (parameters, controls); gradients flow to their inexact
        leaves in every adjoint mode.
      method: "dopri5" (adaptive), "bosh3" (adaptive, dense=False only) or "rk4" (fixed step,
        rk4_substeps per save interval).
      rtol, atol: the mixed tolerance sc = atol + rtol * max(|y0|, |y1|), static floats > 0.
      max_steps: bound on attempted steps (accepted + rejected), also the checkpoint buffer size.
      adjoint: "checkpoint" | "backsolve" | "direct" (contactjax.ode.adjoint explains each).
      dense: True interpolates the save times with Dormand–Prince dense output; False clips the
        steps to land on every save time (more steps when save times are dense).
      precision: matmul precision used while tracing func (see module docstring), or None.
      rk4_substeps: RK4 steps per save interval (method="rk4").
      controller: PIController constants.
      backsolve_method: the embedded pair of backsolve's backward solve (adjoint="backsolve"
        only; same rtol/atol): "dopri5" (the forward's) or "bosh3" (Bogacki–Shampine 3(2),
        half the sequential evaluations per step). The backward lands on every save time, so
        with dense save times its steps are bounded by the spacing, not by accuracy, and
        "bosh3" then takes as many steps for half the cost; with few save times it takes more.
      stepping: "adaptive", or "fixed": `steps_per_interval` equal steps of the method's pair
        per save interval, no step-size control (contactjax.ode.fixed; adjoint "checkpoint" or
        "direct"; `dense` does not apply). The error estimate is checked, not acted on: status
        TOLERANCE_EXCEEDED when a step's scaled error norm (stats.max_error) exceeds 1.
      steps_per_interval: steps per save interval with stepping="fixed".
      fallback: with stepping="fixed", redo a TOLERANCE_EXCEEDED solve adaptively (lax.cond).

    Returns:
      Solution(ys: pytree with leading [N]; status: int32; stats: Stats; t_final).

    Raises:
      ValueError / TypeError: non-monotone or non-1-D ts, rtol/atol <= 0, max_steps < 1, unknown
        method/adjoint/precision/stepping, non-floating y0, func output not matching y0,
        stepping="fixed" with rk4 or backsolve, steps_per_interval < 1.
    """
    fixed = _check_stepping(method, adjoint, stepping, steps_per_interval, fallback)
    if method == "bosh3" and dense and (fixed is None or fixed.fallback):
        raise ValueError("method='bosh3' has no dense output: pass dense=False (land on every "
                         "save time) or use method='dopri5'")
    y0, ts = _prepare(func, y0, ts, args, method=method, adjoint=adjoint, rtol=rtol, atol=atol,
                      max_steps=max_steps, rk4_substeps=rk4_substeps, precision=precision,
                      backsolve_method=backsolve_method)
    f = _with_precision(func, precision)

    def vf(y, t, seg, a):
        return _cast_like(f(y, t, *a), y)

    return _run(vf, y0, ts, tuple(args), method=method, adjoint=adjoint, rtol=rtol, atol=atol,
                max_steps=max_steps, rk4_substeps=rk4_substeps, land=not dense, reset=False,
                controller=controller, backsolve_method=backsolve_method, fixed=fixed)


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
                   method: str = "dopri5", rtol: float = 1e-5, atol: float = 1e-6,
                   max_steps: int = 1024, adjoint: str = "checkpoint",
                   precision: str | None = "highest", rk4_substeps: int = 2,
                   controller: PIController = DEFAULT_CONTROLLER,
                   backsolve_method: str = "dopri5", stepping: str = "adaptive",
                   steps_per_interval: int = 1, fallback: bool = False) -> Solution:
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
    fixed = _check_stepping(method, adjoint, stepping, steps_per_interval, fallback)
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
    y0, ts = _prepare(func, y0, ts, args, method=method, adjoint=adjoint, rtol=rtol, atol=atol,
                      max_steps=max_steps, rk4_substeps=rk4_substeps, precision=precision,
                      backsolve_method=backsolve_method, u_example=u_example)
    f = _with_precision(func, precision)

    def vf(y, t, seg, a):
        us_, rest = a[0], a[1:]
        i = jnp.clip(seg, 0, n - 2)
        u = jax.tree.map(lambda x: lax.dynamic_index_in_dim(x, i, keepdims=False), us_)
        return _cast_like(f(y, t, u, *rest), y)

    return _run(vf, y0, ts, (us, *args), method=method, adjoint=adjoint, rtol=rtol, atol=atol,
                max_steps=max_steps, rk4_substeps=rk4_substeps, land=True, reset=True,
                controller=controller, backsolve_method=backsolve_method, fixed=fixed)


def odeint_controls(func: Callable, y0: PyTree, ts: ArrayLike, us: PyTree, *args: Any,
                    **kwargs: Any) -> PyTree:
    """ys for piecewise-constant controls; see `solve_controls` (raises like `odeint`)."""
    sol = solve_controls(func, y0, ts, us, *args, **kwargs)
    _raise_if_failed(sol, "odeint_controls")
    return sol.ys
