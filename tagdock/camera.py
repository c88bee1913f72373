"""Camera model: intrinsics and lens distortion, camera.json and calibration imports.

Two models:

- ``pinhole``: OpenCV's radial-tangential model, ``distortion`` is
  ``[k1, k2, p1, p2, k3]`` (4, 5 or 8 values; Kalibr calls it ``radtan``).
- ``fisheye``: OpenCV's ``cv2.fisheye`` equidistant model, ``distortion`` is
  ``[k1, k2, k3, k4]`` (Kalibr's ``equidistant``).

Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tagdock.errors import CameraError
from tagdock.jsonio import loads_strict

MODELS = ("pinhole", "fisheye")
_PINHOLE_DISTORTION_LENGTHS = (4, 5, 8)


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera. Immutable; build with :func:`parse_camera` or directly."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    model: str = "pinhole"
    extra: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))
        _check_camera(self, "camera")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """Distortion coefficients as OpenCV wants them (float64 row)."""
        return np.array(self.distortion, dtype=float)

    @property
    def is_distorted(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of points (N, 3) in the camera frame (z forward, z > 0)."""
        pts = np.asarray(points_camera, dtype=float).reshape(-1, 3)
        z = pts[:, 2:3]
        normalized = pts[:, :2] / z
        return self.distort_normalized(normalized)

    def distort_normalized(self, normalized: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of ideal normalized image coordinates (x/z, y/z)."""
        # contiguous: cv2.fisheye misreads strided input (e.g. xy[::4])
        xy = np.ascontiguousarray(np.asarray(normalized, dtype=float).reshape(-1, 1, 2))
        if len(xy) == 0:
            return np.zeros((0, 2))
        if self.model == "fisheye":
            out = cv2.fisheye.distortPoints(xy, self.K, self.dist)
        else:
            pts3 = np.concatenate([xy, np.ones((len(xy), 1, 1))], axis=2)
            out, _ = cv2.projectPoints(pts3, np.zeros(3), np.zeros(3), self.K, self.dist)
        return out.reshape(-1, 2)

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Ideal normalized coordinates (N, 2) of distorted pixels (N, 2)."""
        uv = np.ascontiguousarray(np.asarray(pixels, dtype=float).reshape(-1, 1, 2))
        if len(uv) == 0:
            return np.zeros((0, 2))
        if self.model == "fisheye":
            out = cv2.fisheye.undistortPoints(uv, self.K, self.dist)
        elif not self.is_distorted:
            out = (uv - [self.cx, self.cy]) / [self.fx, self.fy]
        else:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)
            out = cv2.undistortPoints(uv, self.K, self.dist, None, None, None, criteria)
        return out.reshape(-1, 2)

    def scaled(self, factor: float) -> CameraModel:
        """The same lens at another resolution (for decimated images)."""
        return CameraModel(
            width=max(1, round(self.width * factor)),
            height=max(1, round(self.height * factor)),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            distortion=self.distortion,
            model=self.model,
        )

    def to_json_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self.extra)
        out.update(
            model=self.model,
            width=self.width,
            height=self.height,
            fx=self.fx,
            fy=self.fy,
            cx=self.cx,
            cy=self.cy,
            distortion=list(self.distortion),
        )
        return out


def _check_camera(cam: CameraModel, source: str) -> None:
    if cam.model not in MODELS:
        raise CameraError(f"{source}: field 'model' must be one of {MODELS}, got {cam.model!r}")
    for name in ("width", "height"):
        value = getattr(cam, name)
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise CameraError(f"{source}: field '{name}' must be a positive integer, got {value!r}")
    for name in ("fx", "fy"):
        value = getattr(cam, name)
        if not math.isfinite(value) or value <= 0:
            raise CameraError(f"{source}: field '{name}' must be a positive number, got {value!r}")
    for name in ("cx", "cy"):
        if not math.isfinite(getattr(cam, name)):
            raise CameraError(f"{source}: field '{name}' must be finite")
    n = len(cam.distortion)
    if cam.model == "pinhole" and n not in _PINHOLE_DISTORTION_LENGTHS:
        raise CameraError(f"{source}: field 'distortion' must have 4, 5 or 8 values, got {n}")
    if cam.model == "fisheye" and n != 4:
        raise CameraError(f"{source}: field 'distortion' must have 4 values for fisheye, got {n}")
    if not all(math.isfinite(d) for d in cam.distortion):
        raise CameraError(f"{source}: field 'distortion' must be finite numbers")


def _number(data: dict[str, Any], key: str, source: str) -> float:
    if key not in data:
        raise CameraError(f"{source}: missing field '{key}'")
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CameraError(f"{source}: field '{key}' must be a number, got {value!r}")
    if not math.isfinite(value):
        raise CameraError(f"{source}: field '{key}' must be finite, got {value!r}")
    return float(value)


def parse_camera(data: Any, source: str = "camera.json") -> CameraModel:
    """A camera model from the camera.json object; errors name ``source`` and the field."""
    if not isinstance(data, dict):
        raise CameraError(f"{source}: must be a JSON object")
    model = data.get("model", "pinhole")
    if model not in MODELS:
        raise CameraError(f"{source}: field 'model' must be one of {MODELS}, got {model!r}")
    sizes = {}
    for key in ("width", "height"):
        value = _number(data, key, source)
        if value != int(value) or value <= 0:
            raise CameraError(f"{source}: field '{key}' must be a positive integer, got {value!r}")
        sizes[key] = int(value)
    distortion = data.get("distortion", [0.0] * (4 if model == "fisheye" else 5))
    if not isinstance(distortion, list) or not all(
        isinstance(d, int | float) and not isinstance(d, bool) for d in distortion
    ):
        raise CameraError(f"{source}: field 'distortion' must be a list of numbers")
    known = {"model", "width", "height", "fx", "fy", "cx", "cy", "distortion"}
    try:
        return _build_camera(data, sizes, distortion, model, known, source)
    except CameraError as exc:
        raise CameraError(str(exc).replace("camera:", f"{source}:", 1)) from None


