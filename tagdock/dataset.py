"""Dataset folders (CONTRACT.md "Dataset folder"), :func:`open_dataset` for any
frame source, and TUM files.

A folder is read eagerly for its small files (camera.json, tags.json,
frames.csv, and when present groundtruth.tum, map_gt.json, autopilot.csv,
vehicle.json), which are validated on open, and lazily for its images.
:func:`open_dataset` opens a folder here or a recording (``.mcap``) through
:mod:`tagdock.recording`: either is a :class:`tagdock.source.FrameSource`.
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tagdock.camera import CameraModel, parse_camera
from tagdock.detect import Detector, DetectorConfig, TagDetection, TagSpec
from tagdock.detect.pose import gate, mean_side_px, measure_tag
from tagdock.errors import CameraError, DatasetError, MapError, MessageError
from tagdock.geometry import pose_to_transform, transform_to_pose
from tagdock.messages.base import parse_json, validate
from tagdock.messages.files import AUTOPILOT_COLUMNS, AutopilotRow, VehicleFile
from tagdock.messages.wire import DetectionsMsg, TagObservation
from tagdock.recording import open_recording
from tagdock.source import (
    AutopilotSamples,
    Frame,
    FrameRef,
    FrameSource,
    parse_tags_json,
    tags_json,
)
from tagdock.tagmap import TagMap, load_map, save_map, tag_object_points, write_text_atomic

FRAMES_HEADER = ["timestamp", "image"]
AUTOPILOT_HEADER = list(AUTOPILOT_COLUMNS)


@dataclass
class Dataset(FrameSource):
    """A dataset folder (or any frames held in memory). ``groundtruth`` is a list of
    ``(stamp, map_T_camera)``; ``detections`` holds detection payloads (dicts in the
    Zenoh ``detections`` shape) for a source without images."""

    path: Path
    camera: CameraModel
    spec: TagSpec
    frames: list[FrameRef]
    groundtruth: list[tuple[float, np.ndarray]] | None = None
    map_gt: TagMap | None = None
    detections: list[dict[str, Any]] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    autopilot: AutopilotSamples | None = None
    body_T_camera: np.ndarray | None = None

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        """Frames with their images, in time order. An image that cannot be read
        raises DatasetError naming the file."""
        for ref in self.frames[start:stop]:
            yield Frame(ref.index, ref.stamp, read_image(ref.path))


def iter_detections(
    dataset: FrameSource,
    detector_config: DetectorConfig | None = None,
    rejected: Counter[str] | None = None,
) -> Iterator[tuple[float, int, list[TagDetection]]]:
    """``(stamp, frame index, tags)`` per frame: the detections of each image, or
    the recorded detections of a recording without images, with ``detector_config``
    (None: the defaults). Every refused tag is counted in ``rejected`` by the name
    of the gate it failed, as in ``FrameDetections.rejected``.

    Recorded detections pass the same gates as the detector's, measured again from
    their corners with the dataset's camera (see :func:`remeasure`): a recording
    could carry anything, e.g. corners in mirrored order, which are a tag seen from
    behind. A recorded payload that does not parse raises MessageError naming it."""
    config = detector_config or DetectorConfig()
    counts: Counter[str] = Counter() if rejected is None else rejected
    if not dataset.frames and dataset.detections is not None:
        for n, payload in enumerate(dataset.detections):
            where = f"{dataset.path}: detections[{n}]"
            msg = validate(DetectionsMsg, payload, where, MessageError)
            yield msg.stamp, msg.frame, remeasure(msg, dataset.camera, config, counts)
        return
    detector = Detector(dataset.camera, dataset.spec, config)
    for frame in dataset.iter_frames():
        found = detector.detect(frame.image)
        counts.update(found.rejected)
        yield frame.stamp, frame.index, found.tags


def remeasure(
    msg: DetectionsMsg, camera: CameraModel, config: DetectorConfig, rejected: Counter[str]
) -> list[TagDetection]:
    """A recorded frame's tags as the detector would have reported these corners:
    both IPPE poses, their reprojection errors, range, off-axis angle and side
    measured again with ``camera`` and the recorded size (the recorded poses and
    numbers are not used; the image quality, which only the image could give, is
    kept), then gated by ``config``; refusals are counted in ``rejected``
    (``pose`` when no finite pose fits the corners)."""
    out = []
    K, dist = camera.K, camera.dist
    for tag in msg.tags:
        corners = np.array(tag.corners, dtype=float)
        obj = tag_object_points(tag.size)
        side = mean_side_px(corners)
        detection = measure_tag(tag.id, corners, tag.size, obj, side, K, dist, camera.model)
        if detection is not None:
            detection = replace(detection, **_recorded_quality(tag))
        failed = "pose" if detection is None else gate(detection, config)
        if failed:
            rejected[failed] += 1
        else:
            out.append(detection)
    out.sort(key=lambda d: d.id)
    return out


def _recorded_quality(tag: TagObservation) -> dict[str, Any]:
    """A recorded tag's image quality fields, as :class:`TagDetection` holds them."""
    sigmas = tag.corner_sigmas_px
    return {
        "contrast": tag.contrast,
        "bits_corrected": tag.bits_corrected,
        "edge_blur_px": tag.edge_blur_px,
        "corner_sigma_px": tag.corner_sigma_px,
        "corner_sigmas_px": None if sigmas is None else tuple(sigmas),
    }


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
        text = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: required file is missing") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read ({exc.strerror})") from None
    return parse_json(text, str(path), DatasetError)


