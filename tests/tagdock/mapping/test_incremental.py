"""The incremental iSAM2 Mapper: against the batch map, with a prior map, misreads,
a tag that moves, bad corners, and old tags moving with a re-optimization.
"""

from __future__ import annotations

import gzip
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from tagdock.camera import CameraModel, parse_camera
from tagdock.detect import TagDetection, mean_side_px, tag_pose_ippe
from tagdock.evaluate import map_error
from tagdock.geometry import make_transform
from tagdock.mapping import incremental
from tagdock.mapping.batch import build_map
from tagdock.mapping.config import MappingConfig
from tagdock.mapping.incremental import Mapper
from tagdock.mapping.initialize import pinning_sigma
from tagdock.mapping.keyframes import KeyframeSelector, by_id
from tagdock.tagmap import Tag, TagMap, parse_map
from tests.tagdock.mapping.synthetic import (
    CAMERA,
    corner_scene,
    detect_synthetic,
    look_at,
    sweep,
    synthetic_frames,
    wall_tag,
)


def test_mapper_rejects_misreads(corner_frames):
    """Misreads as random ids. (The incremental Mapper has no hindsight: a misread
    repeated at the same place in a tag's first views would win its vote.)"""
    truth = corner_scene()
    rng = np.random.default_rng(5)
    frames = []
    corrupted = 0
    for k, (stamp, tags) in enumerate(corner_frames):
        if k % 10 == 5 and len(tags) >= 3:
            wrong = int(rng.choice(sorted(set(truth.ids) - {d.id for d in tags})))
            d = tags[-1]
            misread = TagDetection(
                wrong, d.corners, d.size, d.camera_T_tag, d.camera_T_tag_alt,
                d.reprojection_error, d.reprojection_error_alt, d.side_px,
            )  # fmt: skip
            tags = [*tags[:-1], misread]
            corrupted += 1
        frames.append((stamp, tags))
    mapper = Mapper(CAMERA, MappingConfig(keyframe_pixels=0.0))
    for stamp, tags in frames:
        mapper.add_frame(stamp, tags)
    acc = map_error(mapper.current_map(), truth)
    assert acc.missing == []
    assert acc.position_max < 0.01, acc.position_errors
    assert len(mapper.report()["rejected"]) >= corrupted // 2


def test_a_tag_that_moves_does_not_drag_the_map():
    """Half way, tag 4 is knocked 3 cm sideways: its new views are outliers to the map
    (the other tags in the same keyframes disagree with them) and are taken out after
    their update, so the map stays the batch map of the tags where they were."""
    truth = corner_scene()
    poses = sweep(200)
    knocked = make_transform(np.eye(3), [0.03, 0, 0]) @ truth[4].map_T_tag
    moved = truth.with_tags({**truth.tags, 4: Tag(4, 0.15, knocked)})
    frames = synthetic_frames(truth, poses[:100], seed=1) + [
        (stamp + 10.0, tags) for stamp, tags in synthetic_frames(moved, poses[100:], seed=2)
    ]
    after = sum(1 for s, tags in frames if s > 10.0 and len(tags) >= 2 and 4 in by_ids(tags))
    mapper = Mapper(CAMERA, MappingConfig())
    for stamp, tags in frames:
        mapper.add_frame(stamp, tags)
    acc = map_error(mapper.current_map(), truth)
    # measured: 0.57 mm for tag 4 and 0.66 mm at most (15 mm for tag 4, 5 mm for its
    # neighbours, when its new views stay in the graph)
    assert acc.missing == [] and acc.position_max < 0.0015, acc.position_errors
    rejected = [r for r in mapper.report()["rejected"] if r["tag"] == 4]
    assert after >= 15 and len(rejected) >= after - 3
    assert all(r["reprojection_px"] > 8.0 for r in rejected)  # 3 cm at about 2 m


def recorded_pass(data_dir: Path) -> tuple[CameraModel, TagMap, list]:
    """One rendered pass of tank_corner (seed 8) as the detector saw it."""
    path = data_dir / "sim" / "tank_corner_seed8_detections.json.gz"
    doc = json.loads(gzip.decompress(path.read_bytes()))
    camera = parse_camera(doc["camera"])
    frames = []
    for stamp, tags in doc["frames"]:
        detections = []
        for tag_id, size, corners, sigma in tags:
            c = np.reshape(corners, (4, 2))
            best, alt, err, err_alt = tag_pose_ippe(c, size, camera)
            detection = TagDetection(tag_id, c, size, best, alt, err, err_alt, mean_side_px(c))
            detections.append(replace(detection, corner_sigma_px=sigma or None))
        frames.append((stamp, detections))
    return camera, parse_map(doc["map_gt"]), frames


