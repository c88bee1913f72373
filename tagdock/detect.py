"""AprilTag detection and per-tag pose.

Corners are reported in CONTRACT order (top-left, top-right, bottom-right,
bottom-left of the tag as printed upright, i.e. the reference images), in
OpenCV pixel coordinates (the centre of the top-left pixel is (0, 0)).
OpenCV's APRILTAG dictionaries are rotated 180 degrees from the reference
images, so OpenCV's corner 0 is the reference bottom-right corner: we roll by
two (pinned by tests on the AprilTag 3 library's corners in real photos).

Pipeline (:class:`Detector`): ``cv2.aruco`` finds quads and ids on a
pyramid of decimated images (one small threshold window per level), without
corner refinement; quads it could not read there are decoded again at full
resolution (:func:`decode_quads`); every quad's corners
are then refined at full resolution by fitting its four outer edges
(:func:`refine_edges`): median errors of a few hundredths of a pixel on exact
synthetic tags, about 0.08 px on the simulated tank, where cv2.aruco's own
refinements are off by 0.3-0.8 px and biased inward on blurred tags.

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
        for tag_id, size in self.sizes.items():
            if not (isinstance(size, int | float) and math.isfinite(size) and size > 0):
                raise DetectionError(f"size of tag {tag_id} must be positive, got {size!r}")

    def size_of(self, tag_id: int) -> float:
        return self.sizes.get(tag_id, self.size)


REFINE_MODES = ("edge", "subpix", "none")
# cv2.aruco's quads run along the centres of the outermost dark pixels: about
# 0.45 pixel (of the image they were found in) inside the true edge (measured
# on exact synthetic tags); the edge fit starts from quads moved out by this.
QUAD_SHRINK_PX = 0.45
# weight of the Laplacian added to the cell values before reading bits
DECODE_SHARPENING = 0.25
# the edge fit stops early once no corner moves more than this (pixels)
CONVERGED_PX = 0.01
# the quad pyramid stops above this width (pixels); on coarse levels quads
# smaller than this side (pixels of that level) are left to the finer level
COARSE_MIN_WIDTH = 120
COARSE_MIN_SIDE_PX = 12.0
# at most this many undecoded quads per frame are re-read at full resolution
MAX_UNREAD_QUADS = 200


@dataclass(frozen=True)
class DetectorConfig:
    """Gates and options. A tag failing a gate is dropped, and counted in
    :attr:`FrameDetections.rejected` with the gate's name.

    ``refine`` picks the corner refinement: ``"edge"`` (the full-resolution
    edge fit of :func:`refine_edges`, the default), ``"subpix"``
    (``cv2.cornerSubPix``, as cv2.aruco's CORNER_REFINE_SUBPIX) or ``"none"``
    (the quad corners as found, moved out by :data:`QUAD_SHRINK_PX`).
    ``decimate`` shrinks the image by that factor for the quad search only
    (decoding and refinement use the full image); 0, the default, picks
    ``max(1, min(2, width / 640, height / 360))``: 2 at 1280 x 720 and above
    (tags down to about 18 px are found), none at 640 x 480. More decimation
    is faster but loses small tags (3 at 1920 x 1080 finds tags from about
    30 px, where cv2.aruco's defaults find 15 px).
    ``threshold_windows`` are the smallest and largest adaptive-threshold
    windows (odd, pixels of the decimated image; cv2.aruco thresholds and
    searches once per window, each one more costing about as much again);
    None, the default, picks them by :meth:`windows`. Below a decimation of 2
    the quad search image is also smoothed with a Gaussian of sigma
    ``presmooth * (2 - decimate)``: a 2x decimation averages pixel noise
    away, and without it noise breaks the thin black borders of small, hazy
    tags. ``threshold_constant`` is cv2.aruco's adaptiveThreshConstant (grey
    levels below the local mean that count as dark; higher is faster but
    loses faint tags in haze); None picks it by :meth:`constant`. With these
    defaults recall is at or above cv2.aruco's three default windows on the
    simulated tanks and the real photos.
    ``decode_rejected`` decodes the quads cv2.aruco could not read in the
    small image again at full resolution (keeps small tags when decimating).
    ``pyramid`` also searches 2x, 4x, ... coarser images for large tags.
    """

    max_range: float = 20.0
    max_off_axis_deg: float = 80.0
    min_side_px: float = 10.0
    max_reprojection_px: float = 2.0
    refine: str = "edge"
    decimate: float = 0.0
    threshold_windows: tuple[int, int] | None = None
    threshold_constant: float | None = None
    presmooth: float = 0.8
    decode_rejected: bool = True
    pyramid: bool = True
    edge_profiles: int = 16
    edge_iterations: int = 2

    def __post_init__(self) -> None:
        if self.refine not in REFINE_MODES:
            raise DetectionError(f"refine must be one of {REFINE_MODES}, got {self.refine!r}")
        if not (self.decimate == 0.0 or 1.0 <= self.decimate <= 8.0):
            raise DetectionError(f"decimate must be 0 (auto) or in [1, 8], got {self.decimate!r}")
        windows = self.threshold_windows
        if windows is not None and not (
            isinstance(windows, tuple)
            and len(windows) == 2
            and all(isinstance(w, int) and w >= 3 and w % 2 == 1 for w in windows)
            and windows[0] <= windows[1]
        ):
            raise DetectionError(
                f"threshold_windows must be two odd integers >= 3, smallest first, got {windows!r}"
            )
        constant = self.threshold_constant
        if constant is not None and not (isinstance(constant, int | float) and 0 < constant < 100):
            raise DetectionError(f"threshold_constant must be in (0, 100), got {constant!r}")
        if not (isinstance(self.presmooth, int | float) and 0 <= self.presmooth <= 5):
            raise DetectionError(f"presmooth must be in [0, 5], got {self.presmooth!r}")
        if self.edge_profiles < 4 or self.edge_iterations < 1:
            raise DetectionError("edge_profiles must be >= 4 and edge_iterations >= 1")
        for name in ("max_range", "max_off_axis_deg", "min_side_px", "max_reprojection_px"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value >= 0 and not math.isnan(value)):
                raise DetectionError(f"{name} must be a non-negative number, got {value!r}")

    def windows(self, decimate: float) -> tuple[int, int]:
        """The adaptive-threshold windows used at a decimation: by default 5
        pixels of a 2x-decimated image, plus, below that decimation, the same
        width in the less decimated image (5 still finds the smallest tags)."""
        if self.threshold_windows is not None:
            return self.threshold_windows
        if decimate >= 2.0:
            return (5, 5)
        return (5, max(5, 2 * round(5.0 / decimate) - 1))

    def constant(self, decimate: float) -> float:
        """cv2.aruco's adaptiveThreshConstant used at a decimation: by default 7
        (cv2.aruco's), 11 from 2x on, where area averaging has halved the noise:
        far fewer noise contours (cv2.aruco's time grows with their number:
        11 instead of 9 saves about 0.8 ms of 7 at 1280 x 720), same or better
        recall on the three simulated scenes at 1280 x 720 and 1920 x 1080."""
        if self.threshold_constant is not None:
            return float(self.threshold_constant)
        return 11.0 if decimate >= 2.0 else 7.0

    def decimation(self, width: int, height: int) -> float:
        """The decimation used for a ``width`` x ``height`` image."""
        if self.decimate:
            return float(self.decimate)
        return max(1.0, min(2.0, width / 640.0, height / 360.0))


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
    return _ippe(corners, tag_object_points(size), camera.K, camera.dist, camera.model)


def _ippe(
    corners: np.ndarray, obj: np.ndarray, K: np.ndarray, dist: np.ndarray, model: str
) -> tuple[np.ndarray, np.ndarray, float, float]:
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
        _transform(rvecs[a], tvecs[a]),
        _transform(rvecs[b], tvecs[b]),
        errors[a],
        errors[b],
    )


def _transform(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """``camera_T_object`` from OpenCV's (rvec, tvec) (cv2.Rodrigues: fast for one pose)."""
    out = np.zeros((4, 4))
    out[:3, :3] = cv2.Rodrigues(rvec)[0]
    out[:3, 3] = tvec.reshape(3)
    out[3, 3] = 1.0
    return out


class Detector:
    """AprilTag detector for one camera and tag spec. Not thread-safe; cheap to
    build (a distorted camera's undistortion table, ~20 ms, is made on the
    first frame).

    Pipeline: quads and ids from ``cv2.aruco`` on a pyramid that starts at
    the image decimated by ``config.decimate`` (no corner refinement there),
    the quads cv2.aruco could not decode re-read at full resolution, then the
    corners refined at full resolution (:func:`refine_edges` by default),
    then per-tag IPPE poses and the gates.
    """

    def __init__(
        self, camera: CameraModel, spec: TagSpec, config: DetectorConfig | None = None
    ) -> None:
        self.camera = camera
        self.spec = spec
        self.config = config or DetectorConfig()
        self._dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[spec.family])
        self._aruco: dict[tuple, cv2.aruco.ArucoDetector] = {}
        self._lens: LensTable | None = None
        self._K, self._dist = camera.K, camera.dist
        self._objects: dict[float, np.ndarray] = {}

    def _aruco_for(
        self, shape: tuple[int, int], decimate: float, level: int
    ) -> cv2.aruco.ArucoDetector:
        """The cv2.aruco detector for one pyramid level's image shape (cached)."""
        key = (shape, level)
        detector = self._aruco.get(key)
        if detector is None:
            c = self.config
            params = cv2.aruco.DetectorParameters()
            params.markerBorderBits = self.spec.border_bits
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
            low, high = c.windows(decimate) if level == 0 else (5, 5)
            params.adaptiveThreshWinSizeMin = low
            params.adaptiveThreshWinSizeMax = high
            params.adaptiveThreshWinSizeStep = max(high - low, 1)
            params.adaptiveThreshConstant = c.constant(decimate)
            if level == 0:
                # smallest quad searched: a little under min_side_px (at most 10 px) at
                # full resolution, so that larger min_side_px values reach the gate
                min_perimeter = 4.0 * 0.8 * min(max(c.min_side_px, 4.0), 10.0) / decimate
            else:
                min_perimeter = 4.0 * COARSE_MIN_SIDE_PX  # smaller ones: the finer level
            params.minMarkerPerimeterRate = min(0.5, min_perimeter / max(shape))
            detector = self._aruco[key] = cv2.aruco.ArucoDetector(self._dictionary, params)
        return detector

    def detect(self, image: np.ndarray) -> FrameDetections:
        """Detect tags in a grey or BGR uint8 image. Never raises for a frame
        that merely has no tags or garbage content; raises DetectionError for a
        non-image."""
        grey = to_grey(image)
        rejected: dict[str, int] = {}
        ids, quads, scales = self._find_quads(grey)
        if len(ids) == 0:
            return FrameDetections([], rejected)
        c = self.config
        quads = offset_quads(quads, QUAD_SHRINK_PX * scales)
        unread = np.flatnonzero(ids < 0)
        second: np.ndarray = unread[:0]
        if len(unread):
            # quads cv2.aruco found but could not read in the decimated image:
            # read them at full resolution; those that look like a tag but do
            # not decode get a second try on refined corners
            found, rotation, plausible = decode_quads(
                grey, quads[unread], self._dictionary, self.spec.border_bits
            )
            ids[unread] = found
            for i, r in zip(unread[found >= 0], rotation[found >= 0], strict=True):
                quads[i] = np.roll(quads[i], r - 2, axis=0)
            second = unread[(found < 0) & plausible]
            keep = (ids >= 0) | np.isin(np.arange(len(ids)), second)
            ids, quads, scales = ids[keep], quads[keep], scales[keep]
            second = np.flatnonzero(ids < 0)
        if c.refine == "edge":
            quads, ok = refine_edges(
                grey,
                quads,
                self._modules,
                self.spec.border_bits,
                self._lens_table(),
                profiles=c.edge_profiles,
                iterations=c.edge_iterations,
                initial_error_px=0.5 * scales + 0.5,
            )
        elif c.refine == "subpix":
            quads, ok = _refine_subpix(grey, quads)
        else:
            ok = np.all(np.isfinite(quads), axis=(1, 2))
        if len(second):
            probe = quads[second]
            if c.refine != "edge":
                probe = refine_edges(
                    grey,
                    probe,
                    self._modules,
                    self.spec.border_bits,
                    self._lens_table(),
                    iterations=2,
                    initial_error_px=0.5 * scales[second] + 0.5,
                )[0]
            found, rotation, _ = decode_quads(grey, probe, self._dictionary, self.spec.border_bits)
            ids[second] = found
            for i, r in zip(second, rotation, strict=True):
                quads[i] = np.roll(quads[i], r - 2, axis=0)
        tags: list[TagDetection] = []
        d = quads - quads[:, _PREV]
        sides = np.hypot(d[..., 0], d[..., 1]).mean(axis=1).tolist()
        for tag_id, corners, good, side in zip(
            ids.tolist(), quads, ok.tolist(), sides, strict=True
        ):
            if tag_id < 0:
                continue
            if not good:
                rejected["edge_fit"] = rejected.get("edge_fit", 0) + 1
                continue
            detection = self._measure(tag_id, corners, side)
            gate = "pose" if detection is None else self._gate(detection)
            if gate:
                rejected[gate] = rejected.get(gate, 0) + 1
            else:
                tags.append(detection)
        tags.sort(key=lambda d: d.id)
        return FrameDetections(tags, rejected)

    def _lens_table(self) -> LensTable | None:
        """The undistortion table of a distorted camera (built on first use, ~20 ms)."""
        cam = self.camera
        if self._lens is None and (cam.is_distorted or cam.model == "fisheye"):
            self._lens = LensTable(cam)
        return self._lens

    @property
    def _modules(self) -> int:
        return int(self._dictionary.markerSize) + 2 * self.spec.border_bits

    def _find_quads(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ids (K,), full-resolution quads (K, 4, 2) and the decimation each was
        found at (K,): decoded ones in CONTRACT order, then (id -1) the quads
        cv2.aruco could not read, in image-clockwise order.

        The search runs on a pyramid: the image decimated by
        ``config.decimate``, then halved while at least
        :data:`COARSE_MIN_WIDTH` pixels wide. A small threshold window finds
        small tags on the fine level and large ones on a coarse level, where
        a large window would cost much more on the fine one."""
        c = self.config
        height, width = grey.shape
        decimate = c.decimation(width, height)
        if decimate > 1.0:
            size = (max(1, round(width / decimate)), max(1, round(height / decimate)))
            small = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
        else:
            small = grey
        if c.presmooth > 0 and decimate < 2.0:
            small = cv2.GaussianBlur(small, (0, 0), c.presmooth * (2.0 - decimate))
        found: list[tuple[np.ndarray, np.ndarray, float]] = []  # (ids, quads, decimation)
        unread: list[tuple[np.ndarray, float]] = []
        level = 0
        while True:
            scale = np.array([width / small.shape[1], height / small.shape[0]])
            detector = self._aruco_for(small.shape, decimate, level)
            corners_cv, ids_cv, rejected_cv = detector.detectMarkers(small)
            if ids_cv is not None and len(corners_cv):
                q = np.array([x.reshape(4, 2) for x in corners_cv], dtype=np.float64)
                q = q[:, [2, 3, 0, 1]]  # OpenCV's APRILTAG corner 0 is the reference BR
                found.append((ids_cv.reshape(-1).astype(int), (q + 0.5) * scale - 0.5, scale[0]))
            if c.decode_rejected and len(rejected_cv):
                q = np.array([x.reshape(4, 2) for x in rejected_cv], dtype=np.float64)
                unread.append((_clockwise((q + 0.5) * scale - 0.5), scale[0]))
            if not c.pyramid or min(small.shape[1] / COARSE_MIN_WIDTH, small.shape[0] / 16) < 2:
                break
            small = cv2.resize(
                small, (small.shape[1] // 2, small.shape[0] // 2), interpolation=cv2.INTER_AREA
            )
            level += 1
        ids, quads, scales = _merge_levels(found)
        if unread:
            more = np.concatenate([q for q, _ in unread])
            more_scale = np.concatenate([np.full(len(q), f) for q, f in unread])
            side = np.linalg.norm(more - more[:, _PREV], axis=2).min(axis=1)
            keep = side >= 0.8 * c.min_side_px
            if len(quads):
                dist = np.linalg.norm(more.mean(axis=1)[:, None] - quads.mean(axis=1)[None], axis=2)
                keep &= dist.min(axis=1) > 0.25 * side
            more, more_scale = _dedupe(more[keep], more_scale[keep])
            more, more_scale = more[:MAX_UNREAD_QUADS], more_scale[:MAX_UNREAD_QUADS]
            ids = np.concatenate([ids, np.full(len(more), -1)])
            quads = np.concatenate([quads, more])
            scales = np.concatenate([scales, more_scale])
        return ids, quads, scales

    def _measure(self, tag_id: int, corners: np.ndarray, side: float) -> TagDetection | None:
        size = self.spec.size_of(tag_id)
        obj = self._objects.get(size)
        if obj is None:
            obj = self._objects[size] = tag_object_points(size)
        try:
            best, alt, err, err_alt = _ippe(corners, obj, self._K, self._dist, self.camera.model)
        except (DetectionError, cv2.error):
            return None
        if not (math.isfinite(err) and math.isfinite(best.sum())):
            return None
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


def _clockwise(quads: np.ndarray) -> np.ndarray:
    """Quads (K, 4, 2) with corners in image-clockwise order (a tag seen from the front)."""
    x, y = quads[..., 0], quads[..., 1]
    area = np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    out = quads.copy()
    out[area < 0] = out[area < 0][:, ::-1]
    return out


def _merge_levels(
    found: list[tuple[np.ndarray, np.ndarray, float]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decoded quads of all pyramid levels, finest first; a tag found on
    several levels (same id, centres within a quarter side) is kept once, from
    the finest level."""
    if not found:
        return np.zeros(0, dtype=int), np.zeros((0, 4, 2)), np.zeros(0)
    ids = np.concatenate([i for i, _, _ in found])
    quads = np.concatenate([q for _, q, _ in found])
    scales = np.concatenate([np.full(len(i), f) for i, _, f in found])
    if len(found) == 1:
        return ids, quads, scales
    keep = _first_of_duplicates(quads, ids)
    return ids[keep], quads[keep], scales[keep]


def _dedupe(quads: np.ndarray, scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undecoded quads with near-duplicates (other levels, other windows) dropped."""
    if len(quads) < 2:
        return quads, scales
    keep = _first_of_duplicates(quads, np.zeros(len(quads), dtype=int))
    return quads[keep], scales[keep]


def _first_of_duplicates(quads: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Mask keeping the first of quads with the same id whose centres lie within a
    quarter of the shorter side."""
    centres = quads.mean(axis=1)
    side = np.linalg.norm(quads - quads[:, _PREV], axis=2).min(axis=1)
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    close = (dist < 0.25 * np.minimum(side[:, None], side[None])) & (ids[:, None] == ids[None])
    earlier = np.tril(close, k=-1).any(axis=1)  # a duplicate of an earlier quad
    return ~earlier


def _refine_subpix(grey: np.ndarray, quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cv2.cornerSubPix on every corner (cv2.aruco's CORNER_REFINE_SUBPIX settings)."""
    if len(quads) == 0:
        return quads, np.zeros(0, dtype=bool)
    pts = quads.reshape(-1, 1, 2).astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_MAX_ITER | cv2.TERM_CRITERIA_EPS, 30, 0.1)
    inside = (
        (pts[:, 0, 0] >= 4)
        & (pts[:, 0, 1] >= 4)
        & (pts[:, 0, 0] < grey.shape[1] - 4)
        & (pts[:, 0, 1] < grey.shape[0] - 4)
    )
    if np.any(inside):
        sub = pts[inside].copy()
        cv2.cornerSubPix(grey, sub, (3, 3), (-1, -1), criteria)
        pts[inside] = sub
    out = pts.reshape(-1, 4, 2).astype(np.float64)
    return out, np.all(np.isfinite(out), axis=(1, 2))


def decode_quads(
    grey: np.ndarray, quads: np.ndarray, dictionary: cv2.aruco.Dictionary, border_bits: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read the bits inside image-clockwise quads (K, 4, 2) at full resolution.

    Returns ``ids`` (K,) (-1 where nothing decodes), ``rotations`` (K,)
    (``np.roll(quad, rotation, axis=0)`` is the quad in cv2.aruco's corner
    order) and ``plausible`` (K,): a dark border inside a lighter ring, i.e.
    worth another try on better corners.
    Each cell is the mean of 3x3 samples in its middle; the threshold is midway
    between the border cells (black) and a ring of samples just outside the tag
    (its white margin).
    """
    k = len(quads)
    ids = np.full(k, -1, dtype=int)
    rotations = np.zeros(k, dtype=int)
    plausible = np.zeros(k, dtype=bool)
    if k == 0:
        return ids, rotations, plausible
    bits = int(dictionary.markerSize)
    cells = bits + 2 * border_bits
    grid = np.arange(-1, cells + 1) + 0.5  # cell centres incl. the outer ring, cell units
    sub = np.array([-0.25, 0.0, 0.25])
    u = np.broadcast_to(
        grid[None, :, None, None] + sub[None, None, None, :], (cells + 2,) * 2 + (3, 3)
    )
    v = np.broadcast_to(
        grid[:, None, None, None] + sub[None, None, :, None], (cells + 2,) * 2 + (3, 3)
    )
    uv1 = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # (3, P)
    src = np.array([[0, 0], [cells, 0], [cells, cells], [0, cells]], dtype=np.float64)
    homographies = np.stack([_homography(src, q) for q in quads])  # (K, 3, 3)
    xyw = homographies @ uv1  # (K, 3, P)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (xyw[:, 0] / xyw[:, 2]).astype(np.float32)
        y = (xyw[:, 1] / xyw[:, 2]).astype(np.float32)
    bad = ~(np.isfinite(x) & np.isfinite(y))
    x[bad] = -1e4
    y[bad] = -1e4
    samples = cv2.remap(grey, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    values = samples.reshape(k, cells + 2, cells + 2, 9).astype(np.float32).mean(axis=3)
    ring = np.ones((cells + 2, cells + 2), dtype=bool)
    ring[1:-1, 1:-1] = False
    border = np.zeros((cells + 2, cells + 2), dtype=bool)
    border[1:-1, 1:-1] = True
    border[1 + border_bits : -1 - border_bits, 1 + border_bits : -1 - border_bits] = False
    white = np.median(values[:, ring], axis=1)
    black = np.median(values[:, border], axis=1)
    threshold = 0.5 * (white + black)
    contrast_ok = white - black > 8.0
    inner = slice(1 + border_bits, 1 + border_bits + bits)
    # blur pulls a lone cell toward its neighbours: sharpen the cell values
    # (AprilTag 3's decode_sharpening) before thresholding
    edge = np.clip(np.arange(-1, cells + 3), 0, cells + 1)  # edge padding (np.pad is slow)
    padded = values[:, edge][:, :, edge]
    laplacian = 4.0 * values - (
        padded[:, :-2, 1:-1] + padded[:, 2:, 1:-1] + padded[:, 1:-1, :-2] + padded[:, 1:-1, 2:]
    )
    sharp = values + DECODE_SHARPENING * laplacian
    for i in np.flatnonzero(contrast_ok):
        cell_bits = values[i] > threshold[i]
        cell_bits[inner, inner] = sharp[i, inner, inner] > threshold[i]
        bright_border = float(cell_bits[border].mean())
        plausible[i] = bright_border <= 0.35
        if bright_border > 0.2:
            continue
        only_bits = cell_bits[inner, inner].astype(np.uint8)
        found, idx, rotation = dictionary.identify(only_bits, 0.6)
        if found:
            ids[i] = int(idx)
            rotations[i] = int(rotation)
    return ids, rotations, plausible


def _homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3x3 homography mapping 4 points ``src`` to ``dst`` (identity-safe)."""
    try:
        return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    except cv2.error:
        return np.full((3, 3), np.nan)


_NEXT = np.array([1, 2, 3, 0])
_PREV = np.array([3, 0, 1, 2])
_OPPOSITE = np.array([[2, 3], [3, 0], [0, 1], [1, 2]])  # the far corners of side j


class LensTable:
    """Fast undistortion for the edge fit: ideal normalized coordinates
    tabulated every ``step`` pixels over the image and interpolated
    bilinearly; lens models are smooth, so the error is about a thousandth of
    a pixel. ``distort`` is the exact model (numpy for
    the pinhole radial-tangential model, OpenCV for fisheye)."""

    def __init__(self, camera: CameraModel, step: int = 4) -> None:
        self.camera = camera
        self.step = step
        nx = math.ceil((camera.width - 1) / step) + 2
        ny = math.ceil((camera.height - 1) / step) + 2
        gx, gy = np.meshgrid(np.arange(nx) * step, np.arange(ny) * step)
        grid = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float64)
        self._table = camera.undistort_pixels(grid).reshape(ny, nx, 2)
        self._flat = (self._table[..., 0].ravel(), self._table[..., 1].ravel())
        d = np.zeros(8)
        d[: len(camera.distortion)] = camera.distortion
        self._coefficients = d

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Normalized coordinates (N, 2) of pixels (N, 2) (bilinear in float64:
        cv2.remap would quantize the position to 1/32 of a table cell)."""
        p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2) * (1.0 / self.step)
        ny, nx = self._table.shape[:2]
        x = np.clip(p[:, 0], 0.0, nx - 1.000001)
        y = np.clip(p[:, 1], 0.0, ny - 1.000001)
        ix, iy = x.astype(np.intp), y.astype(np.intp)
        fx, fy = x - ix, y - iy
        i = iy * nx + ix  # flat index of the cell's top-left node
        out = np.empty((len(i), 2))
        for axis, t in enumerate(self._flat):  # 1-D gathers: much faster than 2-D ones
            t00, t01 = t[i], t[i + 1]
            top = t00 + (t01 - t00) * fx
            t10, t11 = t[i + nx], t[i + nx + 1]
            bottom = t10 + (t11 - t10) * fx
            out[:, axis] = top + (bottom - top) * fy
        return out

    def distort(self, normalized: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of normalized coordinates (..., 2)."""
        cam = self.camera
        if cam.model != "pinhole":
            shape = normalized.shape
            return cam.distort_normalized(normalized.reshape(-1, 2)).reshape(shape)
        k1, k2, p1, p2, k3, k4, k5, k6 = self._coefficients
        x, y = normalized[..., 0], normalized[..., 1]
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if k4 or k5 or k6:
            radial /= 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        out = np.empty(normalized.shape)
        out[..., 0] = cam.fx * (x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)) + cam.cx
        out[..., 1] = cam.fy * (y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy) + cam.cy
        return out


def refine_edges(
    grey: np.ndarray,
    quads: np.ndarray,
    modules: int = 8,
    border_bits: int = 1,
    camera: CameraModel | LensTable | None = None,
    *,
    profiles: int = 16,
    samples: int = 12,
    iterations: int = 3,
    initial_error_px: float | np.ndarray = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel corners from a fit of the four outer edges of each tag.

    ``quads`` (K, 4, 2) are approximate corners in image-clockwise order;
    ``modules`` is the tag's width in modules (8 for tag36h11 with a one-module
    border) and ``border_bits`` the black border's width in modules. For each
    side, ``profiles`` short intensity profiles across the edge (``samples``
    bilinear samples each, one ``cv2.remap`` for all tags) locate the
    black-to-white transition where the profile crosses halfway between its
    end levels. For a straight edge, any symmetric blur and a window centred
    on the edge this is exact, so the windows are re-centred on the fit,
    up to ``iterations`` times; the levels are local, which keeps it unbiased in
    haze. Each side is a weighted total-least-squares line (in undistorted
    normalized coordinates when ``camera`` has distortion, since only there
    are edges straight; pass a :class:`LensTable` to reuse its table);
    corners are the intersections of adjacent lines.

    Returns the refined quads (K, 4, 2) and ``ok`` (K,): False where a side had
    too few usable profiles (occlusion, image border, no contrast) or the fit
    moved a corner implausibly far; those rows keep their input corners.
    """
    quads = np.asarray(quads, dtype=np.float64).reshape(-1, 4, 2)
    k = len(quads)
    if k == 0:
        return quads.copy(), np.zeros(0, dtype=bool)
    lens = camera
    if isinstance(camera, CameraModel):
        distorted = camera.is_distorted or camera.model == "fisheye"
        lens = LensTable(camera) if distorted else None
    height, width = grey.shape
    scale = 0.5 * (lens.camera.fx + lens.camera.fy) if lens is not None else 1.0
    ok = np.all(np.isfinite(quads), axis=(1, 2))
    corners = np.where(ok[:, None, None], quads, 0.0)
    initial = np.broadcast_to(np.asarray(initial_error_px, dtype=np.float64), (k,))
    initial_side = np.repeat(initial, 4)
    # each side's profile centres run along the current line: in pixels, or in
    # (scaled) normalized coordinates with distortion
    line_corners = (
        corners if lens is None else lens.undistort(corners.reshape(-1, 2)).reshape(k, 4, 2) * scale
    )
    along = (np.arange(profiles) + 0.5) / profiles
    steps = ((np.arange(samples) + 0.5) / samples * 2.0 - 1.0).astype(np.float32)
    spacing = float(steps[1] - steps[0])
    end = max(1, samples // 4)
    n_sides = 4 * k
    rows = np.arange(n_sides * profiles)
    min_points = max(3, profiles // 4)
    for iteration in range(iterations):
        side = (corners[:, _NEXT] - corners).reshape(n_sides, 2)
        length = np.maximum(np.hypot(side[:, 0], side[:, 1]), 1e-9)  # (S,)
        normal = side[:, ::-1] * (np.array([1.0, -1.0]) / length[:, None])  # outward
        # the black band's width across this side: the tag's extent across it
        # (foreshortened tags have thin bands along their long sides)
        across = np.abs(
            ((corners[:, _OPPOSITE] - corners[:, :, None]) * normal.reshape(k, 4, 1, 2)).sum(axis=3)
        ).mean(axis=2)
        module = across.reshape(n_sides) / modules
        half = np.minimum(np.maximum(0.6 * module, 1.0), 8.0)
        if iteration == 0:
            half = np.minimum(np.maximum(half, initial_side + 0.5), np.maximum(module, 1.0))
        margin = np.minimum(np.maximum(half + 1.5, 0.08 * length), 0.35 * length) / length
        t = margin[:, None] + (1.0 - 2.0 * margin[:, None]) * along  # (S, P)
        start = line_corners.reshape(n_sides, 2)
        stop = line_corners[:, _NEXT].reshape(n_sides, 2)
        centres = start[:, None] + (stop - start)[:, None] * t[..., None]  # (S, P, 2)
        if lens is not None:
            centres = lens.distort(centres / scale)
        step = normal * half[:, None]  # (S, 2)
        mx = (centres[..., 0:1] + step[:, None, 0:1] * steps).astype(np.float32)
        my = (centres[..., 1:2] + step[:, None, 1:2] * steps).astype(np.float32)
        reach = np.abs(step).max(axis=1)[:, None] + 0.01
        inside = (
            (centres[..., 0] >= reach)
            & (centres[..., 1] >= reach)
            & (centres[..., 0] <= width - 1 - reach)
            & (centres[..., 1] <= height - 1 - reach)
        ).ravel()
        prof = cv2.remap(
            grey,
            mx.reshape(-1, samples),
            my.reshape(-1, samples),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        ).astype(np.float32)
        dark = prof[:, :end].sum(axis=1) * (1.0 / end)
        contrast = prof[:, -end:].sum(axis=1) * (1.0 / end) - dark
        level = dark + 0.5 * contrast
        idx = np.minimum(np.maximum((prof < level[:, None]).sum(axis=1), 1), samples - 1)
        lo = prof[rows, idx - 1]
        hi = prof[rows, idx]
        frac = np.minimum(np.maximum((level - lo) / np.where(hi > lo, hi - lo, 1.0), 0.0), 1.0)
        offset = (steps[idx - 1] + frac * spacing).reshape(n_sides, profiles) * half[:, None]
        contrast = contrast.reshape(n_sides, profiles)
        floor = (0.3 / (4 * profiles)) * np.maximum(contrast, 0.0).reshape(k, -1).sum(axis=1)
        usable = (
            inside.reshape(n_sides, profiles)
            & (contrast > np.maximum(3.0, np.repeat(floor, 4))[:, None])
            & (np.abs(offset) < 0.85 * half[:, None])
        )
        edge = centres + normal[:, None] * offset[..., None]  # (S, P, 2) pixels
        if lens is not None:
            edge = lens.undistort(edge.reshape(-1, 2)).reshape(edge.shape) * scale
        lines = _fit_lines(edge, np.where(usable, contrast, 0.0), robust=iteration >= 1)
        lines = lines.reshape(k, 4, 3)
        enough = (usable.sum(axis=1).reshape(k, 4) >= min_points).all(axis=1)
        new_line = _intersect(lines)  # (K, 4, 2)
        finite = np.isfinite(new_line).all(axis=(1, 2))
        new_line = np.where(finite[:, None, None], new_line, line_corners)
        new_corners = lens.distort(new_line / scale) if lens is not None else new_line
        moved = np.abs(new_corners - quads).max(axis=(1, 2))
        limit = np.maximum(2.0 * initial + 1.0, 0.05 * length.reshape(k, 4).sum(axis=1))
        ok &= enough & finite & (moved < limit)
        change = np.abs(new_corners - corners)[ok].max(initial=0.0)
        corners = np.where(ok[:, None, None], new_corners, corners)
        line_corners = np.where(ok[:, None, None], new_line, line_corners)
        if iteration >= 1 and change < CONVERGED_PX:
            break
    return np.where(ok[:, None, None], corners, quads), ok


def _fit_lines(points: np.ndarray, weight: np.ndarray, robust: bool = True) -> np.ndarray:
    """Weighted total-least-squares lines ``(nx, ny, c)``, ``n.p = c``, of
    points (S, P, 2) (S, 3); if ``robust``, a second pass drops points more
    than three RMS residuals (and 0.05) off the first line."""
    x, y = points[..., 0], points[..., 1]
    w = weight
    for rerun in range(2 if robust else 1):
        total = np.maximum(w.sum(axis=1), 1e-12)
        mx = (w * x).sum(axis=1) / total
        my = (w * y).sum(axis=1) / total
        dx = x - mx[:, None]
        dy = y - my[:, None]
        wdx = w * dx
        cxx = (wdx * dx).sum(axis=1)
        cxy = (wdx * dy).sum(axis=1)
        cyy = (w * dy * dy).sum(axis=1)
        theta = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)  # direction of the line
        nx, ny = -np.sin(theta), np.cos(theta)
        if rerun or not robust:
            break
        residual = dx * nx[:, None] + dy * ny[:, None]
        rms = np.sqrt((w * residual * residual).sum(axis=1) / total)
        w = np.where(np.abs(residual) <= 3.0 * rms[:, None] + 0.05, w, 0.0)
    return np.stack([nx, ny, nx * mx + ny * my], axis=1)


def _intersect(lines: np.ndarray) -> np.ndarray:
    """Corner j (K, 4, 2) as the intersection of side j-1 and side j (NaN if parallel)."""
    prev = lines[:, _PREV]
    a1, b1, c1 = prev[..., 0], prev[..., 1], prev[..., 2]
    a2, b2, c2 = lines[..., 0], lines[..., 1], lines[..., 2]
    det = a1 * b2 - a2 * b1
    det[np.abs(det) < 1e-6] = np.nan
    out = np.empty((*lines.shape[:-1], 2))
    np.divide(c1 * b2 - c2 * b1, det, out=out[..., 0])
    np.divide(a1 * c2 - a2 * c1, det, out=out[..., 1])
    return out


def offset_quads(quads: np.ndarray, distance: float | np.ndarray) -> np.ndarray:
    """Image-clockwise quads (K, 4, 2) with every side moved ``distance``
    pixels (a number, or one per quad) outward (negative: inward), corners
    re-intersected."""
    distance = np.asarray(distance, dtype=np.float64)
    if distance.ndim == 1:
        distance = distance[:, None]
    side = quads[:, _NEXT] - quads
    length = np.maximum(np.hypot(side[..., 0], side[..., 1]), 1e-12)
    n = np.stack([side[..., 1], -side[..., 0]], axis=2) / length[..., None]
    c = np.einsum("ksi,ksi->ks", n, quads) + distance
    out = _intersect(np.concatenate([n, c[..., None]], axis=2))
    return np.where(np.isfinite(out), out, quads)


def to_grey(image: np.ndarray) -> np.ndarray:
    """uint8 grey view of a grey or BGR image."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise DetectionError("image must be a uint8 numpy array")
    if image.size == 0:
        raise DetectionError(f"image is empty (shape {image.shape})")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    raise DetectionError(f"image must be grey or BGR, got shape {image.shape}")
