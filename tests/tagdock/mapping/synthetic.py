"""Synthetic scenes and detections for the mapping tests.

Synthetic detections are made from geometry: a true tag map and camera poses,
corners projected with the camera model plus Gaussian pixel noise, and IPPE per
tag (the same ``tag_pose_ippe`` the detector uses), so the graph sees exactly the
measurements a perfect detector with that corner noise would give.
"""

from __future__ import annotations

import math

import numpy as np

from tagdock.camera import CameraModel
from tagdock.detect import TagDetection, mean_side_px, tag_pose_ippe
from tagdock.geometry import invert, make_transform
from tagdock.mapping.vehicle import VehicleSamples
from tagdock.tagmap import Tag, TagMap
from tagdock.vehicle import (
    euler_from_rotation,
    make_body_T_camera,
    make_ned_T_map,
    rotation_from_euler,
)

CAMERA = CameraModel(800, 600, 600.0, 600.0, 399.5, 299.5)
DISTORTED = CameraModel(800, 600, 600.0, 600.0, 399.5, 299.5, (-0.12, 0.05, 0.001, -0.001, 0.0))


def wall_tag(tag_id: int, x: float, z: float, size: float = 0.15, y: float = 2.0) -> Tag:
    """A tag on the wall y = const, facing -y (toward the cameras), upright."""
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # columns x_t, y_t, z_t
    return Tag(tag_id, size, make_transform(R, [x, y, z]))


def side_tag(tag_id: int, y: float, z: float, size: float = 0.15) -> Tag:
    """A tag on the wall x = -1, facing +x."""
    R = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return Tag(tag_id, size, make_transform(R, [-1.0, y, z]))


def corner_scene(sizes: dict[int, float] | None = None) -> TagMap:
    """Nine tags on a wall and four on a side wall, a tank corner."""
    sizes = sizes or {}
    tags = {}
    for n, (x, z) in enumerate([(x, z) for z in (0.4, 0.9, 1.4) for x in (-0.5, 0.2, 0.9)]):
        tags[n] = wall_tag(n, x, z, sizes.get(n, 0.15))
    for n, (y, z) in enumerate([(0.9, 0.5), (1.5, 0.5), (0.9, 1.2), (1.5, 1.2)], start=9):
        tags[n] = side_tag(n, y, z, sizes.get(n, 0.15))
    return TagMap(tags)


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """map_T_camera of an OpenCV camera at ``position`` looking at ``target``, z up."""
    z = target - position
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.column_stack([x, y, z]), position)