def test_a_tag_placed_on_its_wrong_twin_is_turned_when_its_views_vote_again(data_dir, monkeypatch):
    """In this pass tag 4, 20 px wide, is seen first from one place, and its early
    views (two of them looking unambiguous) agree on its wrong IPPE twin, 37 degrees
    off: it is placed there, and its later views are rejected against it. After
    REVOTE_VIEWS of them its views vote again and turn it; without that it stays."""
    camera, truth, frames = recorded_pass(data_dir)

    def run() -> Mapper:
        mapper = Mapper(camera, MappingConfig())
        selector = KeyframeSelector(mapper.config)
        for stamp, tags in frames:
            if selector.accept(by_id(tags)):
                mapper.add_keyframe(stamp, tags)
        return mapper

    mapper = run()
    acc = map_error(mapper.current_map(settle=False), truth)
    [revote] = mapper.report()["revoted"]
    assert revote["tag"] == 4 and revote["turned_deg"] > 20 and revote["views_taken_in"] >= 4
    # measured: 0.59 mm mean, tag 4 0.6 mm and 0.3 degrees (the batch map: 0.48 mm)
    assert acc.rotation_errors_deg[acc.ids.index(4)] < 1.0 and acc.position_max < 0.0015
    assert len([r for r in mapper.report()["rejected"] if r["tag"] == 4]) <= 10

    monkeypatch.setattr(incremental, "REVOTE_VIEWS", 10**6)
    stuck = map_error(run().current_map(settle=False), truth)
    assert stuck.rotation_errors_deg[stuck.ids.index(4)] > 20  # measured 37


def by_ids(tags: list[TagDetection]) -> set[int]:
    return {d.id for d in tags}


def test_bad_corners_are_taken_out_after_their_update(corner_frames):
    """One corner of a tag 8 px off (within the misread gate of 20 px): the estimate
    after the update shows it, and the measurement leaves the graph."""
    truth = corner_scene()
    frames, bad = [], 0
    for k, (stamp, tags) in enumerate(corner_frames):
        if k % 7 == 3 and len(tags) >= 4:
            d = tags[1]
            corners = d.corners + np.array([[7.0, -5.0], [0, 0], [0, 0], [0, 0]])
            best, alt, err, err_alt = tag_pose_ippe(corners, d.size, CAMERA)
            tags = [tags[0], TagDetection(d.id, corners, d.size, best, alt, err, err_alt, 1.0)]
            tags += corner_frames[k][1][2:]
            bad += 1
        frames.append((stamp, tags))
    mapper = Mapper(CAMERA, MappingConfig(keyframe_pixels=0.0))
    for stamp, tags in frames:
        mapper.add_frame(stamp, tags)
    report = mapper.report()
    assert bad >= 20 and len(report["rejected"]) == bad
    assert report["measurements"] == sum(len(t) for _, t in frames if len(t) >= 2) - bad
    assert map_error(mapper.current_map(), truth).position_max < 0.001


def test_mapper_agrees_with_batch(corner_frames):
    truth = corner_scene()
    mapper = Mapper(CAMERA, MappingConfig())
    maps = []
    for k, (stamp, tags) in enumerate(corner_frames):
        mapper.add_frame(stamp, tags)
        if k == 15:
            maps.append(mapper.current_map())
    incremental = mapper.current_map()
    batch = build_map(corner_frames, CAMERA).tag_map
    assert incremental.ids == batch.ids == truth.ids
    # batch mapping anchors on the lowest id, the Mapper on the tag that pins its first
    # cameras best: the same map in another frame
    assert map_error(incremental, batch).position_max < 0.001
    assert all(incremental[j].covariance is not None for j in truth.ids)
    assert map_error(incremental, truth).position_mean < 0.002
    # half way, fewer tags; by the end every tag, and the early ones moved with the rest
    assert len(maps[0]) < len(incremental)
    report = mapper.report()
    json.dumps(report)
    assert report["timings"]["updates"] > 0


