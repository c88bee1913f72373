"""Dataset folders (CONTRACT.md "Dataset folder") as frame iterators, and TUM files.

A dataset is read eagerly for its small files (camera.json, tags.json,
frames.csv, groundtruth.tum, map_gt.json), which are validated on open, and
lazily for its images. Recordings (``.mcap``) open through
:mod:`tagdock.recording` into the same :class:`Dataset` shape.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tagdock.camera import CameraModel, parse_camera
from tagdock.detect import DICTIONARIES, TagDetection, TagSpec
from tagdock.errors import CameraError, DatasetError, MapError
from tagdock.geometry import pose_to_transform, transform_to_pose
from tagdock.jsonio import loads_strict
from tagdock.tagmap import TagMap, load_map, save_map, write_text_atomic

FRAMES_HEADER = ["timestamp", "image"]


@dataclass(frozen=True)
class FrameRef:
    """One row of frames.csv."""

    index: int
    stamp: float
    path: Path


@dataclass(frozen=True)
class Frame:
    """One frame: its index in the dataset, capture time and image (grey or BGR uint8)."""

    index: int
    stamp: float
    image: np.ndarray


@dataclass
class Dataset:
    """A dataset folder or recording. ``groundtruth`` is a list of
    ``(stamp, map_T_camera)``; ``detections`` holds recorded detection payloads
    (dicts in the Zenoh ``detections`` shape) when the source is a recording."""

    path: Path
    camera: CameraModel
    spec: TagSpec
    frames: list[FrameRef]
    groundtruth: list[tuple[float, np.ndarray]] | None = None
    map_gt: TagMap | None = None
    detections: list[dict[str, Any]] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames) if self.frames else len(self.detections or [])

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        """Frames with their images, in time order. An image that cannot be read
        raises DatasetError naming the file."""
        for ref in self.frames[start:stop]:
            yield Frame(ref.index, ref.stamp, read_image(ref.path))

    def groundtruth_by_stamp(self) -> dict[float, np.ndarray]:
        return dict(self.groundtruth or [])


def iter_detections(
    dataset: Dataset, detector_config: Any = None
) -> Iterator[tuple[float, int, list[TagDetection]]]:
    """``(stamp, frame index, tags)`` per frame: the recorded detections of a
    recording without images, else the detections of each image (with
    ``detector_config``, a :class:`tagdock.detect.DetectorConfig` or None for the
    defaults). A recorded payload that does not parse raises MessageError naming it."""
    if not dataset.frames and dataset.detections is not None:
        from pydantic import ValidationError

        from tagdock.errors import MessageError
        from tagdock.messages import DetectionsMsg

        for n, payload in enumerate(dataset.detections):
            try:
                msg = DetectionsMsg.model_validate(payload)
            except ValidationError as exc:
                raise MessageError(
                    f"{dataset.path}: detections[{n}] is not a detections payload "
                    f"({exc.errors()[0]['msg']})"
                ) from None
            yield msg.stamp, msg.frame, msg.to_detections()
        return
    from tagdock.detect import Detector

    detector = Detector(dataset.camera, dataset.spec, detector_config)
    for frame in dataset.iter_frames():
        yield frame.stamp, frame.index, detector.detect(frame.image).tags


def read_image(path: Path) -> np.ndarray:
    """A uint8 grey or BGR image; DatasetError if it is missing or unreadable."""
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise DatasetError(f"{path}: image file is missing")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise DatasetError(f"{path}: not a readable PNG or JPEG image")
    if image.dtype != np.uint8:
        raise DatasetError(f"{path}: image must be 8-bit, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


def _read_json(path: Path) -> Any:
    try:
        return loads_strict(path.read_bytes())
    except FileNotFoundError:
        raise DatasetError(f"{path}: required file is missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read ({exc})") from None
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from None


def parse_tags_json(data: Any, source: str = "tags.json") -> TagSpec:
    """tags.json → TagSpec; errors name the field."""
    if not isinstance(data, dict):
        raise DatasetError(f"{source}: must be a JSON object")
    family = data.get("family", "tag36h11")
    if family not in DICTIONARIES:
        raise DatasetError(f"{source}: field 'family' must be one of {sorted(DICTIONARIES)}")
    size = data.get("size")
    if not _positive(size):
        raise DatasetError(f"{source}: field 'size' must be a positive number, got {size!r}")
    sizes_raw = data.get("sizes", {})
    if not isinstance(sizes_raw, dict):
        raise DatasetError(f"{source}: field 'sizes' must be an object of id: size")
    sizes: dict[int, float] = {}
    for key, value in sizes_raw.items():
        if not (isinstance(key, str) and key.isdigit()):
            raise DatasetError(f"{source}: field 'sizes' key {key!r} must be a decimal id")
        if not _positive(value):
            raise DatasetError(f"{source}: field 'sizes.{key}' must be a positive number")
        sizes[int(key)] = float(value)
    border_bits = data.get("border_bits", 1)
    if border_bits not in (1, 2) or isinstance(border_bits, bool):
        raise DatasetError(f"{source}: field 'border_bits' must be 1 or 2, got {border_bits!r}")
    return TagSpec(family=family, size=float(size), sizes=sizes, border_bits=border_bits)


def tags_json(spec: TagSpec) -> dict[str, Any]:
    out: dict[str, Any] = {"family": spec.family, "size": spec.size}
    if spec.sizes:
        out["sizes"] = {str(k): v for k, v in sorted(spec.sizes.items())}
    if spec.border_bits != 1:
        out["border_bits"] = spec.border_bits
    return out


def _positive(value: Any) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value > 0
    )


def read_frames_csv(path: Path) -> list[FrameRef]:
    """frames.csv → frame references; checks the header, numbers, time order and
    that every image file exists."""
    if not path.is_file():
        raise DatasetError(f"{path}: required file is missing")
    try:
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DatasetError(f"{path}: cannot read ({exc})") from None
    if not rows or [c.strip() for c in rows[0]] != FRAMES_HEADER:
        raise DatasetError(f"{path}: header must be 'timestamp,image'")
    refs: list[FrameRef] = []
    previous = -math.inf
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 2:
            raise DatasetError(f"{path}: line {line}: expected 2 fields 'timestamp,image'")
        try:
            stamp = float(row[0])
        except ValueError:
            raise DatasetError(f"{path}: line {line}: field 'timestamp' is not a number") from None
        if not math.isfinite(stamp):
            raise DatasetError(f"{path}: line {line}: field 'timestamp' is not finite")
        if stamp < previous:
            raise DatasetError(f"{path}: line {line}: field 'timestamp' goes back in time")
        previous = stamp
        rel = row[1].strip()
        image = (path.parent / rel).resolve()
        if not rel or Path(rel).is_absolute() or not image.is_file():
            raise DatasetError(
                f"{path}: line {line}: field 'image' {rel!r} is not a file in the dataset"
            )
        refs.append(FrameRef(len(refs), stamp, image))
    if not refs:
        raise DatasetError(f"{path}: has no frames")
    return refs


def read_tum(path: str | Path) -> list[tuple[float, np.ndarray]]:
    """A TUM trajectory: ``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read ({exc})") from None
    poses = []
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise DatasetError(f"{path}: line {number}: not 8 numbers") from None
        if len(values) != 8 or not all(math.isfinite(v) for v in values):
            raise DatasetError(f"{path}: line {number}: expected 8 finite numbers")
        q = np.array(values[4:8])
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise DatasetError(f"{path}: line {number}: quaternion is not unit norm")
        poses.append((values[0], pose_to_transform(np.array(values[1:4]), q)))
    return poses


