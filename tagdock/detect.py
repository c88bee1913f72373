"""AprilTag detection and per-tag pose.

Corners are reported in CONTRACT order (top-left, top-right, bottom-right,
bottom-left of the tag as printed upright, i.e. the reference images). OpenCV's
APRILTAG dictionaries are rotated 180 degrees from the reference images, so
OpenCV's corner 0 is the reference bottom-right corner: we roll by two.

Per tag, ``solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` gives ``camera_T_tag``
and its ambiguous twin, each with its reprojection error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from tagdock.camera import CameraModel
from tagdock.errors import DetectionError
from tagdock.geometry import rvec_tvec_to_transform
from tagdock.tagmap import DEFAULT_FAMILY, tag_object_points

DICTIONARIES = {
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
    "tag36h10": cv2.aruco.DICT_APRILTAG_36h10,
}


@dataclass(frozen=True)
class TagSpec:
    """What tags to look for: family, default size, per-id sizes, border bits
    (tags.json of a dataset)."""

    family: str = DEFAULT_FAMILY
    size: float = 0.15
    sizes: dict[int, float] = field(default_factory=dict)
    border_bits: int = 1

    def __post_init__(self) -> None:
        if self.family not in DICTIONARIES:
            raise DetectionError(f"unknown tag family {self.family!r}")
        if not (math.isfinite(self.size) and self.size > 0):
            raise DetectionError(f"tag size must be positive, got {self.size!r}")
        if self.border_bits not in (1, 2):
            raise DetectionError(f"border_bits must be 1 or 2, got {self.border_bits!r}")

    def size_of(self, tag_id: int) -> float:
        return self.sizes.get(tag_id, self.size)


@dataclass(frozen=True)
class DetectorConfig:
    """Gates and options. A tag failing a gate is dropped, and counted in
    :attr:`FrameDetections.rejected` with the gate's name."""

    max_range: float = 20.0
    max_off_axis_deg: float = 80.0
    min_side_px: float = 10.0
    max_reprojection_px: float = 2.0
    refine: str = "edge"  # "edge" (our full-resolution edge fit), "subpix", "none"
    decimate: float = 1.0  # quad detection on an image scaled by 1/decimate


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

    @property
    def range(self) -> float:
        return float(np.linalg.norm(self.camera_T_tag[:3, 3]))

    @property
    def off_axis_deg(self) -> float:
        """Angle between the tag's normal and the ray from the camera to it."""
        t = self.camera_T_tag[:3, 3]
        normal = self.camera_T_tag[:3, 2]
        cos = float(-normal @ t / max(np.linalg.norm(t), 1e-12))
        return math.degrees(math.acos(max(-1.0, min(1.0, cos))))

    @property
    def ambiguity(self) -> float:
        return self.reprojection_error / max(self.reprojection_error_alt, 1e-12)


@dataclass(frozen=True)
class FrameDetections:
    """All accepted tags of one frame and how many each gate rejected."""

    tags: list[TagDetection]
    rejected: dict[str, int] = field(default_factory=dict)


def tag_pose_ippe(
    corners: np.ndarray, size: float, camera: CameraModel
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Both IPPE_SQUARE solutions ``(camera_T_tag, alt, err, err_alt)`` for
    CONTRACT-order corners, best first; errors are RMS pixels."""
    obj = tag_object_points(size)
    img = np.asarray(corners, dtype=np.float64).reshape(4, 1, 2)
    if camera.model == "fisheye":
        img = cv2.fisheye.undistortPoints(img, camera.K, camera.dist, P=camera.K)
        dist = None
    else:
        dist = camera.dist
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        obj, img, camera.K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if n == 0:
        raise DetectionError("IPPE found no pose for a tag")
    poses = [rvec_tvec_to_transform(r, t) for r, t in zip(rvecs, tvecs, strict=True)]
    errors = [float(e) for e in np.asarray(errs).reshape(-1)]
    if n == 1:
        poses.append(poses[0])
        errors.append(errors[0])
    order = np.argsort(errors[:2])
    return poses[order[0]], poses[order[1]], errors[order[0]], errors[order[1]]


class Detector:
    """AprilTag detector for one camera and tag spec. Not thread-safe; cheap to build."""

    def __init__(
        self, camera: CameraModel, spec: TagSpec, config: DetectorConfig | None = None
    ) -> None:
        self.camera = camera
        self.spec = spec
        self.config = config or DetectorConfig()
        params = cv2.aruco.DetectorParameters()
        params.markerBorderBits = spec.border_bits
        if self.config.refine == "subpix":
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        else:
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[spec.family])
        self._aruco = cv2.aruco.ArucoDetector(dictionary, params)

    def detect(self, image: np.ndarray) -> FrameDetections:
        """Detect tags in a grey or BGR uint8 image. Never raises for a frame
        that merely has no tags; raises DetectionError for a non-image."""
        grey = to_grey(image)
        corners_cv, ids, _ = self._aruco.detectMarkers(grey)
        tags: list[TagDetection] = []
        rejected: dict[str, int] = {}
        if ids is None:
            return FrameDetections(tags, rejected)
        for quad, tag_id in zip(corners_cv, ids.reshape(-1), strict=True):
            corners = np.roll(quad.reshape(4, 2).astype(np.float64), -2, axis=0)
            detection = self._measure(int(tag_id), corners)
            gate = self._gate(detection)
            if gate:
                rejected[gate] = rejected.get(gate, 0) + 1
            else:
                tags.append(detection)
        tags.sort(key=lambda d: d.id)
        return FrameDetections(tags, rejected)

    def _measure(self, tag_id: int, corners: np.ndarray) -> TagDetection:
        size = self.spec.size_of(tag_id)
        best, alt, err, err_alt = tag_pose_ippe(corners, size, self.camera)
        side = float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)))
        return TagDetection(tag_id, corners, size, best, alt, err, err_alt, side)

    def _gate(self, d: TagDetection) -> str | None:
        c = self.config
        if d.side_px < c.min_side_px:
            return "min_side_px"
        if d.reprojection_error > c.max_reprojection_px:
            return "max_reprojection_px"
        if d.range > c.max_range:
            return "max_range"
        if d.off_axis_deg > c.max_off_axis_deg:
            return "max_off_axis_deg"
        return None


def to_grey(image: np.ndarray) -> np.ndarray:
    """uint8 grey view of a grey or BGR image."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise DetectionError("image must be a uint8 numpy array")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    raise DetectionError(f"image must be grey or BGR, got shape {image.shape}")
