"""The live map routes: the vehicle's live map as received, beside the current
version, adopted as a new version that goes back to the vehicle; garbage on the
key kept out; the token guards adoption."""

from __future__ import annotations

import copy
import json

from cryptography.hazmat.primitives.serialization import load_pem_public_key

from tests.topside.support import (
    GOOD_MAP,
    VehiclePeer,
    make_settings,
    map_text,
    topside_server,
    wait_for,
)


def live_map(shift_m: float = 0.002) -> bytes:
    """The test map as an agent's live map: tag 0 moved, tag 5 added, its live_map note."""
    data = copy.deepcopy(GOOD_MAP)
    data["tags"][0]["position"] = [shift_m, 0.0, 0.0]
    data["tags"].append({**data["tags"][0], "id": 5, "position": [1.0, 0.0, 0.0]})
    data["gravity_aligned"] = True
    data["live_map"] = {
        "vehicle": "rov",
        "start": "none",
        "start_version": None,
        "keyframes": 42,
        "anchor": 0,
    }
    return json.dumps(data).encode()


def test_the_live_map_is_served_as_received_beside_the_current_version(server, vehicle):
    srv, client = server
    assert client.get("/api/live_map").status_code == 404
    assert client.get("/api/live_map/info").status_code == 404
    version = client.put("/api/map", content=map_text()).json()["version"]
    vehicle.put("live_map", b'{"format": "tagdock-map", "tags": 3}')  # garbage: counted
    wait_for(lambda: srv.topside.link.stats.garbage >= 1, what="the garbage count")
    body = live_map()
    vehicle.put("live_map", body)
    wait_for(lambda: client.get("/api/live_map").status_code == 200, what="the live map")
    reply = client.get("/api/live_map")
    assert reply.content == body and reply.headers["content-type"] == "application/json"
    info = client.get("/api/live_map/info").json()
    assert info["tags"] == 3 and info["keyframes"] == 42 and info["gravity_aligned"]
    assert info["current_version"] == version and info["start_version"] is None
    assert info["anchor"] == 0
    assert info["added"] == [5] and info["missing"] == []
    assert info["moved"][0]["id"] == 0 and abs(info["moved_max_m"] - 0.002) < 1e-9
    assert client.get("/api/live_map", params={"vehicle": "other"}).status_code == 404
    assert srv.topside.link.stats.received["live_map"] == 1


def test_adopting_the_live_map_makes_a_new_signed_version_sent_to_the_vehicle(tmp_path):
    settings = make_settings(tmp_path / "data", allow_vehicles=("auv",))
    with topside_server(settings) as (_, client):
        key = load_pem_public_key(client.get("/api/signing-key").content)  # --trust-key's
        vehicle = VehiclePeer(settings.listen[0], trust=key)
        other = VehiclePeer(settings.listen[0], "auv")
        try:
            _adopt(client, vehicle, other)
            assert vehicle.refused == [] and vehicle.envelopes  # verified as the agent does
        finally:
            vehicle.close()
            other.close()


def _adopt(client, vehicle, other):
    assert client.post("/api/live_map/adopt").status_code == 404
    client.put("/api/map", content=map_text())
    other.put("live_map", live_map(0.5))
    wait_for(
        lambda: client.get("/api/live_map", params={"vehicle": "auv"}).status_code == 200,
        what="the other vehicle's live map",
    )
    # another vehicle's live map is not signed for ours
    refused = client.post("/api/live_map/adopt", params={"vehicle": "auv"})
    assert refused.status_code == 422 and "auv" in refused.json()["detail"]
    assert len(client.get("/api/maps").json()) == 1
    vehicle.put("live_map", live_map())
    wait_for(lambda: client.get("/api/live_map").status_code == 200, what="the live map")
    reply = client.post("/api/live_map/adopt")
    assert reply.status_code == 200, reply.text
    version = reply.json()["version"]
    listed = client.get("/api/maps").json()
    assert [(m["version"], m["source"], m["tags"], m["current"]) for m in listed][-1] == (
        version,
        "live",
        3,
        True,
    )
    sent = vehicle.wait_version(version)
    assert [t["id"] for t in sent["tags"]] == [0, 3, 5] and sent["gravity_aligned"] is True
    assert client.get("/api/live_map/info").json()["moved_max_m"] == 0.0


def test_adopting_needs_the_token(tmp_path):
    settings = make_settings(tmp_path / "data", token="s3cret")
    with topside_server(settings) as (srv, client):
        peer = VehiclePeer(srv.settings.listen[0])
        try:
            peer.put("live_map", live_map())
            wait_for(lambda: client.get("/api/live_map").status_code == 200, what="live map")
            assert client.post("/api/live_map/adopt").status_code == 401
            auth = {"Authorization": "Bearer s3cret"}
            assert client.post("/api/live_map/adopt", headers=auth).json()["version"] == 1
        finally:
            peer.close()
