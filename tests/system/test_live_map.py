"""``tagdock agent --live-map`` end to end: the agent in a thread on simulated
datasets, its mapping process, a real Zenoh subscriber receiving ``live_map``, the
fake ArduSub on UDP; maps and poses against the simulator's truth.

- a cold start with no map on one pass of the tank_corner path: fixes, the live map
  against the truth and the batch map, poses after alignment; a restart resumes it;
- with the autopilot's attitude and depth the live map is gravity-aligned, and live
  corrections past --live-map-reset-m step MAVLink's reset_counter;
- a topside map replaces the live map and becomes its start; a corrupt persisted live
  map is set aside and mapping starts fresh.
"""

from __future__ import annotations

import json
import logging
import math
import socket
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from onboard.livemap import live_map_path
from tagdock.dataset import DatasetWriter, open_dataset
from tagdock.evaluate import map_error, trajectory_error
from tagdock.mapping.batch import build_map
from tagdock.mapping.keyframes import dataset_frames
from tagdock.messages import PoseMsg
from tagdock.signing import parse_envelope
from tagdock.tagmap import TagMap, loads_map
from tests.onboard.test_agent import AgentThread, Listener, agent_values, restamped, versioned
from tests.support import FakeArduSub, free_port

pytestmark = pytest.mark.slow


class LiveListener(Listener):
    """The topside-like peer, also collecting the live maps."""

    def __init__(self) -> None:
        super().__init__()
        self.live_maps: list[TagMap] = []
        self._subs.append(
            self.session.declare_subscriber("tagdock/rov/live_map", self._on_live_map)
        )

    def _on_live_map(self, sample) -> None:
        self.live_maps.append(loads_map(sample.payload.to_bytes()))


@pytest.fixture
def listener():
    peer = LiveListener()
    yield peer
    peer.close()


@pytest.fixture(scope="module")
def one_pass(sim_dataset) -> Path:
    """One pass of the tank_corner path: 200 frames at 640x480, 10 fps. In this one
    (seed 3) the lowest id in the first frames is a tag 2.9 m away: a frame anchored
    on it put the first fixes 10-16 cm off (34 mm RMSE over the pass)."""
    return sim_dataset("tank_corner", 200, seed=3)


def tilt_deg(truth_T_estimate: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip(truth_T_estimate[2, 2], -1.0, 1.0)))


@pytest.mark.timeout(300)
def test_cold_start_on_one_pass_of_the_tank_corner(one_pass, listener, tmp_path):
    ds = open_dataset(one_pass)
    values = agent_values(
        listener,
        tmp_path,
        source=str(one_pass),
        realtime=True,
        live_map=True,
        record=tmp_path / "run.mcap",  # every frame's pose (Zenoh may drop some under load)
        record_image_rate=0.0,
    )
    with AgentThread(**values) as agent:
        assert agent.join(120) == 0
    rec = open_dataset(tmp_path / "run.mcap")
    poses = sorted((PoseMsg.model_validate(p) for p in rec.extra["poses"]), key=lambda p: p.frame)
    assert [p.frame for p in poses] == list(range(len(ds.frames)))
    seen = {d["frame"]: len(d["tags"]) for d in rec.detections}
    pair = min(f for f, n in seen.items() if n >= 2)
    with_tags = [p for p in poses if p.frame >= pair and seen[p.frame] > 0]
    fixes = [p for p in with_tags if p.status == "fix"]
    # measured: 195 of 200 (the first frames wait for the first map)
    assert len(fixes) >= 0.95 * len(with_tags), [(p.frame, p.reason) for p in poses[:12]]

    # the live map after one pass, against the truth and against the batch map
    assert listener.wait(lambda: bool(listener.live_maps))
    final = listener.live_maps[-1]
    acc = map_error(final, ds.map_gt)
    batch = map_error(build_map(dataset_frames(ds), ds.camera).tag_map, ds.map_gt)
    assert acc.missing == []
    # measured: 0.35 mm, the batch map 0.27 mm
    assert acc.position_mean < 0.005 and acc.position_mean < 2 * batch.position_mean
    assert all(final[j].covariance is not None for j in final.ids)
    # the anchor holds the frame through every re-optimization
    anchor = final.extra["live_map"]["anchor"]
    for m in listener.live_maps:
        np.testing.assert_allclose(m[anchor].map_T_tag, np.eye(4), atol=1e-5)
    # poses after one rigid alignment, the 5 mm: measured 1.0 mm over the pass
    # (0.97 mm after the first 20 fixes); anchored on the lowest id, 34 mm (12.5 mm)
    estimate = [(p.stamp, p.map_T_camera()) for p in fixes]
    aligned = trajectory_error(estimate, ds.groundtruth)
    assert aligned.position_rmse < 0.005
    assert trajectory_error(estimate[20:], ds.groundtruth).position_rmse < 0.003
    # the fixes' covariances take in the young map's: measured, the first fixes' 12-15 mm
    # errors have sigmas of 7-10 mm (1.5-2 mm while maps came without the tags')
    sigma = np.array([math.sqrt(np.trace(np.asarray(p.covariance)[3:, 3:])) for p in fixes])
    assert np.mean(aligned.position_errors > 3 * sigma) < 0.05, list(
        zip(1000 * aligned.position_errors[:20], 1000 * sigma[:20], strict=True)
    )
    status = [s for s in listener.status if s.live_map is not None]
    last = status[-1].live_map
    assert last.tags == 12 and last.published >= 5 and last.error is None
    assert last.keyframes_mapped + last.keyframes_skipped >= 40
    assert status[-1].map_version is None and status[-1].counters.get("maps_accepted", 0) == 0
    stored = loads_map(live_map_path(agent.settings).read_text())
    assert stored.ids == final.ids

    # a restart resumes the stored live map: fixes from the first frame, same frame
    listener.poses.clear()
    short = restamped(one_pass, tmp_path / "short", dt=0.1)
    rows = (short / "frames.csv").read_text().splitlines()[:13]
    (short / "frames.csv").write_text("\n".join(rows) + "\n")
    with AgentThread(**{**values, "source": str(short)}) as again:
        assert again.join(60) == 0
    assert listener.wait(lambda: len(listener.poses) == 12)
    assert all(p.status == "fix" for p in listener.poses)


