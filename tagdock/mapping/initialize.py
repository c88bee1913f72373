"""Initial values: walk the co-visibility graph from the seed tags.

Cameras are placed from tags already placed (the IPPE twin that best reprojects
every placed tag, refined by one PnP), new tags from cameras already placed,
choosing per tag the IPPE twin most views agree on. A tag seen only in
single-tag views, or not connected to the seeds, is not placed. The incremental
``Mapper`` places its cameras and tags with the same two functions. GTSAM-free.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from tagdock.camera import CameraModel
from tagdock.detect import TagDetection
from tagdock.geometry import invert, rvec_tvec_to_transform, skew, transform_to_rvec_tvec
from tagdock.mapping.config import MappingConfig
from tagdock.mapping.keyframes import Keyframe
from tagdock.mapping.measurements import Poses
from tagdock.tagmap import Tag, tag_object_points

# The clearest views of a new tag vote for its pose, at most this many.
MAX_VOTING_VIEWS = 40
# The Mapper places a new tag once this many keyframes saw it (they vote on its twin),
# and once the winning twin leads its rival by this much of the vote (an unambiguous
# view counts 2, an ambiguous one 1 for each twin).
MAPPER_VIEWS_TO_PLACE = 4
TWIN_MARGIN = 2.0
# A placed tag reprojecting worse than this is not used to refine a camera, and
# costs at most the cap when the IPPE twins compete.
LOCALIZE_INLIER_PX = 20.0
LOCALIZE_CAP_PX = 50.0


def pinning_sigma(camera: CameraModel, detection: TagDetection) -> float:
    """How well a tag's own four corners pin the camera in the tag's frame: the
    camera position's sigma (m, square root of the covariance's trace) from the
    corners' Jacobian at the chosen IPPE pose, with the detector's corner sigma
    (1 px when unknown). A frame anchored on a tag inherits this error until other
    viewpoints tie the tags together, and it grows as the cube of the range: an
    incremental map picks its anchor by it."""
    R, t = detection.camera_T_tag[:3, :3], detection.camera_T_tag[:3, 3]
    points = tag_object_points(detection.size) @ R.T + t  # (4, 3) in the camera frame
    _, d_point = camera.project_with_jacobian(points)  # (4, 2, 3)
    # d(point)/d(xi) for camera_T_tag <- Exp(xi) camera_T_tag, xi = (rotation, translation)
    d_xi = np.concatenate([-skew(points), np.broadcast_to(np.eye(3), (4, 3, 3))], axis=2)
    J = np.einsum("nij,njk->nik", d_point, d_xi).reshape(8, 6)
    sigma = detection.corner_sigma_px or 1.0
    H = J.T @ J / sigma**2
    if np.linalg.cond(H) > 1e14:
        return math.inf
    # the camera's position in the tag frame moves by -R^T v: its trace is v's
    return math.sqrt(max(float(np.trace(np.linalg.inv(H)[3:, 3:])), 0.0))


def localize_camera(
    camera: CameraModel, kf: Keyframe, placed: dict[int, np.ndarray]
) -> np.ndarray | None:
    """map_T_camera of a keyframe from the tags already placed: the IPPE twin of a
    known tag that best reprojects every known tag, refined by one PnP when the
    frame has several known tags."""
    known = [d for i, d in kf.tags.items() if i in placed]
    if not known:
        return None
    candidates = np.stack(
        [placed[d.id] @ invert(T) for d in known for T in (d.camera_T_tag, d.camera_T_tag_alt)]
    )  # (C, 4, 4) map_T_camera
    corners_map = np.concatenate([Tag(d.id, d.size, placed[d.id]).corners_map() for d in known])
    measured = np.concatenate([d.corners for d in known])  # (4 n, 2)
    R = np.swapaxes(candidates[:, :3, :3], 1, 2)  # camera_R_map
    t = -np.einsum("cij,cj->ci", R, candidates[:, :3, 3])
    pts = np.einsum("cij,nj->cni", R, corners_map) + t[:, None, :]  # (C, 4 n, 3)
    behind = pts[..., 2] <= 1e-6
    pts[..., 2] = np.maximum(pts[..., 2], 1e-6)
    px = camera.project(pts.reshape(-1, 3)).reshape(len(candidates), -1, 2)
    sq = np.sum((px - measured[None]) ** 2, axis=2)
    sq[behind] = np.inf
    rms = np.sqrt(sq.reshape(len(candidates), len(known), 4).mean(axis=2))  # (C, n)
    cost = np.minimum(rms, LOCALIZE_CAP_PX).sum(axis=1)  # a misread tag costs the cap
    best_index = int(np.argmin(cost))
    best = candidates[best_index]
    known = [d for d, e in zip(known, rms[best_index], strict=True) if e < LOCALIZE_INLIER_PX]
    if not known:  # no placed tag agrees with any twin: not localized
        return None
    if len(known) >= 2:
        best = _refine_camera(camera, known, placed, best)
    return best


def _refine_camera(
    camera: CameraModel,
    known: list[TagDetection],
    placed: dict[int, np.ndarray],
    map_T_camera: np.ndarray,
) -> np.ndarray:
    """One iterative PnP over the corners of several placed tags, from map_T_camera."""
    obj = np.concatenate([Tag(d.id, d.size, placed[d.id]).corners_map() for d in known])
    img = np.concatenate([d.corners for d in known])
    rvec, tvec = transform_to_rvec_tvec(invert(map_T_camera))
    if camera.model == "fisheye":
        img = cv2.fisheye.undistortPoints(img.reshape(-1, 1, 2), camera.K, camera.dist, P=camera.K)
        dist = None
    else:
        dist = camera.dist
    ok, rvec, tvec = cv2.solvePnP(
        obj, img.reshape(-1, 1, 2), camera.K, dist, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE
    )
    if ok:
        return invert(rvec_tvec_to_transform(rvec, tvec))
    return map_T_camera


def _rotation_angles(a_R: np.ndarray, b_R: np.ndarray) -> np.ndarray:
    """Angles (M, N) between rotations a_R (M, 3, 3) and b_R (N, 3, 3)."""
    cos = (np.einsum("mij,nij->mn", a_R, b_R) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def choose_tag_pose(
    views: list[tuple[np.ndarray, TagDetection]],
    max_ambiguity: float,
    need_support: bool,
    placed: dict[int, np.ndarray] | None = None,
) -> np.ndarray | None:
    """map_T_tag of a new tag from its views ``(map_T_camera, detection)`` in placed
    cameras: each view offers its two IPPE twins; the candidate most views agree with
    (within 10 degrees) wins, unambiguous views counting double. A candidate where a
    ``placed`` tag already is (within half the tag's size) is a misread of that tag
    and gets no vote. With ``need_support``, a tag with fewer than
    MAPPER_VIEWS_TO_PLACE views, or whose best candidate no two views agree on, is
    left for later (None): nearby views share a wrong twin, so the vote needs several."""
    if not views:
        return None
    if need_support and len(views) < MAPPER_VIEWS_TO_PLACE:
        return None
    # the clearest views vote: least ambiguous first, then the largest in the image
    views = sorted(views, key=lambda v: (v[1].ambiguity > max_ambiguity, -v[1].side_px))
    views = views[:MAX_VOTING_VIEWS]
    poses, twin, view_of = [], [], []
    for n, (map_T_camera, d) in enumerate(views):
        poses.append(map_T_camera @ d.camera_T_tag)
        twin.append(0)
        view_of.append(n)
        if d.ambiguity > max_ambiguity:
            poses.append(map_T_camera @ d.camera_T_tag_alt)
            twin.append(1)
            view_of.append(n)
    stack = np.stack(poses)
    R = stack[:, :3, :3]
    t = stack[:, :3, 3]
    ranges = np.array([views[n][1].range for n in view_of])
    near = np.linalg.norm(t[:, None] - t[None, :], axis=2) < np.maximum(0.05, 0.1 * ranges)[None]
    close = (_rotation_angles(R, R) < math.radians(10.0)) & near  # candidate x candidate
    view_of_arr = np.array(view_of)
    supported = np.zeros((len(poses), len(views)), dtype=bool)
    for n in range(len(views)):
        supported[:, n] = close[:, view_of_arr == n].any(axis=1)
    view_weight = np.array([1.0 if d.ambiguity > max_ambiguity else 2.0 for _, d in views])
    score = supported.astype(float) @ view_weight - 0.1 * np.array(twin)
    if placed:
        centres = np.stack([T[:3, 3] for T in placed.values()])
        gap = np.linalg.norm(t[:, None] - centres[None], axis=2).min(axis=1)
        score[gap < 0.5 * views[0][1].size] = -np.inf
        if not np.isfinite(score).any():
            return None
    best = int(np.argmax(score))
    if need_support:
        if supported[best].sum() < 2:  # no two views agree yet
            return None
        # nor while a rival (the other twin) is within one clear view's vote: a tied
        # vote falls to noise, and a tag placed on its wrong twin stays there (its
        # later views are taken for outliers to it)
        rivals = score[~close[best] & np.isfinite(score)]
        if rivals.size and score[best] - rivals.max() < TWIN_MARGIN:
            return None
    return poses[best]


def initialize(
    camera: CameraModel,
    keyframes: list[Keyframe],
    seeds: dict[int, np.ndarray],
    config: MappingConfig,
) -> Poses:
    """Walk the co-visibility graph from the seed tags: the cameras and tags placed.

    Rounds: localize every keyframe that sees two placed tags or one unambiguous
    one (most placed tags first), then place every tag those keyframes see in views
    that agree (MAPPER_VIEWS_TO_PLACE views, two agreeing: while other keyframes are
    still being localized, a tag waits for them); only when nothing moves are
    keyframes with a single ambiguous placed tag let in, and tags placed from the
    views they have."""
    placed = dict(seeds)
    cameras: dict[int, np.ndarray] = {}
    by_index = {kf.index: kf for kf in keyframes}
    tag_keyframes: dict[int, list[int]] = {}
    for kf in keyframes:
        for i in kf.tags:
            tag_keyframes.setdefault(i, []).append(kf.index)
    candidates = {k for i in seeds for k in tag_keyframes.get(i, [])}
    views: dict[int, list[tuple[np.ndarray, TagDetection]]] = {}
    allow_ambiguous = False
    while candidates:
        ready = []
        for k in candidates:
            known = [d for i, d in by_index[k].tags.items() if i in placed]
            if len(known) >= 2 or allow_ambiguous or known[0].ambiguity <= config.max_ambiguity:
                ready.append((len(known), k))
        localized = False
        for _, k in sorted(ready, reverse=True):
            map_T_camera = localize_camera(camera, by_index[k], placed)
            candidates.discard(k)
            if map_T_camera is None:
                continue
            cameras[k] = map_T_camera
            localized = True
            for i, d in by_index[k].tags.items():
                if i not in placed:
                    views.setdefault(i, []).append((map_T_camera, d))
        for tag_id in list(views):
            # while more views may come, a tag waits for views that agree (one camera
            # placed on a wrong twin puts its tags, and the chain beyond, metres off)
            waiting = localized and bool(candidates)
            map_T_tag = choose_tag_pose(views[tag_id], config.max_ambiguity, waiting, placed)
            if map_T_tag is None and waiting:
                continue
            views.pop(tag_id)
            if map_T_tag is not None:
                placed[tag_id] = map_T_tag
                candidates.update(k for k in tag_keyframes[tag_id] if k not in cameras)
        if localized:
            allow_ambiguous = False
        elif not allow_ambiguous:
            allow_ambiguous = True
        else:
            break
    return Poses(cameras, placed)
