"""The one explicit Runge–Kutta step, over pytree states, for any ButcherTableau.

Hairer, Nørsett & Wanner, *Solving ODEs I* (1993), §II.1 (explicit RK methods) and §II.4
(embedded pairs). Stage combinations skip zero coefficients so XLA fuses each one into a single
elementwise kernel per leaf.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax

from contactjax._types import Array, PyTree
from contactjax.ode.dopri5 import ButcherTableau

# Classic fourth-order Runge–Kutta (Kutta 1901); HNW I, Table II.1.1.
RK4 = ButcherTableau(
    c=(0.0, 0.5, 0.5, 1.0),
    a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
    b=(1 / 6, 1 / 3, 1 / 3, 1 / 6),
    b_err=None,
    order=4,
    fsal=False,
)

# Bogacki & Shampine (1989), "A 3(2) pair of Runge-Kutta formulas", Appl. Math. Lett. 2(4):
# 321-325. Four stages, FSAL, 3rd-order propagation with an embedded 2nd-order estimate: half
# the sequential evaluations of Dormand–Prince per step, for solves whose steps are bounded by
# landings rather than by accuracy (backsolve's backward pass over dense save times).
BOSH3 = ButcherTableau(
    c=(0.0, 1 / 2, 3 / 4, 1.0),
    a=((), (1 / 2,), (0.0, 3 / 4), (2 / 9, 1 / 3, 4 / 9)),
    b=(2 / 9, 1 / 3, 4 / 9, 0.0),
    b_err=(2 / 9 - 7 / 24, 1 / 3 - 1 / 4, 4 / 9 - 1 / 3, -1 / 8),
    order=3,
    fsal=True,
)

VectorField = Callable[[PyTree, Array], PyTree]


def combine(y: PyTree, h: Array, coeffs: Sequence[float], ks: Sequence[PyTree]) -> PyTree:
    """y + h Σ_j coeffs_j k_j, leaf by leaf (zero coefficients skipped)."""
    terms = [(float(c), k) for c, k in zip(coeffs, ks, strict=False) if c != 0.0]
    if not terms:
        return y

    def leaf(yl, *kl):
        acc = terms[0][0] * kl[0]
        for (c, _), k in zip(terms[1:], kl[1:], strict=True):
            acc = acc + c * k
        return yl + (h * acc).astype(yl.dtype)

    return jax.tree.map(leaf, y, *[k for _, k in terms])


def rk_stages(fn: VectorField, t: Array, y: PyTree, f0: PyTree, h: Array,
              tab: ButcherTableau, n_stages: int | None = None) -> list[PyTree]:
    """Stage derivatives k_1..k_s of one step from (t, y) with signed step h; k_1 = f0.

    For an FSAL tableau the last stage is f at the propagated solution y1 (which is the last
    stage's input), so it is returned as the next step's k_1. n_stages: compute only the first
    n_stages (default all).
    """
    ks = [f0]
    for i in range(1, len(tab.c) if n_stages is None else n_stages):
        yi = combine(y, h, tab.a[i], ks)
        ks.append(fn(yi, t + tab.c[i] * h))
    return ks


def rk_step(fn: VectorField, t: Array, y: PyTree, f0: PyTree, h: Array,
            tab: ButcherTableau) -> tuple[PyTree, PyTree | None, list[PyTree]]:
    """One step: (y1, error estimate or None, stage derivatives [k_1..k_s]).

    y1 = y + h Σ b_j k_j; error = h Σ (b_j - b̂_j) k_j (HNW I, §II.4).
    """
    ks = rk_stages(fn, t, y, f0, h, tab)
    y1 = combine(y, h, tab.b, ks)
    if tab.b_err is None:
        return y1, None, ks
    return y1, weighted_sum(h, tab.b_err, ks), ks


def weighted_sum(h: Array, coeffs: Sequence[float], ks: Sequence[PyTree]) -> PyTree:
    """h Σ_j coeffs_j k_j, leaf by leaf (zero coefficients skipped; at least one nonzero)."""
    terms = [(float(c), k) for c, k in zip(coeffs, ks, strict=False) if c != 0.0]

    def leaf(*kl):
        acc = terms[0][0] * kl[0]
        for (c, _), k in zip(terms[1:], kl[1:], strict=True):
            acc = acc + c * k
        return (h * acc).astype(kl[0].dtype)

    return jax.tree.map(leaf, *[k for _, k in terms])