def steady_dataset(out: Path, frames: int = 48) -> tuple[Path, np.ndarray]:
    """The tank corner's walls (its floor tags taken out, so that every tag's frame,
    the anchor's too, is 90 degrees off gravity) seen from a camera that keeps its
    orientation (looking at the corner, 20 degrees down) while it slides sideways at
    one height: the autopilot's attitude and depth stay the same. Returns the folder
    and map_T_camera's rotation."""
    from tagdock.sim import get_scene, render
    from tagdock.sim.trajectory import look_at

    scene = get_scene("tank_corner")
    walls = {i: t for i, t in scene.tag_map.tags.items() if abs(t.map_T_tag[2, 2]) < 0.5}
    scene = replace(scene, tag_map=replace(scene.tag_map, tags=walls))
    centre, target = np.array([2.3, 2.3, 1.2]), np.array([0.75, 0.75, 0.45])
    R = look_at(centre, target)[:3, :3]
    side = np.cross(R[:, 2], [0.0, 0.0, 1.0])
    writer = DatasetWriter(out, scene.camera_for(640, 480), scene.spec)
    camera = scene.camera_for(640, 480)
    for k in range(frames):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre + side * (0.5 * k / (frames - 1) - 0.25)
        rng = np.random.default_rng([7, k])
        writer.add(0.1 * k, render(scene, camera, T, rng), T)
    writer.close(scene.tag_map)
    return out, R


@pytest.mark.timeout(300)
def test_attitude_makes_the_live_map_gravity_aligned_and_corrections_step_reset_counter(
    listener, tmp_path
):
    from tagdock.vehicle import euler_from_rotation, make_body_T_camera, make_ned_T_map

    source, map_R_camera = steady_dataset(tmp_path / "steady")
    ned_R_body = (
        make_ned_T_map()[:3, :3] @ map_R_camera @ make_body_T_camera()[:3, :3].T
    )  # forward-looking mount, map +x north
    port = free_port(socket.SOCK_DGRAM)
    values = agent_values(
        listener,
        tmp_path,
        source=str(source),
        realtime=True,
        live_map=True,
        mavlink=f"udpout:127.0.0.1:{port}",
        live_map_reset_m=0.001,  # so that early updates count as corrections
    )
    ardusub = FakeArduSub(port, attitude=euler_from_rotation(ned_R_body), depth=2.0)
    with ardusub as fake, AgentThread(**values) as agent:
        assert agent.join(120) == 0
    ds = open_dataset(source)
    final = listener.live_maps[-1]
    acc = map_error(final, ds.map_gt)
    assert final.gravity_aligned and len(acc.ids) >= 8
    assert tilt_deg(acc.truth_T_estimate) < 0.5  # measured 0.05; the anchor's frame: 90
    assert tilt_deg(ds.map_gt[final.extra["live_map"]["anchor"]].map_T_tag) > 45
    status = [s for s in listener.status if s.live_map is not None][-1]
    assert status.live_map.vehicle_priors == "on" and status.live_map.gravity_aligned
    vpe = fake.of_type("VISION_POSITION_ESTIMATE")
    assert vpe and status.live_map.corrections >= 1
    counters = [m.reset_counter for m in vpe]
    assert counters == sorted(counters) and counters[-1] == status.live_map.corrections


