"""Corner noise: how far each detected corner may be from the true one, per tag,
as the whitening of the corner residuals that the final fit, the covariance and
the protection levels use.

The model, from corner errors measured against the simulator's exact projections
(1 300 tags, 640x360 to 1280x720, tags 12-110 px wide, blur 0.7-1.5 px, haze and
noise varied; ``bench/localize.py --corner-noise`` reprints the table):

- Per image coordinate, a corner's RMS error is ``floor + k (w / w0)^2 / side^2``
  pixels (``side``: the tag's mean side in pixels; ``w``: the edge blur, ``w0`` the
  ``edge_blur_px`` the coefficient ``k`` was measured at). The error grows with
  blur relative to the size of the tag's cells (a blurred 2-px border cell pulls
  the fitted edge): 0.29 px at 13 px, 0.12 at 27, 0.07 at 50, 0.05 at 85
  (blur 0.7 px); 0.37 / 0.28 / 0.15 px at 27 / 33 / 50 px with 1.5 px of blur.
  Obliquity adds ``1 / sqrt(cos(off_axis))`` (x1.25 at 50-65 deg, x2 past 65).
- A detector that measures its own corners' noise (a ``corner_sigma_px`` attribute
  on the detection, from contrast and edge sharpness) is believed instead of the
  side-length model; one that measures the edge blur (``blur_px``) sets ``w``.
- Small blurred tags also look slightly too large: their corners sit outward by
  about ``scale_bias_px2 (w / w0)^2 / side^2`` pixels (0.1 px at 17 px), the same way
  on every tag of a frame, so it does not average out over tags. It enters the
  covariance as a shared radial error (:func:`scale_pattern`), not the weights.
- The tag's own evidence: its single-tag IPPE fit leaves 2 of its 8 coordinates
  degrees of freedom, so its RMS residual (per coordinate) is about half the corner
  noise; a tag whose residual says more than the model is given
  ``2 x reprojection_error``. This is what carries murky, dim or noisy water, which
  the size model does not see (3-sigma coverage of the corner errors 94-97 % → 99 %
  at the simulator's moderate, shallow and dim levels).
- A mapped tag's own pose covariance (the map file's ``covariance``) moves its four
  corners together: it adds a full 8x8 block per tag (:func:`whiteners`).

``LocalizerConfig.sigma_px`` set to a number replaces the model by that constant.
"""

from __future__ import annotations

import math

import numpy as np

from tagdock.geometry import skew
from tagdock.localize.config import LocalizerConfig
from tagdock.localize.observations import Observation
from tagdock.localize.projection import Reprojection

SIGMA_FIELD = "corner_sigma_px"  # a detector's own per-corner sigma (px), when it has one
BLUR_FIELD = "blur_px"  # a detector's measured edge blur (px), when it has one
MAX_OBLIQUITY_DEG = 80.0  # the obliquity factor stops growing here
RESIDUAL_FACTOR = 2.0  # corner noise per IPPE residual (RMS per coordinate, 2 of 8 dof left)


def _measured(detection: object, name: str) -> float | None:
    value = getattr(detection, name, None)
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) and value > 0 else None


def _blur_ratio(observation: Observation, config: LocalizerConfig) -> float:
    blur = _measured(observation.detection, BLUR_FIELD)
    return 1.0 if blur is None else blur / config.edge_blur_px


def tag_sigmas(observations: list[Observation], config: LocalizerConfig) -> np.ndarray:
    """Per tag, the corner noise (px, per image coordinate) the model predicts."""
    out = np.empty(len(observations))
    for k, o in enumerate(observations):
        if config.sigma_px is not None:
            out[k] = config.sigma_px
            continue
        own = _measured(o.detection, SIGMA_FIELD)
        if own is not None:
            sigma = max(own, config.noise_floor_px)
        else:
            side = max(float(o.detection.side_px), 4.0)
            cos = math.cos(math.radians(min(o.detection.off_axis_deg, MAX_OBLIQUITY_DEG)))
            blur = config.noise_blur_px2 * _blur_ratio(o, config) ** 2
            sigma = (config.noise_floor_px + blur / side**2) / math.sqrt(cos)
        residual = float(o.detection.reprojection_error)
        out[k] = max(sigma, RESIDUAL_FACTOR * residual) if math.isfinite(residual) else sigma
    return out


def scale_pattern(observations: list[Observation], config: LocalizerConfig) -> np.ndarray | None:
    """The shared outward corner error of a frame (8n,) pixels: each tag's corners
    pushed away from its centre by its expected scale bias; None when the model is
    off (a constant ``sigma_px``) or the bias is zero."""
    if config.sigma_px is not None or config.scale_bias_px2 == 0:
        return None
    out = np.empty((len(observations), 4, 2))
    for k, o in enumerate(observations):
        side = max(float(o.detection.side_px), 4.0)
        bias = config.scale_bias_px2 * _blur_ratio(o, config) ** 2 / side**2
        radial = o.corners_px - o.corners_px.mean(axis=0)
        norms = np.linalg.norm(radial, axis=1, keepdims=True)
        out[k] = bias * radial / np.maximum(norms, 1e-9)
    return out.reshape(-1)


def whiteners(
    observations: list[Observation],
    map_T_camera: np.ndarray,
    reprojection: Reprojection,
    config: LocalizerConfig,
) -> np.ndarray:
    """Per tag, the 8x8 matrix ``L^-1`` with ``L L^T`` the covariance of its eight
    corner coordinates (u0, v0, ... u3, v3): isotropic corner noise plus the map
    tag's pose covariance projected through the camera at ``map_T_camera``.
    Whitened residuals ``L^-1 r`` have unit variance. All tags at once (a live map
    gives every tag a covariance, and a loop over them cost 1.6 ms a frame)."""
    sigmas = tag_sigmas(observations, config)
    covariance = np.eye(8)[None] * (sigmas**2)[:, None, None]
    mapped = [k for k, o in enumerate(observations) if o.tag_covariance is not None]
    if mapped:
        corners_map = np.stack([observations[k].corners_map for k in mapped])  # (m, 4, 3)
        p_c = (corners_map - map_T_camera[:3, 3]) @ map_T_camera[:3, :3]
        front = np.all(p_c[..., 2] > 0, axis=1)  # a tag partly behind the camera: none
        index = np.asarray(mapped)[front]
        if len(index):
            _, d_px = reprojection.project_jacobian(p_c[front].reshape(-1, 3))
            map_R_tag = np.stack([observations[k].map_R_tag for k in index])  # (m, 3, 3)
            centres = np.stack([observations[k].centre_map for k in index])
            corners_tag = (corners_map[front] - centres[:, None]) @ map_R_tag  # (m, 4, 3)
            # d px / d (tag rotation, translation): d_px R_cm R_mt [-[c]x, I] per corner
            B = d_px.reshape(-1, 4, 2, 3) @ map_T_camera[:3, :3].T @ map_R_tag[:, None]
            J = np.concatenate([-(B @ skew(corners_tag)), B], axis=-1).reshape(-1, 8, 6)
            tag_cov = np.stack([observations[k].tag_covariance for k in index])
            covariance[index] += J @ tag_cov @ np.swapaxes(J, 1, 2)
    return np.linalg.inv(np.linalg.cholesky(covariance))
