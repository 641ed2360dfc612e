"""Chi-square quantiles (the Mahalanobis gates) in plain Python: no scipy on the daemon's import path.

For k degrees of freedom the chi-square distribution is Gamma(a = k/2) scaled by 2, and for an integer or a
half-integer a the regularized upper incomplete gamma function has a closed form (Abramowitz & Stegun 6.5.13,
26.4.4 and 26.4.5):

    Q(m, x)       = e^-x sum_{j=0}^{m-1} x^j / j!
    Q(m + 1/2, x) = erfc(sqrt x) + e^-x sum_{j=0}^{m-1} x^(j+1/2) / Gamma(j + 3/2)

A finite sum, exact up to rounding, so the quantile is a root-finding problem on a function known to ~1e-15.
Below the median the lower function P = 1 - Q would cancel, so there P comes from its power series
(A&S 6.5.29). The root is bracketed and found by Newton steps that fall back to bisection (rtsafe).
"""

from __future__ import annotations

import math

_MAX_ITERATIONS = 200


def _upper(k: int, x: float) -> float:
    """Q(k/2, x): the probability that a Gamma(k/2) variate exceeds x (x >= 0)."""
    if x <= 0.0:
        return 1.0
    half = k % 2 == 1
    m = k // 2
    if half:
        total = 0.0
        term = 2.0 * math.sqrt(x / math.pi)  # x^(1/2) / Gamma(3/2)
        for j in range(m):
            total += term
            term *= x / (j + 1.5)
        return math.erfc(math.sqrt(x)) + math.exp(-x) * total
    total = 0.0
    term = 1.0
    for j in range(m):
        total += term
        term *= x / (j + 1)
    return math.exp(-x) * total


def _lower(k: int, x: float) -> float:
    """P(k/2, x) by its power series: x^a e^-x / Gamma(a+1) sum_n x^n / ((a+1)...(a+n)), accurate for small P."""
    if x <= 0.0:
        return 0.0
    a = 0.5 * k
    total = term = 1.0
    n = 0
    while term > 1e-17 * total and n < 10_000:
        n += 1
        term *= x / (a + n)
        total += term
    return math.exp(a * math.log(x) - x - math.lgamma(a + 1.0)) * total


def _density(k: int, x: float) -> float:
    """Gamma(k/2) density at x > 0."""
    a = 0.5 * k
    return math.exp((a - 1.0) * math.log(x) - x - math.lgamma(a))


def chi2_ppf(probability: float, dof: int) -> float:
    """Quantile of the chi-square distribution: the x with P(X <= x) = probability, for dof >= 1 and 0 < p < 1."""
    if not isinstance(dof, int) or dof < 1:
        raise ValueError(f"degrees of freedom must be a positive integer, got {dof!r}")
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    # Solve in the tail that is small, so the target keeps its relative precision: 1 - p is exact for p >= 0.5.
    upper = probability >= 0.5
    target = 1.0 - probability if upper else probability

    def residual(x: float) -> float:
        # decreasing in x for the upper tail, increasing for the lower; made increasing for both
        return target - _upper(dof, x) if upper else _lower(dof, x) - target

    a = 0.5 * dof
    lo, hi = 0.0, max(1.0, a)
    while residual(hi) < 0.0:
        lo, hi = hi, 2.0 * hi
    x = 0.5 * (lo + hi)
    for _ in range(_MAX_ITERATIONS):
        f = residual(x)
        if f == 0.0:
            break
        if f < 0.0:
            lo = x
        else:
            hi = x
        step = f / _density(dof, x)  # d(residual)/dx is the density in both tails
        new = x - step
        if not lo < new < hi:
            new = 0.5 * (lo + hi)  # Newton left the bracket: bisect instead
        if abs(new - x) <= 4e-16 * x or hi - lo <= 4e-16 * hi:
            x = new
            break
        x = new
    return 2.0 * x
