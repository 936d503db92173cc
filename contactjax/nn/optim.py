"""Adam / AdamW as a pure `(init, update)` pair over parameter pytrees.

    opt = adamw(1e-3, weight_decay=1e-4, clip_norm=1.0,
                schedule=warmup_cosine(warmup_steps=100, total_steps=2000))
    state = opt.init(params)                      # hyper-parameters live in the state
    params, state, info = opt.update(grads, state, params)

The hyper-parameters (`lr`, `b1`, `b2`, `eps`, `weight_decay`, `clip_norm`) are float32 arrays
held in `state.hparams`, so they can be traced: a sweep builds one state per run with
`jax.vmap(lambda lr: opt.init(params, lr=lr))(lrs)` and trains all runs in one program. What
stays static (Python) is the structure: the schedule's shape (warm-up and decay lengths), the
decay mask and whether non-finite gradients are skipped.

One update (Kingma & Ba 2015, Algorithm 1; decoupled weight decay of Loshchilov & Hutter 2019,
Algorithm 2), with `t = state.step + 1` and `g` the gradient:

    g      <- g * min(1, clip_norm / ||g||_2)          global norm over all leaves (Pascanu
                                                        et al. 2013)
    lr_t    = schedule(state.step, lr)
    m      <- b1 m + (1 - b1) g ;  v <- b2 v + (1 - b2) g^2
    m_hat   = m / (1 - b1^t)   ;  v_hat = v / (1 - b2^t)
    p      <- p - lr_t (m_hat / (sqrt(v_hat) + eps) + weight_decay * mask * p)

The decay term is scaled by the full scheduled rate `lr_t` (PyTorch's and optax's AdamW);
Loshchilov & Hutter write `eta_t * lambda * p` with only the schedule multiplier `eta_t`, which
is this rule with `lambda = lr * weight_decay`. If the gradient's global norm is not finite
(NaN, Inf, or a float32 overflow of the sum of squares) and `skip_nonfinite` is on, the update
is skipped: params, moments and `step` are unchanged and `n_skipped` counts it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from contactjax._types import Array, ArrayLike, PyTree

Schedule = Callable[[Array, Array], Array]
"""`schedule(step, lr) -> lr_t`: step = number of updates already applied (int32 array),
lr = the base (peak) rate from the hyper-parameters (float32, possibly traced)."""

NO_DECAY_NAMES = frozenset({"b", "bias", "scale"})


class AdamHParams(NamedTuple):
    """Traced hyper-parameters (float32 scalars; `[R]` after vmapping R runs).

    Fields:
        lr: base learning rate, multiplied by the schedule.
        b1, b2: moment decay rates in [0, 1).
        eps: denominator offset (> 0).
        weight_decay: decoupled weight decay (>= 0; 0 gives Adam).
        clip_norm: global-norm clip threshold (> 0; inf disables clipping).
    """

    lr: Array
    b1: Array
    b2: Array
    eps: Array
    weight_decay: Array
    clip_norm: Array


class AdamState(NamedTuple):
    """Optimizer state, a pytree (checkpointable with `nn.serialize`, vmappable).

    Fields:
        step: int32 [] number of applied (not skipped) updates.
        mu: first moments, same structure/shapes/dtypes as params.
        nu: second moments, same structure as params.
        n_skipped: int32 [] number of updates skipped for a non-finite gradient.
        hparams: `AdamHParams`.
    """

    step: Array
    mu: PyTree
    nu: PyTree
    n_skipped: Array
    hparams: AdamHParams


class UpdateInfo(NamedTuple):
    """Per-update statistics: grad_norm (float32 [], before clipping), lr (the scheduled
    rate used), skipped (bool [])."""

    grad_norm: Array
    lr: Array
    skipped: Array


class Optimizer(NamedTuple):
    """`init(params, **hparams) -> AdamState`;
    `update(grads, state, params) -> (params, state, UpdateInfo)`; `defaults`: the
    hyper-parameters `init` uses unless overridden."""

    init: Callable[..., AdamState]
    update: Callable[[PyTree, AdamState, PyTree], tuple[PyTree, AdamState, UpdateInfo]]
    defaults: AdamHParams


# ---------------------------------------------------------------------------- schedules


def constant() -> Schedule:
    """`lr_t = lr`."""

    def schedule(step: Array, lr: Array) -> Array:
        del step
        return jnp.asarray(lr, jnp.float32)

    return schedule


def warmup_cosine(warmup_steps: int, total_steps: int, final_fraction: float = 0.0) -> Schedule:
    """Linear warm-up then cosine decay (Loshchilov & Hutter 2017, SGDR without restarts).

    `lr_t = lr * step / warmup_steps` for `step < warmup_steps`; afterwards, with
    `p = min((step - warmup_steps) / (total_steps - warmup_steps), 1)`,
    `lr_t = lr * (f + (1 - f) * (1 + cos(pi p)) / 2)`, f = `final_fraction`.

    Raises:
        ValueError: unless 0 <= warmup_steps < total_steps and 0 <= final_fraction <= 1.
    """
    if not isinstance(warmup_steps, int) or warmup_steps < 0:
        raise ValueError(f"warmup_cosine: warmup_steps must be an int >= 0, got {warmup_steps!r}")
    if not isinstance(total_steps, int) or total_steps <= warmup_steps:
        raise ValueError(f"warmup_cosine: total_steps must be an int > warmup_steps="
                         f"{warmup_steps}, got {total_steps!r}")
    if not 0.0 <= final_fraction <= 1.0:
        raise ValueError(f"warmup_cosine: final_fraction must be in [0, 1], got {final_fraction!r}")
    decay = total_steps - warmup_steps

    def schedule(step: Array, lr: Array) -> Array:
        s = jnp.asarray(step, jnp.float32)
        p = jnp.clip((s - warmup_steps) / decay, 0.0, 1.0)
        cos = final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + jnp.cos(math.pi * p))
        warm = s / warmup_steps if warmup_steps > 0 else jnp.ones_like(s)
        return jnp.asarray(lr, jnp.float32) * jnp.where(s < warmup_steps, warm, cos)

    return schedule


def exponential(decay_rate: float, transition_steps: int, *, staircase: bool = False) -> Schedule:
    """`lr_t = lr * decay_rate ** (step / transition_steps)` (floored exponent if staircase).

    Raises:
        ValueError: unless 0 < decay_rate and transition_steps is a positive int.
    """
    if not decay_rate > 0:
        raise ValueError(f"exponential: decay_rate must be > 0, got {decay_rate!r}")
    if not isinstance(transition_steps, int) or transition_steps <= 0:
        raise ValueError(f"exponential: transition_steps must be an int > 0, "
                         f"got {transition_steps!r}")

    def schedule(step: Array, lr: Array) -> Array:
        e = jnp.asarray(step, jnp.float32) / transition_steps
        if staircase:
            e = jnp.floor(e)
        return jnp.asarray(lr, jnp.float32) * jnp.power(jnp.float32(decay_rate), e)

    return schedule


# ---------------------------------------------------------------------------- helpers


def global_norm(tree: PyTree) -> Array:
    """sqrt of the sum of squares of every leaf, in float32."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return jnp.float32(0.0)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def clip_by_global_norm(tree: PyTree, clip_norm: ArrayLike) -> tuple[PyTree, Array]:
    """Scales `tree` by min(1, clip_norm / global_norm(tree)); returns (clipped, norm)."""
    norm = global_norm(tree)
    # where, not min(1, c/n): c/n is inf at n = 0 and nan for c = n = inf.
    scale = jnp.where(norm > clip_norm, clip_norm / norm, 1.0)
    return jax.tree_util.tree_map(lambda x: x * scale.astype(x.dtype), tree), norm


