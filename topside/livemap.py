"""The topside's side of the vehicles' live maps (``tagdock agent --live-map``).

The agent publishes the map it makes on board on ``tagdock/VEHICLE/live_map`` (about
1 Hz while it changes). :func:`decode_live_map` validates each one in the link's
callback (a bad one is counted as garbage); :func:`on_live_map` keeps the newest per
vehicle and tells the dashboard. :func:`live_map_info` sets it beside the topside's
current version (how far the tags they share moved, which are new), and
:func:`adopt_live_map` stores it as a new map version (source ``live``) that goes
back to the vehicle like any other version, signed when the topside signs maps: the
vehicle then grows its live map from it.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel

from tagdock.errors import MapError, MessageError
from tagdock.geometry import rotation_angle
from tagdock.tagmap import TagMap, loads_map

if TYPE_CHECKING:
    from topside.service import Topside


@dataclass(frozen=True, eq=False)
class LiveMapReceived:
    """A live map as it came (``body``, byte for byte) and parsed."""

    body: bytes
    tag_map: TagMap
    received: float


def decode_live_map(payload: bytes) -> LiveMapReceived:
    """The live map in a payload; MessageError (one line) when it is not a map."""
    try:
        tag_map = loads_map(payload, "live_map")
    except MapError as exc:
        raise MessageError(str(exc)) from None
    return LiveMapReceived(payload, tag_map, time.time())


class TagMove(BaseModel):
    id: int
    moved_m: float
    turned_deg: float


class LiveMapInfo(BaseModel):
    """``GET /api/live_map/info``: the vehicle's live map beside the current version."""

    vehicle: str
    received: float
    age_s: float
    tags: int
    keyframes: int | None
    gravity_aligned: bool
    start_version: int | None  # the topside version it grew from, if any
    anchor: int | None  # the tag that holds its frame when it grew from none
    current_version: int | None
    added: list[int]  # tags the current version does not have
    missing: list[int]  # tags of the current version the live map does not have
    moved: list[TagMove]  # tags in both, largest move first
    moved_max_m: float | None


def on_live_map(topside: Topside, vehicle: str, live: LiveMapReceived) -> None:
    """Keep the newest live map of ``vehicle`` and tell the dashboard (worker thread)."""
    state = topside._vehicle(vehicle)
    state.live_map = live
    topside.hub.publish("live_map", json.dumps({"vehicle": vehicle, "tags": len(live.tag_map)}))


def latest_live_map(topside: Topside, vehicle: str) -> LiveMapReceived | None:
    state = topside.vehicles.get(vehicle)
    return None if state is None else state.live_map


def live_map_info(topside: Topside, vehicle: str, live: LiveMapReceived) -> LiveMapInfo:
    """The live map's summary, compared with the topside's current version."""
    tag_map = live.tag_map
    meta = tag_map.extra.get("live_map")
    meta = meta if isinstance(meta, dict) else {}
    current = topside.store.current_map()
    base = None if current is None else loads_map(current.body, "current map")
    moved: list[TagMove] = []
    if base is not None:
        for j in sorted(set(tag_map.ids) & set(base.ids)):
            a, b = base[j].map_T_tag, tag_map[j].map_T_tag
            angle = np.degrees(rotation_angle(a[:3, :3].T @ b[:3, :3]))
            moved.append(
                TagMove(id=j, moved_m=float(np.linalg.norm(b[:3, 3] - a[:3, 3])), turned_deg=angle)
            )
        moved.sort(key=lambda m: -m.moved_m)
    keyframes = meta.get("keyframes")
    start = meta.get("start_version")
    anchor = meta.get("anchor")
    return LiveMapInfo(
        vehicle=vehicle,
        received=live.received,
        age_s=time.time() - live.received,
        tags=len(tag_map),
        keyframes=keyframes if isinstance(keyframes, int) else None,
        gravity_aligned=tag_map.gravity_aligned,
        start_version=start if isinstance(start, int) else None,
        anchor=anchor if isinstance(anchor, int) and not isinstance(anchor, bool) else None,
        current_version=None if current is None else current.info.version,
        added=sorted(set(tag_map.ids) - set(base.ids if base else [])),
        missing=sorted(set(base.ids) - set(tag_map.ids)) if base else [],
        moved=moved,
        moved_max_m=moved[0].moved_m if moved else None,
    )


def adopt_live_map(topside: Topside, vehicle: str) -> tuple[int, bool]:
    """Store the newest live map of ``vehicle`` as a new current version (source
    ``live``) and send it to the vehicle; (version, published). MapError when the
    vehicle has sent none."""
    live = latest_live_map(topside, vehicle)
    if live is None:
        raise MapError(f"live map: {vehicle} has sent none (is its agent run with --live-map?)")
    return topside.upload_map(live.body, source="live")
