"""Per-tag pose and quality: both IPPE_SQUARE solutions of a tag's corners, the
detection that carries them, and the gates a detection must pass.

``solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` gives ``camera_T_tag`` and its
ambiguous twin, each with its reprojection error (RMS pixels, through the
camera's distortion model). :class:`TagDetection` derives range, off-axis angle
and ambiguity from them; :func:`gate` names the first gate of
:class:`~tagdock.detect.config.DetectorConfig` a detection fails. Measures of a
tag's image quality (contrast, sharpness) belong on :class:`TagDetection` too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from tagdock.camera import CameraModel
from tagdock.detect.config import DetectorConfig
from tagdock.errors import DetectionError
from tagdock.geometry import rvec_tvec_to_transform
from tagdock.tagmap import tag_object_points


@dataclass(frozen=True)
class TagDetection:
    """One detected tag in one frame.

    ``camera_T_tag`` is the chosen IPPE solution (lower reprojection error),
    ``camera_T_tag_alt`` its ambiguous twin. ``ambiguity`` is the ratio of the
    two reprojection errors (chosen / alternative, 0..1): near 1 means the
    single-tag pose cannot tell the twins apart.
    """

    id: int
    corners: np.ndarray  # (4, 2) pixels, CONTRACT order
    size: float
    camera_T_tag: np.ndarray
    camera_T_tag_alt: np.ndarray
    reprojection_error: float  # RMS px of the chosen solution
    reprojection_error_alt: float
    side_px: float  # mean side length in pixels
    # image quality (None when unknown, e.g. a detection from an older recording;
    # see tagdock.detect.quality)
    contrast: float | None = None  # white margin minus black border, grey levels
    bits_corrected: int | None = None  # bits that differed from the tag's code
    edge_blur_px: float | None = None  # edge width: Gaussian sigma, pixels
    # corner noise, one sigma per image axis, pixels: the largest of the four (what an
    # isotropic per-tag model such as tagdock.localize.noise reads), and each corner's
    # (CONTRACT order)
    corner_sigma_px: float | None = None
    corner_sigmas_px: tuple[float, float, float, float] | None = None

    @property
    def range(self) -> float:
        x, y, z = self.camera_T_tag[:3, 3].tolist()
        return math.sqrt(x * x + y * y + z * z)

    @property
    def off_axis_deg(self) -> float:
        """Angle between the tag's normal and the ray from the camera to it."""
        (_, _, nx, x), (_, _, ny, y), (_, _, nz, z) = self.camera_T_tag[:3].tolist()
        cos = -(nx * x + ny * y + nz * z) / max(math.sqrt(x * x + y * y + z * z), 1e-12)
        return math.degrees(math.acos(max(-1.0, min(1.0, cos))))

    @property
    def ambiguity(self) -> float:
        return self.reprojection_error / max(self.reprojection_error_alt, 1e-12)


def tag_pose_ippe(
    corners: np.ndarray, size: float, camera: CameraModel
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Both IPPE_SQUARE solutions ``(camera_T_tag, alt, err, err_alt)`` for
    CONTRACT-order corners, best first; errors are RMS pixels."""
    return ippe_square(corners, tag_object_points(size), camera.K, camera.dist, camera.model)


def ippe_square(
    corners: np.ndarray, obj: np.ndarray, K: np.ndarray, dist: np.ndarray, model: str
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """:func:`tag_pose_ippe` for the tag's object points ``obj`` (4, 3) and the
    camera's matrices (callers that measure many tags keep these)."""
    img = np.asarray(corners, dtype=np.float64).reshape(4, 1, 2)
    if model == "fisheye":
        img = cv2.fisheye.undistortPoints(img, K, dist, P=K)
        dist = None
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if n == 0:
        raise DetectionError("IPPE found no pose for a tag")
    errors = np.asarray(errs, dtype=np.float64).reshape(-1).tolist()
    a, b = (0, 1) if n > 1 and errors[0] <= errors[1] else ((1, 0) if n > 1 else (0, 0))
    return (
        rvec_tvec_to_transform(rvecs[a], tvecs[a]),
        rvec_tvec_to_transform(rvecs[b], tvecs[b]),
        errors[a],
        errors[b],
    )


def mean_side_px(corners: np.ndarray) -> float:
    """A tag's mean side length in pixels from its four corners (4, 2)."""
    corners = np.asarray(corners, dtype=float)
    return float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)))


def measure_tag(
    tag_id: int,
    corners: np.ndarray,
    size: float,
    obj: np.ndarray,
    side_px: float,
    K: np.ndarray,
    dist: np.ndarray,
    model: str,
) -> TagDetection | None:
    """The detection of a tag with refined corners (object points ``obj``,
    camera matrices as for :func:`ippe_square`), or None when IPPE finds no
    finite pose for them."""
    try:
        best, alt, err, err_alt = ippe_square(corners, obj, K, dist, model)
    except (DetectionError, cv2.error):
        return None
    if not (math.isfinite(err) and math.isfinite(best.sum())):
        return None
    return TagDetection(tag_id, corners, size, best, alt, err, err_alt, side_px)


def gate(detection: TagDetection, config: DetectorConfig) -> str | None:
    """The name of the first gate the detection fails (the config field's
    name, as counted in ``FrameDetections.rejected``), or None."""
    if detection.side_px < config.min_side_px:
        return "min_side_px"
    if detection.contrast is not None and detection.contrast < config.min_contrast:
        return "min_contrast"
    if detection.reprojection_error > config.max_reprojection_px:
        return "max_reprojection_px"
    if detection.range > config.max_range:
        return "max_range"
    if detection.off_axis_deg > config.max_off_axis_deg:
        return "max_off_axis_deg"
    return None
