"""The two distribution quantiles the runtime needs, without scipy.stats (whose
import alone costs the agent about 70 MB on the Pi): the chi-square inverse survival
function for integer degrees of freedom, and the standard normal's."""

from __future__ import annotations

import math
from functools import lru_cache
from statistics import NormalDist


def chi2_sf(x: float, dof: int) -> float:
    """P(X > x) for X chi-square with ``dof`` (a positive integer) degrees of freedom:
    the closed forms of the regularized upper incomplete gamma at half-integers."""
    if dof < 1 or int(dof) != dof:
        raise ValueError(f"degrees of freedom must be a positive integer, got {dof!r}")
    if x <= 0.0:
        return 1.0
    half = 0.5 * x
    if dof % 2 == 0:
        term = total = math.exp(-half)
        for i in range(1, dof // 2):
            term *= half / i
            total += term
        return min(1.0, total)
    total = math.erfc(math.sqrt(half))
    term = math.exp(-half) * math.sqrt(half / math.pi) * 2.0
    for i in range(1, (dof + 1) // 2):
        total += term
        term *= half / (i + 0.5)
    return min(1.0, total)


@lru_cache(maxsize=64)
def chi2_isf(p: float, dof: int) -> float:
    """The x with P(X > x) = ``p`` for X chi-square with ``dof`` degrees of freedom
    (bisection on :func:`chi2_sf`, to a relative 1e-12)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {p!r}")
    low, high = 0.0, max(1.0, 2.0 * dof)
    while chi2_sf(high, dof) > p:
        low, high = high, 2.0 * high
    for _ in range(200):
        mid = 0.5 * (low + high)
        if chi2_sf(mid, dof) > p:
            low = mid
        else:
            high = mid
        if high - low <= 1e-12 * high:
            break
    return 0.5 * (low + high)


def normal_isf(p: float) -> float:
    """The z with P(Z > z) = ``p`` for a standard normal Z."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {p!r}")
    return -NormalDist().inv_cdf(p)