def _read_csv(path: Path, header: list[str]) -> list[tuple[int, list[str]]]:
    """The non-blank rows of a CSV file after its header, with their line numbers."""
    if not path.is_file():
        raise DatasetError(f"{path}: required file is missing")
    try:
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DatasetError(f"{path}: cannot read ({exc})") from None
    if not rows or [c.strip() for c in rows[0]] != header:
        raise DatasetError(f"{path}: header must be {','.join(header)!r}")
    return [
        (line, row)
        for line, row in enumerate(rows[1:], start=2)
        if row and not all(not c.strip() for c in row)
    ]


def read_frames_csv(path: Path) -> list[FrameRef]:
    """frames.csv → frame references; checks the header, numbers, time order and
    that every image file exists."""
    refs: list[FrameRef] = []
    previous = -math.inf
    for line, row in _read_csv(path, FRAMES_HEADER):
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


def read_autopilot_csv(path: Path, frame_stamps: list[float]) -> AutopilotSamples:
    """autopilot.csv → samples; every row complete and in range
    (:class:`~tagdock.messages.AutopilotRow`), timestamps strictly increasing and on
    the frames' clock (overlapping ``frame_stamps``). DatasetError names the line and
    field."""
    attitude: list[tuple[float, float, float, float]] = []
    depth: list[tuple[float, float]] = []
    previous = -math.inf
    for line, row in _read_csv(path, AUTOPILOT_HEADER):
        where = f"{path}: line {line}"
        if len(row) != len(AUTOPILOT_HEADER):
            raise DatasetError(
                f"{where}: expected {len(AUTOPILOT_HEADER)} fields {','.join(AUTOPILOT_HEADER)!r}"
                f", got {len(row)}"
            )
        cells = {k: c.strip() for k, c in zip(AUTOPILOT_HEADER, row, strict=True) if c.strip()}
        sample = validate(AutopilotRow, cells, where, DatasetError)
        if sample.timestamp <= previous:
            raise DatasetError(f"{where}: field 'timestamp' does not increase")
        previous = sample.timestamp
        yaw = math.nan if sample.yaw is None else sample.yaw
        attitude.append((sample.timestamp, sample.roll, sample.pitch, yaw))
        if sample.depth is not None:
            depth.append((sample.timestamp, sample.depth))
    if not attitude:
        raise DatasetError(f"{path}: has no samples")
    samples = AutopilotSamples(np.array(attitude), np.array(depth))
    problem = samples.clock_problem(frame_stamps)
    if problem:
        raise DatasetError(f"{path}: field 'timestamp': {problem}")
    return samples


def read_vehicle_json(path: Path) -> np.ndarray:
    """vehicle.json → ``body_T_camera`` (4x4)."""
    checked = validate(VehicleFile, _read_json(path), str(path), DatasetError)
    mount = checked.body_T_camera
    return pose_to_transform(np.array(mount.position), np.array(mount.quaternion_xyzw))


def vehicle_json(body_T_camera: np.ndarray) -> dict[str, Any]:
    """The vehicle.json object of a camera mount."""
    position, quaternion_xyzw = transform_to_pose(body_T_camera)
    return {
        "body_T_camera": {
            "position": [float(v) for v in position],
            "quaternion_xyzw": [float(v) for v in quaternion_xyzw],
        }
    }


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


TUM_HEADER = "# timestamp tx ty tz qx qy qz qw"