def _leaf_name(entry: Any) -> str | None:
    for attr in ("key", "name"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return None


def default_decay_mask(params: PyTree) -> PyTree:
    """True (decay) for kernels: leaves with ndim >= 2 whose name is not "b", "bias" or
    "scale". Biases and norm scales/offsets are never decayed. Returns a pytree of bools."""

    def decide(path: tuple, leaf: Any) -> bool:
        name = _leaf_name(path[-1]) if path else None
        return jnp.ndim(leaf) >= 2 and name not in NO_DECAY_NAMES

    return jax.tree_util.tree_map_with_path(decide, params)


def _static_mask(mask: PyTree, treedef: Any) -> list[bool]:
    """The decay mask as one Python bool per params leaf (the mask is structure, not data)."""
    try:
        leaves = treedef.flatten_up_to(mask)
    except (ValueError, TypeError) as e:
        raise ValueError(f"adamw: mask must have the structure of params ({treedef}); "
                         f"got {jax.tree_util.tree_structure(mask)}") from e
    out = []
    for m in leaves:
        if isinstance(m, jax.core.Tracer):
            raise TypeError("adamw: mask leaves must be Python bools (static), got a traced array")
        out.append(bool(m))
    return out


def _check_hparam(name: str, value: Any) -> None:
    """Host-side range checks on concrete values; traced values are the caller's business."""
    if isinstance(value, jax.core.Tracer):
        return
    v = jnp.asarray(value)
    if v.dtype == bool or not jnp.issubdtype(v.dtype, jnp.number):
        raise TypeError(f"adam: {name} must be a number or float array, got {value!r}")
    lo_ok = {"lr": v >= 0, "b1": v >= 0, "b2": v >= 0, "eps": v > 0,
             "weight_decay": v >= 0, "clip_norm": v > 0}[name]
    hi_ok = v < 1 if name in ("b1", "b2") else jnp.ones_like(v, bool)
    finite_ok = jnp.isfinite(v) | (name == "clip_norm")
    if not bool(jnp.all(lo_ok & hi_ok & finite_ok)):
        valid = {"lr": "finite >= 0", "b1": "in [0, 1)", "b2": "in [0, 1)", "eps": "finite > 0",
                 "weight_decay": "finite >= 0", "clip_norm": "> 0 (inf disables)"}[name]
        raise ValueError(f"adam: {name}={value!r} is invalid; expected {valid}")


# ---------------------------------------------------------------------------- the optimizer


def adamw(lr: ArrayLike = 1e-3, *, b1: ArrayLike = 0.9, b2: ArrayLike = 0.999,
          eps: ArrayLike = 1e-8, weight_decay: ArrayLike = 1e-4,
          clip_norm: ArrayLike | None = None, schedule: Schedule | None = None,
          mask: PyTree | Callable[[PyTree], PyTree] | None = None,
          skip_nonfinite: bool = True) -> Optimizer:
    """AdamW with bias correction, decoupled masked weight decay, global-norm clipping, a
    learning-rate schedule and a skip-on-non-finite guard (module docstring has the rule).

    Args:
        lr, b1, b2, eps, weight_decay: default hyper-parameters (overridable per `init`).
        clip_norm: global-norm threshold; None disables clipping (stored as inf).
        schedule: `Schedule`; default `constant()`.
        mask: which leaves decay: a pytree of bools matching params, a function
            `params -> that pytree`, or None for `default_decay_mask`.
        skip_nonfinite: skip updates whose gradient norm is not finite.

    Returns:
        `Optimizer(init, update, defaults)`.

    Raises:
        ValueError / TypeError: on out-of-range or non-numeric hyper-parameters.
    """
    schedule = constant() if schedule is None else schedule
    if not callable(schedule):
        raise TypeError(f"adamw: schedule must be callable, got {type(schedule).__name__}")
    mask_fn = default_decay_mask if mask is None else (mask if callable(mask) else (lambda p: mask))
    defaults = AdamHParams(lr=lr, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay,
                           clip_norm=math.inf if clip_norm is None else clip_norm)
    for name, value in defaults._asdict().items():
        _check_hparam(name, value)
    rule = _Rule(schedule, mask_fn, skip_nonfinite)

    def init(params: PyTree, **overrides: ArrayLike) -> AdamState:
        """A fresh state for `params`; keyword arguments override `defaults` (may be traced)."""
        return _init_state(defaults, params, overrides)

    def update(grads: PyTree, state: AdamState,
               params: PyTree) -> tuple[PyTree, AdamState, UpdateInfo]:
        """One step. grads/params: same structure. Returns (params, state, UpdateInfo)."""
        with jax.named_scope("optimizer"):  # profiles attribute the ops by scope
            return _update(rule, grads, state, params)

    return Optimizer(init, update, defaults)


class _Rule(NamedTuple):
    """The static part of an AdamW update: the schedule, which leaves decay, the guard."""

    schedule: Schedule
    mask_fn: Callable[[PyTree], PyTree]
    skip_nonfinite: bool


def _init_state(defaults: AdamHParams, params: PyTree,
                overrides: dict[str, ArrayLike]) -> AdamState:
    """Zero moments and counters; the hyper-parameters are `defaults` with `overrides`."""
    unknown = set(overrides) - set(AdamHParams._fields)
    if unknown:
        raise ValueError(f"adamw.init: unknown hyper-parameters {sorted(unknown)}; "
                         f"expected some of {AdamHParams._fields}")
    for name, value in overrides.items():
        _check_hparam(name, value)
    hp = AdamHParams(*(jnp.asarray(v, jnp.float32)
                       for v in defaults._replace(**overrides)))
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    return AdamState(step=jnp.zeros((), jnp.int32), mu=zeros,
                     nu=jax.tree_util.tree_map(jnp.zeros_like, params),
                     n_skipped=jnp.zeros((), jnp.int32), hparams=hp)


class _StepScalars(NamedTuple):
    """What every leaf's update of one step shares (b1 = b2 = 1 on a skipped step)."""

    b1: Array
    b2: Array
    bc1: Array  # 1 - b1^t, of the state's b1
    bc2: Array
    lr_t: Array
    skip: Array
    hp: AdamHParams


def _update(rule: _Rule, grads: PyTree, state: AdamState,
            params: PyTree) -> tuple[PyTree, AdamState, UpdateInfo]:
    """One AdamW step of every leaf, and the counters (module docstring)."""
    hp = state.hparams
    grads, gnorm = clip_by_global_norm(grads, hp.clip_norm)
    finite = jnp.isfinite(gnorm)
    # A skipped step runs the same elementwise update with b1 = b2 = 1, g = 0 and a zero
    # step for p, which returns m, v and p exactly. Selecting between the new and the old
    # moments instead made XLA copy every donated moment leaf before updating it (one copy
    # kernel each, the whole optimizer state re-read and re-written per step).
    skip = ~finite if rule.skip_nonfinite else jnp.zeros((), bool)
    b1 = jnp.where(skip, 1.0, hp.b1)
    b2 = jnp.where(skip, 1.0, hp.b2)
    t = (state.step + 1).astype(jnp.float32)
    lr_t = rule.schedule(state.step, hp.lr)
    bc1 = 1.0 - hp.b1 ** t
    bc2 = 1.0 - hp.b2 ** t
    treedef = jax.tree_util.tree_structure(params)
    decay = _static_mask(rule.mask_fn(params), treedef)
    sc = _StepScalars(b1, b2, bc1, bc2, lr_t, skip, hp)

    flat = [treedef.flatten_up_to(x) for x in (params, grads, state.mu, state.nu)]
    out = [_leaf_update(sc, rule.skip_nonfinite, *args)
           for args in zip(*flat, decay, strict=True)]
    new_p, new_m, new_v = (treedef.unflatten([o[i] for o in out]) for i in range(3))
    if rule.skip_nonfinite:
        step = state.step + finite.astype(jnp.int32)
        n_skipped = state.n_skipped + (~finite).astype(jnp.int32)
    else:
        step, n_skipped = state.step + 1, state.n_skipped
    new_state = AdamState(step=step, mu=new_m, nu=new_v, n_skipped=n_skipped, hparams=hp)
    return new_p, new_state, UpdateInfo(grad_norm=gnorm, lr=lr_t, skipped=skip)


def _leaf_update(sc: _StepScalars, skip_nonfinite: bool, p: Array, g: Array, m: Array,
                 v: Array, decays: bool) -> tuple[Array, Array, Array]:
    """(p, m, v) of one leaf after the step."""
    if skip_nonfinite:
        g = jnp.where(sc.skip, jnp.zeros_like(g), g)
    m = sc.b1.astype(m.dtype) * m + (1.0 - sc.b1).astype(m.dtype) * g
    v = sc.b2.astype(v.dtype) * v + (1.0 - sc.b2).astype(v.dtype) * jnp.square(g)
    u = (m / sc.bc1) / (jnp.sqrt(v / sc.bc2) + sc.hp.eps)
    if decays:
        u = u + sc.hp.weight_decay * p
    return (p - jnp.where(sc.skip, 0.0, sc.lr_t * u).astype(p.dtype)), m, v


def adam(lr: ArrayLike = 1e-3, *, b1: ArrayLike = 0.9, b2: ArrayLike = 0.999,
         eps: ArrayLike = 1e-8, clip_norm: ArrayLike | None = None,
         schedule: Schedule | None = None, skip_nonfinite: bool = True) -> Optimizer:
    """Adam (Kingma & Ba 2015): `adamw` with weight_decay = 0."""
    return adamw(lr, b1=b1, b2=b2, eps=eps, weight_decay=0.0, clip_norm=clip_norm,
                 schedule=schedule, skip_nonfinite=skip_nonfinite)
