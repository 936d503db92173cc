"""Confidence intervals over seeds: Student's t interval of the mean, without scipy.

The t quantile is the inverse (by bisection) of the t CDF, written with the regularized
incomplete beta function evaluated by its continued fraction (Press et al., Numerical Recipes,
3rd ed., sec. 6.4, modified Lentz's method). scipy is an optional extra here, so it is only the
reference in the tests.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta function I_x(a, b) for a, b > 0 and x in [0, 1]."""
    if not (a > 0 and b > 0):
        raise ValueError(f"betainc: expected a > 0 and b > 0, got a={a}, b={b}")
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"betainc: expected x in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    lbeta = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    front = math.exp(lbeta + a * math.log(x) + b * math.log1p(-x))
    # the continued fraction converges fast for x < (a + 1) / (a + b + 2); use symmetry otherwise
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """CDF of Student's t distribution with `df` degrees of freedom."""
    if not df > 0:
        raise ValueError(f"t_cdf: expected df > 0, got df={df}")
    tail = 0.5 * betainc(0.5 * df, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


def t_ppf(q: float, df: float) -> float:
    """Quantile of Student's t: the t with t_cdf(t, df) = q, q in (0, 1)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"t_ppf: expected q in (0, 1), got q={q}")
    if not df > 0:
        raise ValueError(f"t_ppf: expected df > 0, got df={df}")
    if q < 0.5:
        return -t_ppf(1.0 - q, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


class Interval(NamedTuple):
    """Mean over seeds with a two-sided t interval; lo = hi = nan when n < 2."""

    mean: float
    lo: float
    hi: float
    n: int

    @property
    def half_width(self) -> float:
        return 0.5 * (self.hi - self.lo)


def t_interval(values: Sequence[float], confidence: float = 0.95) -> Interval:
    """Student's t confidence interval of the mean of `values` (one value per seed).

    Args:
      values: per-seed values; non-finite values make the mean and interval non-finite.
      confidence: two-sided coverage in (0, 1).

    Returns:
      Interval(mean, lo, hi, n): mean +- t_{(1+confidence)/2, n-1} * s / sqrt(n) with s the
      sample standard deviation (ddof = 1). With a single value the interval is undefined: lo and
      hi are NaN and the report says "1 seed".

    Raises:
      ValueError: if `values` is empty or `confidence` is outside (0, 1).
    """
    v = np.asarray(list(values), dtype=np.float64)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"values: expected a non-empty 1-d sequence, got shape {v.shape}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a value in (0, 1), got {confidence}")
    mean = float(np.mean(v))
    n = int(v.size)
    if n < 2:
        return Interval(mean, math.nan, math.nan, n)
    half = t_ppf(0.5 * (1.0 + confidence), n - 1) * float(np.std(v, ddof=1)) / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, n)


__all__ = ["Interval", "betainc", "t_cdf", "t_interval", "t_ppf"]