def format_tum(poses: list[tuple[float, np.ndarray]], comment: str | None = None) -> str:
    lines = [f"# {c}" for c in (comment or "").splitlines() if c]
    lines.append(TUM_HEADER)
    lines.extend(tum_line(stamp, T) for stamp, T in poses)
    return "\n".join(lines) + "\n"


def tum_line(stamp: float, a_T_b: np.ndarray) -> str:
    """One TUM line (no newline): ``timestamp tx ty tz qx qy qz qw``."""
    p, q = transform_to_pose(a_T_b)
    return tum_pose_line(stamp, p, q)


def tum_pose_line(stamp: float, position: Sequence[float], quaternion_xyzw: Sequence[float]) -> str:
    """One TUM line from a position and a quaternion ``[x, y, z, w]`` as they are."""
    numbers = " ".join(f"{v:.9f}" for v in (*position, *quaternion_xyzw))
    return f"{format_stamp(stamp)} {numbers}"


def write_tum(
    path: str | Path, poses: list[tuple[float, np.ndarray]], comment: str | None = None
) -> None:
    write_text_atomic(Path(path), format_tum(poses, comment))


def open_dataset(path: str | Path) -> FrameSource:
    """Open a dataset folder or a recording file; DatasetError names what is wrong."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".mcap":
        return open_recording(path)
    return open_folder(path)


def open_folder(path: str | Path) -> Dataset:
    """Open a dataset folder, validating its small files."""
    path = Path(path)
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
    autopilot_path, vehicle_path = path / "autopilot.csv", path / "vehicle.json"
    autopilot = None
    if autopilot_path.is_file():
        autopilot = read_autopilot_csv(autopilot_path, [f.stamp for f in frames])
    body_T_camera = read_vehicle_json(vehicle_path) if vehicle_path.is_file() else None
    return Dataset(
        path,
        camera,
        spec,
        frames,
        groundtruth,
        map_gt,
        autopilot=autopilot,
        body_T_camera=body_T_camera,
    )


class DatasetWriter:
    """Writes a dataset folder frame by frame (and autopilot sample by sample);
    :meth:`close` writes the index files, and vehicle.json when ``body_T_camera``
    (the camera mount, 4x4) is given.

    The folder must not exist or be empty, so an existing dataset is never mixed
    with a new one.
    """

    def __init__(
        self,
        path: str | Path,
        camera: CameraModel,
        spec: TagSpec,
        jpeg_quality: int | None = None,
        body_T_camera: np.ndarray | None = None,
    ) -> None:
        self.path = Path(path)
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise DatasetError(f"{self.path}: exists and is not an empty folder")
        if jpeg_quality is not None and not 1 <= jpeg_quality <= 100:
            raise DatasetError(f"jpeg quality must be 1..100, got {jpeg_quality}")
        self.camera = camera
        self.spec = spec
        self.jpeg_quality = jpeg_quality
        self.body_T_camera = body_T_camera
        self._rows: list[tuple[float, str]] = []
        self._poses: list[tuple[float, np.ndarray]] = []
        self._autopilot: list[AutopilotRow] = []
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

    def add_autopilot(
        self,
        stamp: float,
        roll: float,
        pitch: float,
        yaw: float | None = None,
        depth: float | None = None,
    ) -> None:
        """One autopilot.csv row (rad; depth in metres, down positive), on the frames'
        clock, after the previous one; DatasetError if the reader would refuse it."""
        where = f"{self.path / 'autopilot.csv'}: sample {len(self._autopilot)}"
        values = {"timestamp": stamp, "roll": roll, "pitch": pitch, "yaw": yaw, "depth": depth}
        row = validate(AutopilotRow, values, where, DatasetError)
        if self._autopilot and row.timestamp <= self._autopilot[-1].timestamp:
            raise DatasetError(f"{where}: field 'timestamp' does not increase")
        self._autopilot.append(row)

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
        if self._autopilot:
            lines = [",".join(AUTOPILOT_HEADER)]
            for row in self._autopilot:
                cells = [getattr(row, k) for k in AUTOPILOT_HEADER]
                lines.append(",".join("" if c is None else format_stamp(c) for c in cells))
            (self.path / "autopilot.csv").write_text("\n".join(lines) + "\n")
        if self.body_T_camera is not None:
            text = json.dumps(vehicle_json(self.body_T_camera), indent=2) + "\n"
            (self.path / "vehicle.json").write_text(text)