def test_mapper_with_prior_map(corner_frames):
    from tagdock.tagmap import Dock

    truth = corner_scene()
    dock = Dock("plate", make_transform(np.eye(3), [0.2, 0.5, 0.9]), 1.0, 0.02, 2.0)
    prior = TagMap({j: truth[j] for j in (0, 2, 6, 11)}, docks=(dock,))
    mapper = Mapper(CAMERA, MappingConfig(), prior=prior)
    for stamp, tags in corner_frames:
        mapper.add_frame(stamp, tags)
    out = mapper.current_map()
    assert out.ids == truth.ids
    assert out.docks == (dock,)  # the prior's frame is kept, and its docks with it
    for j in truth.ids:  # in the prior's frame, no alignment
        assert np.linalg.norm(out[j].position - truth[j].position) < 0.006, j


def test_mapper_moves_old_tags_after_reoptimization():
    """Tags are variables of the same graph as the cameras: a later view that pins
    the far tags also corrects the earlier estimate of tags placed with drift."""
    truth = corner_scene()
    frames = synthetic_frames(truth, sweep(200), noise_px=0.6, seed=9)
    mapper = Mapper(CAMERA, MappingConfig())
    for stamp, tags in frames[:100]:
        mapper.add_frame(stamp, tags)
    early = mapper.current_map()
    for stamp, tags in frames[100:]:
        mapper.add_frame(stamp, tags)
    late = mapper.current_map()
    moved = [np.linalg.norm(late[j].position - early[j].position) for j in early.ids if j != 0]
    assert max(moved) > 1e-5
    assert map_error(late, truth).position_mean <= map_error(early, truth).position_mean + 1e-3


def test_how_well_a_tag_pins_the_camera_falls_as_the_cube_of_its_range():
    tag_map = TagMap({0: wall_tag(0, 0.0, 1.0)})  # on the wall y = 2
    sigma = {}
    for range_m in (1.0, 2.0):
        pose = look_at(np.array([0.05, 2.0 - range_m, 1.0]), np.array([0.0, 2.0, 1.0]))
        [d] = detect_synthetic(CAMERA, tag_map, pose, np.random.default_rng(0), noise_px=0.0)
        sigma[range_m] = pinning_sigma(CAMERA, d)
    assert 6.0 < sigma[2.0] / sigma[1.0] < 10.0  # measured 8.0
    # measured 0.19 m at 1 px corner noise: a frontal tag's tilt is poorly seen
    assert 0.05 < sigma[1.0] < 0.5


def test_a_map_without_a_prior_is_anchored_on_a_near_tag_that_stays_in_view():
    """The lowest ids are 2.8 m away, tag 6 is near but leaves the view after the
    first frame: the anchor is one of the near tags that stay (5 or 7). A far anchor
    would pass its orientation error, times the range, to every early fix; one that
    leaves would hold every keyframe back until it is seen again."""
    far = {j: wall_tag(j, x, 1.2, y=2.8) for j, x in ((0, -0.5), (1, 0.5), (2, 0.0))}
    near = {5: wall_tag(5, 0.15, 0.75, y=1.0), 6: wall_tag(6, -0.25, 0.95, y=1.25)}
    truth = TagMap({**far, **near, 7: wall_tag(7, -0.2, 0.7, y=1.1)})
    poses = [
        look_at(np.array([0.02 * k, 0.0, 0.9 + 0.005 * k]), np.array([0.0, 2.8, 1.0]))
        for k in range(10)
    ]
    frames = [
        (stamp, [d for d in tags if d.id != 6 or k == 0])
        for k, (stamp, tags) in enumerate(synthetic_frames(truth, poses, seed=3))
    ]
    assert {d.id for d in frames[0][1]} == {0, 1, 2, 5, 6, 7}
    mapper = Mapper(CAMERA, MappingConfig(keyframe_pixels=0.0))
    for stamp, tags in frames:
        mapper.add_frame(stamp, tags)
    assert mapper.anchor in (5, 7)
    tag_map = mapper.current_map()
    np.testing.assert_allclose(tag_map[mapper.anchor].map_T_tag, np.eye(4), atol=1e-9)
