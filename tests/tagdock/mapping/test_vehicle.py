"""Attitude and depth priors: a weak chain bends less (batch and incremental), a
wrong mount or clock is refused, and the samples are read from a recording.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tagdock.errors import MappingError
from tagdock.evaluate import map_error
from tagdock.mapping.batch import build_map
from tagdock.mapping.config import MappingConfig
from tagdock.mapping.incremental import Mapper
from tagdock.mapping.vehicle import VehicleSamples
from tests.tagdock.mapping.synthetic import (
    CAMERA,
    floor_chain_scene,
    tilt_deg,
)

PRIORS = {
    "none": MappingConfig(),
    "attitude": MappingConfig(attitude_sigma_deg=0.2),
    "depth": MappingConfig(depth_sigma_m=0.005),
    "both": MappingConfig(attitude_sigma_deg=0.2, depth_sigma_m=0.005),
}


def test_vehicle_priors_reduce_the_bending_of_a_weak_chain(floor_chain):
    truth, frames, vehicle = floor_chain
    results = {}
    for name, config in {
        "none": MappingConfig(),
        "attitude": MappingConfig(attitude_sigma_deg=0.2),
        "depth": MappingConfig(depth_sigma_m=0.005),
        "both": MappingConfig(attitude_sigma_deg=0.2, depth_sigma_m=0.005),
    }.items():
        result = build_map(frames, CAMERA, config, vehicle=vehicle)
        results[name] = (result, map_error(result.tag_map, truth))
    none = results["none"][1]
    assert len(none.ids) == 10 and none.position_mean > 0.008  # the geometry is weak
    for name, limit in (("attitude", 0.6), ("depth", 0.5), ("both", 0.35)):
        result, acc = results[name]
        assert len(acc.ids) == 10
        assert acc.position_mean < limit * none.position_mean, name
        vp = result.report["vehicle_priors"]
        assert vp["keyframes_with_attitude"] == result.report["keyframes"]
        # the map frame is gravity-aligned (z up), not the sloped anchor's
        assert tilt_deg(acc.truth_T_estimate) < 1.5, name
    assert results["both"][1].rotation_mean_deg < none.rotation_mean_deg
    vp = results["both"][0].report["vehicle_priors"]
    assert vp["attitude_factors"] == vp["depth_factors"] == results["both"][0].report["keyframes"]
    assert 0.05 < vp["attitude_residual_rms_deg"] < 0.4  # the 0.2-degree sample noise
    assert vp["depth_residual_rms_m"] < 0.01
    # without priors the frame is the anchor's, 8 degrees off gravity
    assert results["none"][0].report["vehicle_priors"] is None
    assert 7.0 < tilt_deg(none.truth_T_estimate) < 9.0


def test_vehicle_priors_refuse_a_wrong_extrinsic_or_clock(floor_chain):
    from tagdock.vehicle import make_body_T_camera

    truth, frames, vehicle = floor_chain
    config = MappingConfig(attitude_sigma_deg=0.2)
    forward = VehicleSamples(vehicle.attitude, vehicle.depth, make_body_T_camera())
    with pytest.raises(MappingError, match="disagree with the camera orientations"):
        build_map(frames, CAMERA, config, vehicle=forward)
    late = vehicle.attitude.copy()
    late[:, 0] += 1000.0  # wall-clock samples against sim-time frames
    shifted = VehicleSamples(late, vehicle.depth, vehicle.body_T_camera)
    with pytest.raises(MappingError, match="another clock"):
        build_map(frames, CAMERA, config, vehicle=shifted)
    with pytest.raises(MappingError, match="attitude samples"):
        build_map(frames, CAMERA, config)
    with pytest.raises(MappingError, match="not a prior map"):
        build_map(frames, CAMERA, config, prior=truth, vehicle=vehicle)
    with pytest.raises(MappingError, match="depth_sigma_m"):
        MappingConfig(depth_sigma_m=0.0)


@pytest.fixture(scope="module")
def denser_chain():
    """The floor chain with a frame every 2 cm: the incremental Mapper places a tag
    after four keyframe views of it, so each hand-over needs that many."""
    return floor_chain_scene(step=0.02)


def _incremental(frames, config, **kwargs) -> Mapper:
    """The Mapper over ``frames``; without a prior map anchored on the sloped tag 0,
    as batch mapping is (left to itself it would anchor on the tag that pins its
    first cameras best), so that the frame without priors is a tilted one."""
    if kwargs.get("prior") is None:
        config = replace(config, anchor=0)
    mapper = Mapper(CAMERA, config, **kwargs)
    for stamp, tags in frames:
        mapper.add_frame(stamp, tags)
    return mapper


def test_incremental_priors_reduce_the_bending_as_batch_ones_do(denser_chain):
    truth, frames, vehicle = denser_chain
    results = {}
    for name, config in PRIORS.items():
        mapper = _incremental(frames, config, vehicle=vehicle)
        tag_map = mapper.current_map()
        batch = build_map(frames, CAMERA, config, vehicle=vehicle).tag_map
        results[name] = (mapper, tag_map, map_error(tag_map, truth), map_error(batch, truth))
    none = results["none"][2]
    # measured: 5.7 mm without priors (batch 5.1), 1.9 / 3.0 / 2.1 mm with them
    assert len(none.ids) == 10 and none.position_mean > 0.004
    assert results["none"][0].report()["vehicle_priors"] is None
    assert not results["none"][1].gravity_aligned
    assert 7.0 < tilt_deg(none.truth_T_estimate) < 10.0  # the sloped anchor's frame
    for name, limit in (("attitude", 0.5), ("depth", 0.7), ("both", 0.5)):
        mapper, tag_map, acc, batch = results[name]
        assert len(acc.ids) == 10, name
        assert acc.position_mean < limit * none.position_mean, name
        assert acc.position_mean < 1.3 * batch.position_mean + 0.0005, name  # as good as batch
        assert tilt_deg(acc.truth_T_estimate) < 1.0, name  # gravity-aligned from the start
        assert tag_map.gravity_aligned, name
        vp = mapper.report()["vehicle_priors"]
        assert vp["state"] == "on" and vp["attitude_refused"] == 0
        assert vp["attitude_factors"] == mapper.report()["keyframes_used"]
    vp = results["both"][0].report()["vehicle_priors"]
    assert vp["depth_factors"] == vp["attitude_factors"]
    assert 0.05 < vp["attitude_residual_rms_deg"] < 0.4  # the 0.2-degree sample noise
    assert vp["depth_residual_rms_m"] < 0.01


def test_incremental_priors_refuse_a_wrong_mount_and_say_why_they_are_off(denser_chain):
    from tagdock.vehicle import make_body_T_camera

    truth, frames, vehicle = denser_chain
    config = MappingConfig(attitude_sigma_deg=0.2, depth_sigma_m=0.005)
    forward = VehicleSamples(vehicle.attitude, vehicle.depth, make_body_T_camera())
    with pytest.raises(MappingError, match="disagree with the camera orientations"):
        _incremental(frames, config, vehicle=forward)
    late = vehicle.attitude.copy()
    late[:, 0] += 1000.0  # another clock: no sample near any keyframe
    shifted = _incremental(
        frames, config, vehicle=VehicleSamples(late, vehicle.depth, vehicle.body_T_camera)
    )
    vp = shifted.report()["vehicle_priors"]
    assert "no attitude sample" in vp["state"] and vp["attitude_factors"] == 0
    assert not shifted.current_map().gravity_aligned
    assert 7.0 < tilt_deg(map_error(shifted.current_map(), truth).truth_T_estimate) < 10.0
    # a start map of unknown up takes no priors; a gravity-aligned one takes them
    start = truth.with_tags({j: truth[j] for j in (0, 1)})
    off = _incremental(frames, config, prior=start, vehicle=vehicle)
    assert "not gravity-aligned" in off.report()["vehicle_priors"]["state"]
    aligned = replace(start, extra={"gravity_aligned": True})
    on = _incremental(frames, config, prior=aligned, vehicle=vehicle)
    vp = on.report()["vehicle_priors"]
    assert vp["state"] == "on" and vp["attitude_factors"] > 50 and vp["depth_factors"] > 50
    assert on.current_map().gravity_aligned
    # a frame's own sample (what the agent hands over) takes the place of the lookup
    frame_samples = Mapper(CAMERA, replace(config, anchor=0))
    for stamp, tags in frames:
        frame_samples.add_frame(stamp, tags, vehicle.at(stamp, config.vehicle_max_dt))
    a, b = frame_samples.current_map(), _incremental(frames, config, vehicle=vehicle).current_map()
    assert a.ids == b.ids and all(np.allclose(a[j].position, b[j].position) for j in a.ids)


def test_vehicle_samples_from_a_recording(tmp_path):
    from tagdock.detect import TagSpec
    from tagdock.messages import DetectionsMsg
    from tagdock.recording import RecordingWriter, open_recording
    from tagdock.vehicle import make_body_T_camera, rotation_from_euler

    path = tmp_path / "rec.mcap"
    with RecordingWriter(path) as rec:
        rec.set_source(CAMERA, TagSpec(), camera_rpy_deg="[0, -90, 0]")
        rec.write_detections(DetectionsMsg.from_detections(1.0, 0, []))
        rec.write_attitude(1.02, 0.1, -0.05, 2.0)
        rec.write_attitude(0.98, 0.0, 0.0, 1.0)
        rec.write_depth(1.0, 2.5, "scaled_pressure2")
    vehicle = VehicleSamples.from_dataset(open_recording(path))
    assert np.allclose(vehicle.attitude, [[0.98, 0, 0, 1.0], [1.02, 0.1, -0.05, 2.0]])
    assert np.allclose(vehicle.depth, [[1.0, 2.5]])
    assert np.allclose(vehicle.body_T_camera, make_body_T_camera((0, 0, 0), (0, -90, 0)))
    assert "metadata" in vehicle.extrinsic_source
    # the nearest sample within the tolerance, else none
    expected = rotation_from_euler(0.1, -0.05, 2.0) @ vehicle.body_T_camera[:3, :3]
    assert np.allclose(vehicle.ned_R_camera(1.015, 0.01), expected)
    assert vehicle.ned_R_camera(1.5, 0.05) is None
    assert vehicle.camera_depth(1.0, 0.05) == pytest.approx(2.5)
