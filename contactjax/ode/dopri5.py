"""Dormand–Prince 5(4) Butcher tableau and its dense-output weights (data only).

Tableau: Dormand & Prince (1980), "A family of embedded Runge-Kutta formulae",
J. Comput. Appl. Math. 6(1):19-26. Seven stages, first-same-as-last (the 7th stage is f at the
5th-order solution), 5th-order propagation with an embedded 4th-order error estimate.

Dense output: the order-4 continuous extension of Hairer, Nørsett & Wanner, *Solving Ordinary
Differential Equations I* (2nd ed., 1993), §II.6, as coded in their DOPRI5 (coefficients d_j,
after Shampine 1986). Written as weights w_j(θ) so that y(t + θh) = y + h Σ_j w_j(θ) k_j.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from contactjax._types import Array


class ButcherTableau(NamedTuple):
    """An explicit Runge–Kutta tableau with s stages (lower-triangular a).

    c: [s] nodes; a: s rows, row i has i coefficients; b: [s] propagation weights;
    b_err: [s] b - b_hat (error-estimate weights) or None for a fixed-step method;
    order: order of b; fsal: whether stage s is f at the propagated solution.
    """

    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    b_err: tuple[float, ...] | None
    order: int
    fsal: bool


_B5 = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0)
_B4 = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)

DOPRI5 = ButcherTableau(
    c=(0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0),
    a=(
        (),
        (1 / 5,),
        (3 / 40, 9 / 40),
        (44 / 45, -56 / 15, 32 / 9),
        (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
        (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
        _B5[:6],
    ),
    b=_B5,
    b_err=tuple(b5 - b4 for b5, b4 in zip(_B5, _B4, strict=True)),
    order=5,
    fsal=True,
)

# DOPRI5's d_j (HNW I, §II.6): the θ²(1-θ)² term of the continuous extension.
_D = np.array([
    -12715105075 / 11282082432, 0.0, 87487479700 / 32700410799, -10690763975 / 1880347072,
    701980252875 / 199316789632, -1453857185 / 822651844, 69997945 / 29380423,
])
_E1 = np.eye(7)[0]
_E7 = np.eye(7)[6]
_BV = np.array(_B5)


def dense_weights(theta: Array) -> Array:
    """Dense-output weights w(θ): [..., 7] for θ: [...] in [0, 1].

    y(t + θh) = y + h Σ_j w_j(θ) k_j. w(0) = 0 and w(1) = b exactly, so the interpolant matches
    the step's endpoints; it is accurate to O(h^5) locally (order 4).
    """
    th = jnp.asarray(theta)[..., None]
    one_m = 1.0 - th
    # HNW's y + θ(r2 + (1-θ)(r3 + θ(r4 + (1-θ) r5))) with r2 = hΣb k, r3 = h k1 - r2,
    # r4 = r2 - h k7 - r3, r5 = hΣd k, expanded into per-stage weights.
    return (th * _BV + th * one_m * (_E1 - _BV) + th * th * one_m * (2 * _BV - _E1 - _E7)
            + (th * one_m) ** 2 * _D).astype(th.dtype)