@pytest.mark.timeout(300)
def test_a_topside_map_replaces_the_live_map_and_a_corrupt_one_is_set_aside(
    one_pass, listener, tmp_path, caplog
):
    path = tmp_path / "state" / "live-map-rov.json"
    path.parent.mkdir(parents=True)
    path.write_text('{"format": "tagdock-map", "tags": [')
    slow = restamped(one_pass, tmp_path / "slow", dt=0.1)
    values = agent_values(
        listener, tmp_path, source=str(slow), realtime=True, live_map=True, status_rate=5.0
    )
    with caplog.at_level(logging.WARNING, logger="tagdock.agent"), AgentThread(**values) as agent:
        assert listener.wait(lambda: len(listener.poses) >= 1)
        assert listener.poses[0].reason == "no_map"  # fresh: nothing resumed
        assert listener.wait(lambda: len(listener.live_maps) >= 2, 30)
        # the topside's map, in another frame: the live map grows from it now
        truth = json.loads((one_pass / "map_gt.json").read_text())
        listener.push_map(versioned(one_pass / "map_gt.json", 7))
        assert listener.wait(lambda: any(s.map_version == 7 for s in listener.status))
        n = len(listener.live_maps)
        assert listener.wait(lambda: len(listener.live_maps) >= n + 2, 30)
        agent.stop.set()
    warnings = [r.getMessage() for r in caplog.records if "set aside" in r.getMessage()]
    assert len(warnings) == 1 and str(path) in warnings[0]
    assert path.with_name(path.name + ".corrupt").is_file()
    final = listener.live_maps[-1]
    assert final.extra["metadata"]["version"] == 7  # grown from version 7
    for tag in truth["tags"]:  # in the topside's frame, where its tags are
        assert np.linalg.norm(final[tag["id"]].position - np.array(tag["position"])) < 0.003
    last = [s for s in listener.status if s.live_map is not None][-1]
    assert last.map_version == 7 and last.counters["maps_accepted"] == 1


@pytest.mark.timeout(300)
def test_the_operator_adopts_the_live_map_and_the_vehicle_grows_from_it(one_pass, tmp_path):
    from tests.support import wait_for
    from tests.topside.support import make_settings, topside_server

    settings = make_settings(tmp_path / "topside")
    with topside_server(settings) as (srv, client):
        trust_key = tmp_path / "topside.key.pub"  # the agent verifies what the topside signs
        trust_key.write_bytes(client.get("/api/signing-key").content)
        values = {
            "connect": [settings.listen[0]],
            "state_dir": tmp_path / "state",
            "wait_subscriber": 10.0,
            "image_rate": 0.0,
            "source": str(one_pass),
            "realtime": True,
            "live_map": True,
            "status_rate": 5.0,
            "trust_key": trust_key,
        }
        with AgentThread(**values) as agent:
            assert wait_for(lambda: client.get("/api/live_map").status_code == 200, 60)
            assert wait_for(lambda: client.get("/api/live_map/info").json()["tags"] >= 9, 30)
            reply = client.post("/api/live_map/adopt")
            assert reply.status_code == 200, reply.text
            version = reply.json()["version"]

            def vehicle_status():
                return client.get("/api/status").json()["vehicles"]["rov"]["status"] or {}

            assert wait_for(lambda: vehicle_status().get("map_version") == version, 30)
            assert vehicle_status()["map_trusted"] is True
            assert vehicle_status()["counters"]["maps_accepted"] == 1  # live maps never count
            received = srv.topside.link.stats.received["live_map"]
            assert wait_for(lambda: srv.topside.link.stats.received["live_map"] > received + 1, 30)
            info = client.get("/api/live_map/info").json()
            agent.stop.set()
    # the vehicle's live map now grows from the adopted version, in its frame
    assert info["start_version"] == version and info["current_version"] == version
    assert info["moved_max_m"] < 0.005
    # stored as the signed envelope it came in, as every operator's map
    envelope = parse_envelope((tmp_path / "state" / "map-rov.json").read_bytes())
    assert envelope.kind == "map" and envelope.vehicle == "rov"
    assert loads_map(envelope.payload).extra["metadata"]["version"] == version
