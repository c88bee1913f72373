"""Known scenes for the localization tests: a tank corner of 12 tags, camera
poses looking into it, detections projected from the true poses (with noise, and
measured like the detector), and rendered simulator frames detected for real."""

from __future__ import annotations

import math

import numpy as np

from tagdock.camera import CameraModel
from tagdock.detect import TagDetection, mean_side_px, tag_pose_ippe
from tagdock.geometry import invert, make_transform, rotation_error, transform_points
from tagdock.tagmap import Tag, TagMap

PINHOLE = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)
DISTORTED = CameraModel(
    640, 480, 480.0, 482.0, 322.0, 236.0, distortion=(-0.28, 0.09, 0.001, -0.0005, -0.012)
)
FISHEYE = CameraModel(640, 480, 300.0, 300.0, 320.0, 240.0, (0.05, -0.01, 0.002, 0.0), "fisheye")

# Tag frames facing into a tank corner: walls x=0 and y=0, floor z=0 (tag z out of the face).
WALL_X_R = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # x->+y, y->+z, z->+x
WALL_Y_R = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])  # x->-x, y->+z, z->+y
FLOOR_R = np.eye(3)


def corner_map(size: float = 0.15) -> TagMap:
    """12 tags on two walls and the floor of a tank corner."""
    tags = {}
    places = [
        (WALL_X_R, [0.0, 0.6, 0.5]),
        (WALL_X_R, [0.0, 1.2, 0.5]),
        (WALL_X_R, [0.0, 0.6, 1.0]),
        (WALL_X_R, [0.0, 1.3, 1.1]),
        (WALL_Y_R, [0.6, 0.0, 0.5]),
        (WALL_Y_R, [1.2, 0.0, 0.5]),
        (WALL_Y_R, [0.7, 0.0, 1.0]),
        (WALL_Y_R, [1.3, 0.0, 1.1]),
        (FLOOR_R, [0.6, 0.6, 0.0]),
        (FLOOR_R, [1.2, 0.7, 0.0]),
        (FLOOR_R, [0.7, 1.3, 0.0]),
        (FLOOR_R, [1.4, 1.4, 0.0]),
    ]
    for tag_id, (R, t) in enumerate(places):
        tags[tag_id] = Tag(tag_id, size, make_transform(R, t))
    return TagMap(tags)


def look_at(position, target) -> np.ndarray:
    """map_T_camera of an OpenCV camera at ``position`` looking at ``target``, z up."""
    position = np.asarray(position, dtype=float)
    forward = np.asarray(target, dtype=float) - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return make_transform(np.stack([right, down, forward], axis=1), position)


def detections(
    camera: CameraModel,
    tag_map: TagMap,
    map_T_camera: np.ndarray,
    sigma_px: float,
    rng: np.random.Generator,
    ids=None,
    size_of=None,
) -> list[TagDetection]:
    """Project every visible map tag's corners, add noise, and measure like the detector."""
    camera_T_map = invert(map_T_camera)
    out = []
    for tag_id in ids if ids is not None else tag_map.ids:
        tag = tag_map[tag_id]
        corners_cam = transform_points(camera_T_map, tag.corners_map())
        normal_cam = camera_T_map[:3, :3] @ tag.map_T_tag[:3, 2]
        if np.any(corners_cam[:, 2] < 0.05) or normal_cam @ corners_cam.mean(axis=0) > 0:
            continue
        px = camera.project(corners_cam)
        if (
            np.any(px < 0)
            or np.any(px[:, 0] > camera.width - 1)
            or np.any(px[:, 1] > camera.height - 1)
        ):
            continue
        px = px + rng.normal(0.0, sigma_px, px.shape)
        size = size_of(tag_id) if size_of else tag.size
        best, alt, err, err_alt = tag_pose_ippe(px, size, camera)
        out.append(TagDetection(tag_id, px, size, best, alt, err, err_alt, mean_side_px(px)))
    return out


def tangent_error(map_T_true: np.ndarray, map_T_est: np.ndarray) -> np.ndarray:
    """xi with map_T_est = map_T_true @ Exp(xi) (first order), order (r, t)."""
    from scipy.spatial.transform import Rotation

    delta = invert(map_T_true) @ map_T_est
    return np.concatenate([Rotation.from_matrix(delta[:3, :3]).as_rotvec(), delta[:3, 3]])


POSES = [
    look_at([2.2, 2.0, 1.2], [0.5, 0.5, 0.5]),
    look_at([1.8, 2.5, 0.9], [0.4, 0.6, 0.6]),
    look_at([2.6, 1.6, 1.6], [0.6, 0.5, 0.3]),
]


def moved(tag_map: TagMap, tag_id: int, offset) -> TagMap:
    tags = dict(tag_map.tags)
    old = tags[tag_id]
    T = old.map_T_tag.copy()
    T[:3, 3] += offset
    tags[tag_id] = Tag(tag_id, old.size, T)
    return tag_map.with_tags(tags)


FAR_SINGLE = look_at([3.2, 2.2, 1.0], [0.0, 0.6, 0.5])  # tag 0 at ~3.6 m, oblique


def detected_frames(path, config=None):
    """(tags, true map_T_camera) per frame of a sim dataset, and the dataset."""
    from tagdock.dataset import open_dataset
    from tagdock.detect import Detector

    dataset = open_dataset(path)
    truth = dataset.groundtruth_by_stamp()
    detector = Detector(dataset.camera, dataset.spec, config)
    frames = [(detector.detect(f.image).tags, truth[f.stamp]) for f in dataset.iter_frames()]
    return dataset, frames


def run_sequence(localizer, frames, tag_map, method="pnp"):
    """Per frame: the result and the position (m) and rotation (deg) errors or None."""
    out = []
    for tags, truth in frames:
        result = localizer.localize(tags, tag_map, method)
        if result.ok:
            pos = float(np.linalg.norm(result.map_T_camera[:3, 3] - truth[:3, 3]))
            rot = math.degrees(rotation_error(result.map_T_camera, truth))
            out.append((result, pos, rot))
        else:
            out.append((result, None, None))
    return out


def plain_pnp(camera, tags, tag_map):
    """One cv2.solvePnP (SQPNP) over every corner of the visible map tags."""
    import cv2

    from tagdock.geometry import rvec_tvec_to_transform

    known = [t for t in tags if t.id in tag_map]
    obj = np.concatenate([tag_map[t.id].corners_map() for t in known])
    img = np.concatenate([t.corners for t in known])
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_SQPNP)
    assert ok
    return invert(rvec_tvec_to_transform(rvec, tvec))


FLIP_DEG = 10.0  # flipped twins are 18 degrees or more off here; single-tag noise about 6 at most


def far_path(n: int) -> list[np.ndarray]:
    """Camera poses 2 to 5 m from the tank corner's centre, slowly turning."""
    from tagdock.geometry import look_at as sim_look_at

    target = np.array([0.75, 0.75, 0.45])
    poses = []
    for k in range(n):
        s = k / (n - 1)
        distance, azimuth = 2.0 + 3.0 * s, math.radians(30.0 + 25.0 * s)
        offset = distance * np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        poses.append(sim_look_at(target + offset + [0.0, 0.0, 0.3 + 0.4 * s], target))
    return poses