def _build_camera(
    data: dict[str, Any],
    sizes: dict[str, int],
    distortion: list[float],
    model: str,
    known: set[str],
    source: str,
) -> CameraModel:
    return CameraModel(
        width=sizes["width"],
        height=sizes["height"],
        fx=_number(data, "fx", source),
        fy=_number(data, "fy", source),
        cx=_number(data, "cx", source),
        cy=_number(data, "cy", source),
        distortion=tuple(float(d) for d in distortion),
        model=model,
        extra={k: v for k, v in data.items() if k not in known},
    )


def load_camera(path: str | Path) -> CameraModel:
    """Load a camera model: camera.json, an OpenCV FileStorage YAML/XML, a ROS
    camera_info YAML or a Kalibr camchain YAML (chosen by content)."""
    path = Path(path)
    if not path.is_file():
        raise CameraError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".json":
        try:
            data = loads_strict(path.read_bytes())
        except (OSError, UnicodeDecodeError) as exc:
            raise CameraError(f"{path}: cannot read ({exc})") from None
        except ValueError as exc:
            raise CameraError(f"{path}: {exc}") from None
        return parse_camera(data, str(path))
    if suffix == ".xml":
        return load_opencv_calibration(path)
    text = path.read_text(errors="replace")
    if text.lstrip().startswith("%YAML"):
        return load_opencv_calibration(path)
    data = _load_yaml(path, text)
    if isinstance(data, dict) and "camera_matrix" in data and "image_width" in data:
        return parse_ros_camera_info(data, str(path))
    if isinstance(data, dict) and any(
        isinstance(v, dict) and "intrinsics" in v for v in data.values()
    ):
        return parse_kalibr_camchain(data, str(path))
    raise CameraError(
        f"{path}: not a camera.json, OpenCV calibration, ROS camera_info or Kalibr camchain"
    )


def save_camera(camera: CameraModel, path: str | Path) -> None:
    Path(path).write_text(json.dumps(camera.to_json_dict(), indent=2) + "\n")


def _load_yaml(path: Path, text: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CameraError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None


def load_opencv_calibration(path: str | Path) -> CameraModel:
    """A ``cv2.FileStorage`` file with camera_matrix, distortion_coefficients,
    image_width and image_height (as written by OpenCV's calibration sample)."""
    path = Path(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise CameraError(f"{path}: OpenCV cannot read this calibration file")
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        if K is None or K.shape != (3, 3):
            raise CameraError(f"{path}: field 'camera_matrix' missing or not 3x3")
        width = fs.getNode("image_width").real()
        height = fs.getNode("image_height").real()
        fisheye = fs.getNode("fisheye_model").real() == 1
    finally:
        fs.release()
    if not width or not height:
        raise CameraError(f"{path}: fields 'image_width' and 'image_height' are required")
    distortion = [] if dist is None else dist.reshape(-1).tolist()
    return CameraModel(
        width=int(width),
        height=int(height),
        fx=float(K[0, 0]),
        fy=float(K[1, 1]),
        cx=float(K[0, 2]),
        cy=float(K[1, 2]),
        distortion=tuple(distortion) or (0.0,) * 5,
        model="fisheye" if fisheye else "pinhole",
    )


def parse_ros_camera_info(data: dict[str, Any], source: str) -> CameraModel:
    """A ROS ``camera_info`` YAML (camera_calibration's output)."""
    try:
        K = np.array(data["camera_matrix"]["data"], dtype=float).reshape(3, 3)
        dist = [float(d) for d in data.get("distortion_coefficients", {}).get("data", [])]
        model_name = data.get("distortion_model", "plumb_bob")
        width, height = int(data["image_width"]), int(data["image_height"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CameraError(f"{source}: malformed ROS camera_info ({exc})") from None
    if model_name == "equidistant":
        model = "fisheye"
    elif model_name in ("plumb_bob", "rational_polynomial"):
        model = "pinhole"
    else:
        raise CameraError(f"{source}: field 'distortion_model' {model_name!r} is not supported")
    if model == "pinhole" and len(dist) > 8:
        dist = dist[:8]
    return CameraModel(
        width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], tuple(dist) or (0.0,) * 5, model
    )


def parse_kalibr_camchain(data: dict[str, Any], source: str, camera: str = "cam0") -> CameraModel:
    """One camera (default ``cam0``) of a Kalibr ``camchain.yaml``."""
    if camera not in data:
        raise CameraError(f"{source}: no camera {camera!r} in the camchain")
    cam = data[camera]
    try:
        fx, fy, cx, cy = (float(v) for v in cam["intrinsics"])
        width, height = (int(v) for v in cam["resolution"])
        dist = [float(d) for d in cam.get("distortion_coeffs", [])]
        camera_model = cam.get("camera_model", "pinhole")
        dist_model = cam.get("distortion_model", "radtan")
    except (KeyError, TypeError, ValueError) as exc:
        raise CameraError(f"{source}: malformed Kalibr camchain ({exc})") from None
    if camera_model != "pinhole":
        raise CameraError(f"{source}: field 'camera_model' {camera_model!r} is not supported")
    if dist_model == "radtan":
        model = "pinhole"
        dist = (dist + [0.0] * 4)[:4]
    elif dist_model == "equidistant":
        model = "fisheye"
    else:
        raise CameraError(f"{source}: field 'distortion_model' {dist_model!r} is not supported")
    return CameraModel(width, height, fx, fy, cx, cy, tuple(dist), model)
