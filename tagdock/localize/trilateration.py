"""The seed study's range-only method, kept for comparison: ranges to four or
more tag centres, least squares for the position only.

The study had no orientation; the rotation reported here is the mean of the
per-tag rotations ``map_R_tag @ tag_R_camera`` (from each tag's chosen IPPE
solution, flips included), and its covariance block is a large constant
(``trilateration_rotation_sigma``): only the position block is meaningful.
"""

from __future__ import annotations

import math

import numpy as np

from tagdock.geometry import make_transform, rotation_mean
from tagdock.localize.config import LocalizerConfig
from tagdock.localize.covariance import range_position_covariance, trilateration_covariance
from tagdock.localize.noise import tag_sigmas
from tagdock.localize.observations import Observation, has_pose
from tagdock.localize.projection import Reprojection
from tagdock.localize.result import (
    LocalizationResult,
    Method,
    Reason,
    Status,
    TagReason,
    dropout,
)


def trilaterate(
    observations: list[Observation],
    rejected: dict[int, str],
    config: LocalizerConfig,
    reprojection: Reprojection,
) -> LocalizationResult:
    """The position from the ranges to the observed tags' centres (see the module)."""
    no_pose = {o.id: TagReason.NON_FINITE.value for o in observations if not has_pose(o)}
    observations = [o for o in observations if has_pose(o)]
    rejected = {**rejected, **no_pose}
    if len(observations) < config.trilateration_min_tags:
        return dropout(Method.TRILATERATION, Reason.TOO_FEW_TAGS, rejected)
    centres = np.stack([o.centre_map for o in observations])
    ranges = np.array([o.range for o in observations])
    # Range noise from the corner noise: r ~ f s / side, so dr ~ r * dside / side.
    corner = tag_sigmas(observations, config)
    sigmas = np.array(
        [
            max(o.range * s / max(o.detection.side_px, 1e-6), 1e-6)
            for o, s in zip(observations, corner, strict=True)
        ]
    )
    normals = np.stack([o.map_R_tag[:, 2] for o in observations])
    start = _trilateration_start(centres, ranges, normals)
    if start is None:
        return dropout(Method.TRILATERATION, Reason.AMBIGUOUS, rejected)

    def residuals(p: np.ndarray) -> np.ndarray:
        return (np.linalg.norm(centres - p, axis=1) - ranges) / sigmas

    from scipy.optimize import least_squares  # here: only this method needs scipy

    solution = least_squares(residuals, start, method="lm")
    position = solution.x
    if not np.all(np.isfinite(position)):
        return dropout(Method.TRILATERATION, Reason.AMBIGUOUS, rejected)
    position_cov_map = range_position_covariance(solution.jac, solution.fun, config)
    if position_cov_map is None:
        return dropout(Method.TRILATERATION, Reason.AMBIGUOUS, rejected)

    # twins[0] = map_T_tag @ inv(camera_T_tag) of the chosen IPPE solution
    map_R_cameras = [o.twins[0][:3, :3] for o in observations]
    map_R_camera = rotation_mean(np.stack(map_R_cameras))
    map_T_camera = make_transform(map_R_camera, position)

    points_map = np.concatenate([o.corners_map for o in observations])
    pixels = np.concatenate([o.corners_px for o in observations])
    state = reprojection.residuals(map_T_camera, points_map, pixels, jacobian=False)
    rms = None if state is None else math.sqrt(float(state[0] @ state[0]) / len(pixels))
    return LocalizationResult(
        status=Status.FIX,
        method=Method.TRILATERATION,
        map_T_camera=map_T_camera,
        covariance=trilateration_covariance(position_cov_map, map_R_camera, config),
        tags_used=sorted(o.id for o in observations),
        tags_rejected=dict(rejected),
        reprojection_rms=rms,
    )


def _trilateration_start(
    centres: np.ndarray, ranges: np.ndarray, normals: np.ndarray
) -> np.ndarray | None:
    """Linearised closed form: subtracting the first sphere from the others gives
    ``2 (c_i - c_0) . p = r_0^2 - r_i^2 + |c_i|^2 - |c_0|^2``. With (nearly) coplanar
    centres the offset from the plane comes from the mean range, on the side the tags
    face. None when the centres are (nearly) collinear."""
    origin = centres.mean(axis=0)
    c = centres - origin
    A = 2.0 * (c[1:] - c[0])
    b = ranges[0] ** 2 - ranges[1:] ** 2 + np.sum(c[1:] ** 2, axis=1) - np.sum(c[0] ** 2)
    _, s, Vt = np.linalg.svd(A)
    if len(s) < 2 or s[1] < 1e-3 * s[0]:
        return None
    if len(s) >= 3 and s[2] >= 0.05 * s[0]:
        return origin + np.linalg.lstsq(A, b, rcond=None)[0]
    # Planar: solve in the plane, then step off it along the normal.
    basis = Vt[:2]
    in_plane = np.linalg.lstsq(A @ basis.T, b, rcond=None)[0] @ basis
    normal = Vt[2]
    if normal @ normals.mean(axis=0) < 0:
        normal = -normal
    distances = ranges**2 - np.sum((in_plane - c) ** 2, axis=1)
    height = math.sqrt(max(float(np.mean(distances)), 0.0))
    return origin + in_plane + height * normal
