"""The t interval against scipy.stats.t."""

import math

import numpy as np
import pytest
import scipy.stats as st

from contactjax.eval.stats import betainc, t_cdf, t_interval, t_ppf


@pytest.mark.parametrize("df", [1, 2, 3, 4, 7, 30, 250])
def test_t_ppf_and_cdf_match_scipy(df):
    for q in (0.5, 0.6, 0.9, 0.975, 0.995, 0.025):
        assert t_ppf(q, df) == pytest.approx(st.t.ppf(q, df), rel=1e-10, abs=1e-12)
    for t in (-3.0, -0.5, 0.0, 0.7, 2.5, 40.0):
        assert t_cdf(t, df) == pytest.approx(st.t.cdf(t, df), rel=1e-10, abs=1e-14)


def test_betainc_matches_scipy():
    from scipy.special import betainc as ref

    for a, b, x in [(0.5, 0.5, 0.3), (2.0, 3.0, 0.9), (10.0, 0.5, 0.99), (1.0, 1.0, 0.25)]:
        assert betainc(a, b, x) == pytest.approx(ref(a, b, x), rel=1e-10)


@pytest.mark.parametrize("values", [[1.0, 2.0, 3.5], [0.2, 0.25, 0.21, 0.3, 0.22], [5.0, 5.0]])
def test_t_interval_matches_scipy(values):
    ci = t_interval(values)
    assert ci.mean == pytest.approx(np.mean(values))
    if np.std(values) == 0:
        assert ci.lo == ci.hi == ci.mean
    else:
        lo, hi = st.t.interval(0.95, len(values) - 1, loc=np.mean(values), scale=st.sem(values))
        assert (ci.lo, ci.hi) == (pytest.approx(lo, rel=1e-9), pytest.approx(hi, rel=1e-9))
    assert ci.n == len(values)


def test_t_interval_single_seed_is_undefined():
    ci = t_interval([0.3])
    assert ci.mean == 0.3 and math.isnan(ci.lo) and math.isnan(ci.hi) and ci.n == 1


def test_errors():
    with pytest.raises(ValueError, match="values: expected a non-empty"):
        t_interval([])
    with pytest.raises(ValueError, match="confidence"):
        t_interval([1.0, 2.0], confidence=1.5)
    with pytest.raises(ValueError, match="q in"):
        t_ppf(1.0, 3)
    with pytest.raises(ValueError, match="df > 0"):
        t_cdf(0.1, 0)
    with pytest.raises(ValueError, match="x in"):
        betainc(1.0, 1.0, 1.5)