def sweep(n: int, seed: int = 0) -> list[np.ndarray]:
    """Camera poses sweeping in front of both walls, about 1.2-2 m from the tags."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n):
        s = k / max(n - 1, 1)
        position = np.array(
            [0.6 - 0.9 * s, 0.4 - 0.3 * math.sin(3 * s), 0.9 + 0.3 * math.sin(7 * s)]
        )
        target = np.array([0.2 - 1.4 * s, 2.0 - 0.6 * s, 0.9]) + rng.normal(0, 0.05, 3)
        poses.append(look_at(position + rng.normal(0, 0.01, 3), target))
    return poses


def detect_synthetic(
    camera: CameraModel,
    tag_map: TagMap,
    map_T_camera: np.ndarray,
    rng: np.random.Generator,
    noise_px: float = 0.3,
    max_off_axis_deg: float = 75.0,
) -> list[TagDetection]:
    """What a detector with Gaussian corner noise would report in this view."""
    camera_T_map = invert(map_T_camera)
    out = []
    for tag in tag_map.tags.values():
        camera_T_tag = camera_T_map @ tag.map_T_tag
        pts = tag.corners_map() @ camera_T_map[:3, :3].T + camera_T_map[:3, 3]
        if np.any(pts[:, 2] < 0.2):
            continue
        t = camera_T_tag[:3, 3]
        cos = -camera_T_tag[:3, 2] @ t / np.linalg.norm(t)
        if math.degrees(math.acos(np.clip(cos, -1, 1))) > max_off_axis_deg:
            continue
        px = camera.project(pts)
        if (
            np.any(px < 2)
            or np.any(px[:, 0] > camera.width - 3)
            or np.any(px[:, 1] > camera.height - 3)
        ):
            continue
        corners = px + rng.normal(0.0, noise_px, px.shape)
        best, alt, err, err_alt = tag_pose_ippe(corners, tag.size, camera)
        out.append(
            TagDetection(tag.id, corners, tag.size, best, alt, err, err_alt, mean_side_px(corners))
        )
    return out


def synthetic_frames(
    tag_map: TagMap,
    poses: list[np.ndarray],
    camera: CameraModel = CAMERA,
    seed: int = 1,
    noise_px: float = 0.3,
) -> list[tuple[float, list[TagDetection]]]:
    rng = np.random.default_rng(seed)
    return [
        (0.1 * k, detect_synthetic(camera, tag_map, T, rng, noise_px)) for k, T in enumerate(poses)
    ]


def floor_chain_scene(
    att_deg: float = 0.2, depth_m: float = 0.005, seed: int = 5, step: float = 0.04
):
    """A chain of ten floor tags 0.8 m apart under a down-looking camera 1.2 m above
    (mostly one tag in view, two at the hand-overs): the map bends out of the floor
    plane as roll/pitch drift. The anchor (tag 0) lies on an 8-degree slope, so its
    frame is not gravity-aligned. The vehicle rolls and pitches by ~4 degrees; its
    attitude and depth samples are the truth plus noise (yaw off by 0.5 rad: only
    roll and pitch may be used), stamped 10 ms off the frames. ``step``: the metres
    between frames (smaller: more frames at each hand-over)."""
    rng = np.random.default_rng(seed)
    spacing, n = 0.8, 10
    tilted = rotation_from_euler(math.radians(8.0), 0.0, 0.0)  # tag 0, the anchor, on a slope
    truth = TagMap(
        {
            i: Tag(
                i,
                0.15,
                make_transform(
                    tilted if i == 0 else np.eye(3), [spacing * i, 0.1 * math.sin(i), 0]
                ),
            )
            for i in range(n)
        }
    )
    ned_T_map = make_ned_T_map(30.0, [1.0, 2.0, 3.0])
    body_T_camera = make_body_T_camera([0.2, 0.0, 0.1], [0.0, -90.0, 0.0])
    poses = []
    for x in np.arange(0, spacing * (n - 1) + 1e-9, step):
        roll, pitch = rng.normal(0, math.radians(4), 2)
        map_R_body = rotation_from_euler(roll, pitch, 0.3 * math.sin(x)) @ np.diag([1, -1, -1])
        map_T_body = make_transform(map_R_body, np.array([x, 0.0, 1.2]) + rng.normal(0, 0.02, 3))
        poses.append(map_T_body @ body_T_camera)
    stamps = [0.1 * k for k in range(len(poses))]
    frames = [
        (s, detect_synthetic(CAMERA, truth, T, rng, 0.5))
        for s, T in zip(stamps, poses, strict=True)
    ]
    att, dep = [], []
    for s, T in zip(stamps, poses, strict=True):
        ned_T_body = ned_T_map @ T @ invert(body_T_camera)
        assert np.allclose(
            ned_T_body[:3, :3], ned_T_map[:3, :3] @ T[:3, :3] @ body_T_camera[:3, :3].T
        )
        roll, pitch, yaw = euler_from_rotation(ned_T_body[:3, :3])
        a = math.radians(att_deg)
        att.append((s + 0.01, roll + rng.normal(0, a), pitch + rng.normal(0, a), yaw + 0.5))
        dep.append((s - 0.01, ned_T_body[2, 3] + rng.normal(0, depth_m)))
    return truth, frames, VehicleSamples(np.array(att), np.array(dep), body_T_camera)


def tilt_deg(truth_T_estimate: np.ndarray) -> float:
    """How far the estimated map's z axis is from the true (gravity) up."""
    return math.degrees(math.acos(np.clip(truth_T_estimate[2, 2], -1.0, 1.0)))
