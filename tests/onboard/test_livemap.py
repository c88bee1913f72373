"""onboard.livemap: keyframes into the real mapping process and maps back, the frame
held by the anchor, keyframes skipped when the mapper is behind, a topside map as
the new start, corrections, the persisted live map (resumed, corrupt, another start),
and a mapping process that dies. Detections are synthetic (tests.tagdock.mapping)."""

from __future__ import annotations

import json
import logging
import os
import signal
import time
from dataclasses import replace

import numpy as np
import pytest

from onboard.livemap import LastFix, LiveMap, live_map_path
from onboard.settings import make_settings
from tagdock.evaluate import map_error
from tagdock.geometry import make_transform
from tagdock.mapping.batch import build_map
from tagdock.tagmap import Tag, TagMap, loads_map
from tagdock.vehicle import Attitude
from tests.support import wait_for
from tests.tagdock.mapping.synthetic import (
    CAMERA,
    corner_scene,
    floor_chain_scene,
    sweep,
    synthetic_frames,
    tilt_deg,
)

FAMILY = "tag36h11"


@pytest.fixture(scope="module")
def corner():
    """(truth, 160 frames sweeping the tank corner, 0.3 px corner noise)."""
    truth = corner_scene()
    return truth, synthetic_frames(truth, sweep(160), seed=4)


def settings_for(tmp_path, **extra):
    return make_settings({"state_dir": tmp_path / "state", "live_map": True, **extra})


def feed(live: LiveMap, frames, samples=None, pace: float = 0.0) -> list:
    """Offer every frame (with its attitude and depth, if given), polling between them
    as the agent loop does; then wait for the published map of the last keyframe."""
    snapshots = []
    for n, (stamp, tags) in enumerate(frames):
        attitude, depth = (None, None) if samples is None else samples[n]
        live.offer(stamp, tags, CAMERA, FAMILY, attitude, depth)
        if (snapshot := live.poll()) is not None:
            snapshots.append(snapshot)
        if pace:
            time.sleep(pace)

    def settled() -> bool:
        if (snapshot := live.poll()) is not None:
            snapshots.append(snapshot)
        state = live.state()
        last = snapshots[-1] if snapshots else None
        if state.backlog or last is None or last.text is None:
            return False
        return json.loads(last.text)["live_map"]["keyframes"] == state.keyframes_mapped

    assert wait_for(settled, timeout=60.0), live.state()
    return snapshots


def test_keyframes_become_the_batch_map_and_the_anchor_holds_the_frame(corner, tmp_path):
    truth, frames = corner
    with LiveMap(settings_for(tmp_path, live_map_backlog=1000), None, False) as live:
        snapshots = feed(live, frames)
        state = live.state()
    assert state.state == "mapping" and state.error is None
    assert state.keyframes_skipped == 0 and state.keyframes == state.keyframes_mapped > 40
    assert state.mapper_rss_mb > 0 and state.update_p95_ms is not None
    final = loads_map(snapshots[-1].text)
    acc = map_error(final, truth)
    batch = map_error(build_map(frames, CAMERA).tag_map, truth)
    assert acc.missing == [] and acc.position_mean < 2 * batch.position_mean  # measured 1.0x
    assert all(final[j].covariance is not None for j in final.ids)
    info = final.extra["live_map"]
    assert info["start"] == "none" and info["vehicle"] == "rov"
    # the anchor (the map says which) stays the identity: no frame jumps
    anchor = info["anchor"]
    for snapshot in snapshots:
        np.testing.assert_allclose(snapshot.tag_map[anchor].map_T_tag, np.eye(4), atol=1e-5)
    # maps that placed a tag come at once, the published ones with their JSON; every
    # one with the tags' covariances (the localizer's noise takes them in)
    assert any(s.text is None for s in snapshots) and sum(1 for s in snapshots if s.text) >= 1
    for snapshot in snapshots:
        assert all(snapshot.tag_map[j].covariance is not None for j in snapshot.tag_map.ids)
    # persisted as published, and resumed by the next start: its frame kept
    assert loads_map(live_map_path(live.settings).read_text()).ids == final.ids
    again = LiveMap(live.settings, None, False)
    assert again.resumed is not None and again.current.ids == truth.ids
    np.testing.assert_allclose(again.current[anchor].map_T_tag, np.eye(4), atol=1e-5)


