"""Protection levels: bounds on a fix's position error at a stated probability,
from its covariance and the consistency of its tags (solution separation, as in
RAIM/ARAIM for satellite navigation).

Hypotheses: no tag is wrong (the fault-free solution, covariance ``C0``), or tag
``k`` is wrong (moved, misread, mis-sized) and the solution without it, ``x_k``, is
right. Under the first the error is within ``K0 sigma0``; under the second it is
within ``|x_k - x0| + Kf sigma_k``: the protection level is the largest of these,
so tags that pull apart widen it even when no tag is bad enough to reject. A tag
is wrong with a prior probability ``tag_fault_probability`` per frame, so a fault
hypothesis needs its bound to hold only with ``risk / tag_fault_probability``
(``Kf < K0``), as ARAIM allocates its integrity budget. The
solutions without one tag are one Gauss-Newton step from the full one
(``x_k - x0 = H_k^-1 J_k^T r_k`` with ``H_k = H - J_k^T J_k``, whitened rows).

Horizontal is the map's x-y plane, vertical its z (CONTRACT: the map is z up;
only a gravity-aligned map makes that the true vertical). ``K`` for the horizontal
bound is ``sqrt(chi2_2.isf(p))`` on the major axis of the 2x2 covariance (the
error is outside it with probability at most ``p``), for the vertical
``norm.isf(p / 2)``. A single tag has no redundancy: its bound is the fault-free
one, as is a tag without which the others do not determine the pose. The vehicle
priors are checked by the consistency monitor (:mod:`~tagdock.localize.priors`),
not here.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from tagdock.localize.result import ProtectionLevel
from tagdock.stats import chi2_isf, normal_isf

MAX_CONDITION = 1e12  # a solution without tag k that is not determined: that tag is unmonitored


@lru_cache(maxsize=16)
def multipliers(probability_of_exceeding: float) -> tuple[float, float]:
    """(horizontal, vertical) sigma multipliers for a bound exceeded with at most
    ``probability_of_exceeding``."""
    p = probability_of_exceeding
    return math.sqrt(chi2_isf(p, 2)), normal_isf(p / 2)


def _bounds(position_cov_map: np.ndarray, k_h: float, k_v: float) -> tuple[float, float]:
    major = float(np.linalg.eigvalsh(position_cov_map[:2, :2])[-1])
    return k_h * math.sqrt(max(major, 0.0)), k_v * math.sqrt(max(position_cov_map[2, 2], 0.0))


def protection_level(
    map_T_camera: np.ndarray,
    covariance: np.ndarray,
    tag_J: np.ndarray,
    tag_r: np.ndarray,
    extra_J: np.ndarray,
    inflation: float,
    shared: np.ndarray | None,
    common: np.ndarray | None,
    risk: float,
    fault_probability: float,
) -> ProtectionLevel:
    """The protection level of a fix.

    ``covariance``: the fix's 6x6 (right perturbation, camera frame); ``tag_J``
    (n, 8, 6) and ``tag_r`` (n, 8): each tag's whitened corner Jacobian and residuals
    at the fix; ``extra_J`` (m, 6): the prior rows' Jacobian; ``inflation``: the
    factor the covariance was scaled by for its residual; ``shared`` (6,): the
    frame-wide corner bias's effect on the pose already in ``covariance`` (its
    ``outer(shared, shared)`` term is added to every hypothesis too), or None;
    ``common`` (6x6): the map error shared by the tags, already in ``covariance`` and
    added to every hypothesis too (no subset of the tags is free of it), or None;
    ``risk``: the probability the bound may be exceeded; ``fault_probability``: a
    tag's prior probability of being wrong."""
    R = map_T_camera[:3, :3]
    horizontal, vertical = _bounds(R @ covariance[3:, 3:] @ R.T, *multipliers(risk))
    k_h, k_v = multipliers(min(0.5, risk / fault_probability))
    n = len(tag_J)
    if n < 2:
        return ProtectionLevel(horizontal, vertical, 1.0 - risk)
    H = np.einsum("kri,krj->ij", tag_J, tag_J) + extra_J.T @ extra_J
    for k in range(n):
        H_k = H - tag_J[k].T @ tag_J[k]
        if np.linalg.cond(H_k) > MAX_CONDITION:
            continue
        H_k_inv = np.linalg.inv(H_k)
        delta = H_k_inv @ (tag_J[k].T @ tag_r[k])
        C_k = inflation * H_k_inv
        if shared is not None:
            C_k = C_k + np.outer(shared, shared)
        if common is not None:
            C_k = C_k + common
        separation = R @ delta[3:]
        h_k, v_k = _bounds(R @ C_k[3:, 3:] @ R.T, k_h, k_v)
        horizontal = max(horizontal, float(np.linalg.norm(separation[:2])) + h_k)
        vertical = max(vertical, abs(float(separation[2])) + v_k)
    return ProtectionLevel(horizontal, vertical, 1.0 - risk)
