"""Order conditions of the Dormand–Prince tableau and its dense output (HNW I, §II.2, §II.6)."""

import numpy as np
import pytest
from jax import enable_x64

from contactjax.ode.dopri5 import DOPRI5, dense_weights
from contactjax.ode.runge_kutta import BOSH3, RK4


def _matrix(tab):
    s = len(tab.c)
    a = np.zeros((s, s))
    for i, row in enumerate(tab.a):
        a[i, : len(row)] = row
    return a, np.array(tab.c)


def _conditions(w, a, c):
    """The 17 rooted-tree order conditions up to order 5: (value, expected, order)."""
    e = np.ones_like(c)
    ac, ac2, ac3 = a @ c, a @ c**2, a @ c**3
    return [
        (w @ e, 1, 1), (w @ c, 1 / 2, 2), (w @ c**2, 1 / 3, 3), (w @ ac, 1 / 6, 3),
        (w @ c**3, 1 / 4, 4), (w @ (c * ac), 1 / 8, 4), (w @ ac2, 1 / 12, 4),
        (w @ (a @ ac), 1 / 24, 4),
        (w @ c**4, 1 / 5, 5), (w @ (c**2 * ac), 1 / 10, 5), (w @ (c * ac2), 1 / 15, 5),
        (w @ (c * (a @ ac)), 1 / 30, 5), (w @ ac**2, 1 / 20, 5), (w @ ac3, 1 / 20, 5),
        (w @ (a @ (c * ac)), 1 / 40, 5), (w @ (a @ ac2), 1 / 60, 5),
        (w @ (a @ (a @ ac)), 1 / 120, 5),
    ]


@pytest.mark.parametrize("tab", [DOPRI5, RK4, BOSH3], ids=["dopri5", "rk4", "bosh3"])
def test_row_sums_and_order(tab):
    a, c = _matrix(tab)
    np.testing.assert_allclose(a.sum(1), c, atol=1e-15)
    b = np.array(tab.b)
    for val, expected, order in _conditions(b, a, c):
        if order <= tab.order:
            assert val == pytest.approx(expected, abs=1e-14)
    if tab.order < 5:  # not of a higher order: some condition of the next order fails
        assert any(abs(v - e) > 1e-3 for v, e, o in _conditions(b, a, c) if o == tab.order + 1)


@pytest.mark.parametrize("tab", [DOPRI5, BOSH3], ids=["dopri5", "bosh3"])
def test_embedded_solution_is_exactly_one_order_lower_and_fsal(tab):
    a, c = _matrix(tab)
    b_hat = np.array(tab.b) - np.array(tab.b_err)
    conds = _conditions(b_hat, a, c)
    assert all(abs(v - e) < 1e-14 for v, e, o in conds if o <= tab.order - 1)
    assert any(abs(v - e) > 1e-6 for v, e, o in conds if o == tab.order)
    # FSAL: the last stage is evaluated at the propagated solution.
    np.testing.assert_allclose(a[-1], tab.b, atol=0)


@pytest.mark.parametrize("theta", [0.1, 0.37, 0.5, 0.8, 1.0])
def test_dense_output_order_conditions(theta):
    """w(θ) must satisfy the order conditions with right-hand sides scaled by θ^order."""
    a, c = _matrix(DOPRI5)
    with enable_x64():
        w = np.asarray(dense_weights(np.float64(theta)))
    for val, expected, order in _conditions(w, a, c):
        if order <= 4:
            assert val == pytest.approx(expected * theta**order, abs=1e-13)
    np.testing.assert_allclose(np.asarray(dense_weights(np.float32(0.0))), 0.0, atol=0)