def test_the_mapper_takes_the_autopilots_attitude_and_depth(tmp_path):
    truth, frames, vehicle = floor_chain_scene(step=0.02)
    samples = []
    for stamp, _ in frames:
        sample = vehicle.attitude[np.argmin(np.abs(vehicle.attitude[:, 0] - stamp))]
        depth = vehicle.depth[np.argmin(np.abs(vehicle.depth[:, 0] - stamp))]
        samples.append((Attitude(*sample[1:]), float(depth[1])))
    settings = settings_for(
        tmp_path,
        live_map_backlog=1000,
        camera_position=[0.2, 0.0, 0.1],
        camera_rpy_deg=[0.0, -90.0, 0.0],
        live_map_attitude_sigma_deg=0.2,
        live_map_depth_sigma_m=0.005,
    )
    with LiveMap(settings, None, attitude=True) as live:
        snapshots = feed(live, frames, samples)
        state = live.state()
    final = snapshots[-1].tag_map
    acc = map_error(final, truth)
    assert state.vehicle_priors == "on" and state.gravity_aligned and final.gravity_aligned
    assert len(acc.ids) == 10 and tilt_deg(acc.truth_T_estimate) < 1.0  # the anchor is 8 off
    assert acc.position_mean < 0.004  # measured 2.1 mm (5.7 mm without the priors)
    # without --mavlink (no attitude) the same settings take no priors
    assert not LiveMap(settings, None, attitude=False).uses_vehicle


def test_keyframes_are_skipped_while_the_mapper_is_behind(corner, tmp_path):
    _, frames = corner
    with LiveMap(settings_for(tmp_path, live_map_backlog=1), None, False) as live:
        for stamp, tags in frames:  # as fast as the loop can offer them
            live.offer(stamp, tags, CAMERA, FAMILY)
        behind = live.state()
        assert wait_for(lambda: live.poll() is not None or live.state().backlog == 0, 30)
        assert wait_for(lambda: (live.poll(), live.state().backlog)[1] == 0, 30)
        after = live.state()
    assert behind.state == "behind" and behind.keyframes_skipped > 0
    assert behind.keyframes + behind.keyframes_skipped > 40
    assert after.state in ("mapping", "waiting")
    assert after.keyframes_skipped == behind.keyframes_skipped


def test_past_the_keyframe_cap_only_new_tags_are_mapped(corner, tmp_path):
    truth, frames = corner
    settings = settings_for(tmp_path, live_map_backlog=1000, live_map_max_keyframes=20)
    with LiveMap(settings, None, False) as live:
        final = feed(live, frames)[-1].tag_map
        state = live.state()
    assert state.keyframes_capped > 20 and state.keyframes_skipped == 0
    assert 20 < state.keyframes < 20 + state.keyframes_capped  # new tags still came in
    assert final.ids == truth.ids and map_error(final, truth).position_mean < 0.002


def test_a_topside_map_becomes_the_start_and_keeps_its_frame(corner, tmp_path):
    truth, frames = corner
    away = make_transform(np.eye(3), [5.0, -2.0, 0.5])  # the topside's frame
    start = TagMap({j: replace(truth[j], map_T_tag=away @ truth[j].map_T_tag) for j in (0, 4)})
    with LiveMap(settings_for(tmp_path, live_map_backlog=1000), None, False) as live:
        before = feed(live, frames[:40])[-1].tag_map
        live.restart(start)
        assert live.current is start
        snapshots = feed(live, frames[40:])
    final = snapshots[-1].tag_map
    seen_after = {d.id for _, tags in frames[40:] if len(tags) >= 2 for d in tags}
    assert set(start.ids) <= set(final.ids) <= seen_after | set(start.ids)
    assert len(final) >= 8 and set(before.ids) - set(final.ids)  # the live map was replaced
    # in the start's frame, no alignment: within a few mm of the truth moved there
    for j in final.ids:
        assert np.linalg.norm(final[j].position - (away @ truth[j].map_T_tag)[:3, 3]) < 0.005
    assert final.extra["live_map"]["start"] != "none"