def format_stamp(stamp: float) -> str:
    """A timestamp written so that it reads back as the same float."""
    return repr(float(stamp))


def format_tum(poses: list[tuple[float, np.ndarray]], comment: str | None = None) -> str:
    lines = [f"# {c}" for c in (comment or "").splitlines() if c]
    lines.append("# timestamp tx ty tz qx qy qz qw")
    for stamp, T in poses:
        p, q = transform_to_pose(T)
        numbers = " ".join(f"{v:.9f}" for v in (*p, *q))
        lines.append(f"{format_stamp(stamp)} {numbers}")
    return "\n".join(lines) + "\n"


def write_tum(
    path: str | Path, poses: list[tuple[float, np.ndarray]], comment: str | None = None
) -> None:
    write_text_atomic(Path(path), format_tum(poses, comment))


def open_dataset(path: str | Path) -> Dataset:
    """Open a dataset folder or a recording file; DatasetError names what is wrong."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".mcap":
        from tagdock.recording import open_recording

        return open_recording(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset folder or recording")
    if not path.is_dir():
        raise DatasetError(f"{path}: not a dataset folder or .mcap recording")
    try:
        camera = parse_camera(_read_json(path / "camera.json"), str(path / "camera.json"))
    except CameraError as exc:
        raise DatasetError(str(exc)) from None
    spec = parse_tags_json(_read_json(path / "tags.json"), str(path / "tags.json"))
    frames = read_frames_csv(path / "frames.csv")
    gt_path = path / "groundtruth.tum"
    groundtruth = read_tum(gt_path) if gt_path.is_file() else None
    map_path = path / "map_gt.json"
    try:
        map_gt = load_map(map_path) if map_path.is_file() else None
    except MapError as exc:
        raise DatasetError(str(exc)) from None
    return Dataset(path, camera, spec, frames, groundtruth, map_gt)


class DatasetWriter:
    """Writes a dataset folder frame by frame; :meth:`close` writes the index files.

    The folder must not exist or be empty, so an existing dataset is never mixed
    with a new one.
    """

    def __init__(
        self,
        path: str | Path,
        camera: CameraModel,
        spec: TagSpec,
        jpeg_quality: int | None = None,
    ) -> None:
        self.path = Path(path)
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise DatasetError(f"{self.path}: exists and is not an empty folder")
        if jpeg_quality is not None and not 1 <= jpeg_quality <= 100:
            raise DatasetError(f"jpeg quality must be 1..100, got {jpeg_quality}")
        self.camera = camera
        self.spec = spec
        self.jpeg_quality = jpeg_quality
        self._rows: list[tuple[float, str]] = []
        self._poses: list[tuple[float, np.ndarray]] = []
        (self.path / "images").mkdir(parents=True, exist_ok=True)

    def add(self, stamp: float, image: np.ndarray, map_T_camera: np.ndarray | None = None) -> None:
        index = len(self._rows)
        if self.jpeg_quality is None:
            name = f"images/{index:06d}.png"
            ok, buf = cv2.imencode(".png", image)
        else:
            name = f"images/{index:06d}.jpg"
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise DatasetError(f"cannot encode frame {index}")
        buf.tofile(self.path / name)
        self._rows.append((stamp, name))
        if map_T_camera is not None:
            self._poses.append((stamp, map_T_camera))

    def close(self, map_gt: TagMap | None = None) -> None:
        (self.path / "camera.json").write_text(
            json.dumps(self.camera.to_json_dict(), indent=2) + "\n"
        )
        (self.path / "tags.json").write_text(json.dumps(tags_json(self.spec), indent=2) + "\n")
        lines = ["timestamp,image"] + [f"{format_stamp(s)},{n}" for s, n in self._rows]
        (self.path / "frames.csv").write_text("\n".join(lines) + "\n")
        if self._poses:
            write_tum(self.path / "groundtruth.tum", self._poses, "map_T_camera, ground truth")
        if map_gt is not None:
            save_map(map_gt, self.path / "map_gt.json")