def test_with_a_trust_key_the_operators_tags_stay_as_signed(corner, tmp_path):
    truth, frames = corner
    off = make_transform(np.eye(3), [0.004, 0.0, 0.0])  # the operator's tag 4, 4 mm off
    start = TagMap({0: truth[0], 4: replace(truth[4], map_T_tag=off @ truth[4].map_T_tag)})
    settings = settings_for(tmp_path, live_map_backlog=1000)
    with LiveMap(settings, start, False, trusted=True) as live:
        snapshots = feed(live, frames)
    for snapshot in snapshots:  # what the agent localizes with
        for j in start.ids:
            np.testing.assert_array_equal(snapshot.tag_map[j].map_T_tag, start[j].map_T_tag)
    final = snapshots[-1].tag_map
    assert set(final.ids) == set(truth.ids) and map_error(final, truth).position_mean < 0.003
    # the mapper's own estimate (published, for the operator to adopt) moved tag 4
    published = loads_map(snapshots[-1].text)
    assert np.linalg.norm(published[4].position - start[4].position) > 0.001
    # resumed after a restart, the signed tags still hold
    again = LiveMap(settings, start, False, trusted=True)
    assert again.resumed is not None
    np.testing.assert_array_equal(again.current[4].map_T_tag, start[4].map_T_tag)


def test_a_correction_past_the_threshold_is_told(corner, tmp_path):
    from tagdock.localize import Localizer

    truth, frames = corner
    _, tags = frames[50]
    fix = Localizer(CAMERA).localize(tags, truth)
    assert fix.ok
    live = LiveMap(settings_for(tmp_path, live_map_reset_m=0.02), None, False)
    last = LastFix(CAMERA, tags, fix.map_T_camera)

    def shifted(dx: float) -> TagMap:
        T = make_transform(np.eye(3), [dx, 0.0, 0.0])
        return TagMap({j: Tag(j, t.size, T @ t.map_T_tag) for j, t in truth.tags.items()})

    assert not live.moves_pose(shifted(0.001), last)
    assert not live.moves_pose(shifted(0.05), None)
    assert live.moves_pose(shifted(0.05), last)
    assert live.corrections == 1


def test_a_persisted_live_map_that_is_corrupt_or_of_another_start_is_set_aside(
    corner, tmp_path, caplog
):
    truth, _ = corner
    settings = settings_for(tmp_path)
    path = live_map_path(settings)
    path.parent.mkdir(parents=True)
    path.write_text('{"format": "tagdock-map", "version": 1, "tags": [{"id": 1, "size": -1')
    with caplog.at_level(logging.WARNING, logger="tagdock.agent"):
        live = LiveMap(settings, None, False)
    assert live.resumed is None and live.current is None
    assert not path.exists() and path.with_name(path.name + ".corrupt").is_file()
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(path) in warnings[0].getMessage()
    assert "\n" not in warnings[0].getMessage()
    # a valid live map grown from no start is not resumed over a given start map
    grown = replace(truth, extra={"live_map": {"start": "none"}})
    path.write_text(grown.dumps())
    start = TagMap({0: truth[0]})
    live = LiveMap(settings, start, False)
    assert live.resumed is None and live.current is start
    assert path.with_name(path.name + ".previous").is_file()
    path.write_text(grown.dumps())
    assert LiveMap(settings, None, False).resumed is not None
    assert LiveMap(settings.model_copy(update={"reset_map": True}), None, False).resumed is None


def test_a_mapping_process_that_dies_leaves_the_last_map_in_use(corner, tmp_path):
    _, frames = corner
    with LiveMap(settings_for(tmp_path, live_map_backlog=1000), None, False) as live:
        feed(live, frames[:60])
        last = live.current
        os.kill(live.pid, signal.SIGKILL)
        assert wait_for(lambda: (live.poll(), live.state().state)[1] == "failed", 10)
        assert not live.offer(*frames[70], CAMERA, FAMILY)
        state = live.state()
    assert "mapping process" in state.error and live.current is last and len(last) > 5
