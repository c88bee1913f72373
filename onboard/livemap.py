"""The map on board (``--live-map``): keyframes out of the frame loop into an iSAM2
mapper in its own process, its newest map back in between frames.

A process, not a thread: GTSAM holds the GIL through its C++ work (``bench/mapping.py``
measures it), so an iSAM2 update or a marginal in a thread would stall the frame loop
for as long as it runs. The mapping process (:mod:`onboard.livemap_process`) runs at
a lower priority (nice 10) and imports GTSAM; the agent's side (:class:`LiveMap`)
does not, and never blocks:

- :meth:`LiveMap.offer`: a frame's detections; the
  :class:`~tagdock.mapping.keyframes.KeyframeSelector` picks the keyframes, which go
  down the pipe with the autopilot's attitude and depth, unless ``--live-map-backlog``
  keyframes are still waiting: then the keyframe is skipped and counted (the status
  says ``behind``). The graph's memory grows with its keyframes (about 150 kB each):
  past ``--live-map-max-keyframes`` only keyframes with a tag still short of views
  go (the others are counted as capped).
- :meth:`LiveMap.poll`: the newest map of the mapper, for the agent to install
  through :meth:`onboard.maps.MapKeeper.install_live`, with the tags' covariances
  (the localizer's noise model takes them in). The mapper sends it after a keyframe
  that placed a tag, or while the graph is young a quarter of a second after the
  last one; ``--live-map-rate`` times a second at most, when it changed, with its
  JSON for ``tagdock/VEHICLE/live_map``.
  :meth:`LiveMap.moves_pose` tells the agent whether it moves the vehicle's pose
  past ``--live-map-reset-m``.
- :meth:`LiveMap.restart`: a map from the topside replaced the live one and is its
  new start.

The start map (``--map``, or the topside's) keeps its frame: its tags are the
mapper's prior. Without one, the first tag seen with another is the anchor of the
frame (gravity-aligned when the autopilot's attitude comes with that keyframe).

A live map is the vehicle's own product, never an operator's map: it is not counted
or persisted as an accepted map, and its version stays its start's. With
``--trust-key`` (``trusted``) the start map's tags stay exactly as the operator's
map has them in the map the agent localizes with: the live map only adds the tags
it lacks. The mapper's refinement of those tags is published (and persisted), and
reaches the localizer only when the operator adopts it on the topside as a new,
signed version.

The mapping process writes each published map atomically to ``live-map-VEHICLE.json``
in the state dir, with the digest of its start map; at start, that file is resumed
(its tags become the prior, so the frame is kept) when it was built on the same
start. A corrupt one is set aside (``.corrupt``) with one warning line, one built on
another start or dropped by ``--reset-map`` is set aside (``.previous``), and
mapping starts fresh.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import socket
import subprocess
import sys
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from onboard.maps import map_version
from tagdock.camera import CameraModel
from tagdock.detect import TagDetection
from tagdock.errors import MapError
from tagdock.localize import Localizer
from tagdock.mapping.config import MappingConfig
from tagdock.mapping.keyframes import KeyframeSelector, by_id
from tagdock.messages import LiveMapState
from tagdock.tagmap import TagMap, load_map
from tagdock.vehicle import Attitude, make_body_T_camera

if TYPE_CHECKING:
    from onboard.settings import Settings

log = logging.getLogger("tagdock.agent")

SAMPLE_MAX_AGE_S = 0.1  # an attitude/depth sample older than this at capture is not used
# Past --live-map-max-keyframes (the graph's memory grows with its keyframes), only
# keyframes that show a tag with fewer keyframes than this are mapped: new tags are
# still placed (MAPPER_VIEWS_TO_PLACE) and measured, the known ones are not refined.
CAPPED_TAG_VIEWS = 12
READY_TIMEOUT_S = 120.0  # the mapping process imports GTSAM: seconds on a Pi
ROOT = Path(__file__).resolve().parents[1]


def live_map_path(settings: Settings) -> Path:
    """Where this vehicle's live map is kept across restarts."""
    return Path(settings.state_dir) / f"live-map-{settings.vehicle}.json"


def map_digest(tag_map: TagMap | None) -> str:
    """What a live map records of its start map: the digest of its JSON, or ``none``."""
    if tag_map is None:
        return "none"
    return hashlib.sha256(tag_map.dumps().encode()).hexdigest()[:16]


@dataclass(frozen=True, eq=False)
class LiveSnapshot:
    """A map from the mapper: ``text`` is its JSON when it is to be published."""

    tag_map: TagMap
    text: str | None


@dataclass(frozen=True, eq=False)
class LastFix:
    """The detections and pose of the agent's last fix, to measure a correction by."""

    camera: CameraModel
    tags: list[TagDetection]
    map_T_camera: np.ndarray


class LiveMap:
    """The agent's side of the live map (see the module docstring). Use as a context
    manager (it starts and stops the mapping process); the loop's thread only."""

    def __init__(
        self, settings: Settings, start: TagMap | None, attitude: bool, trusted: bool = False
    ) -> None:
        self.settings = settings
        self.path = live_map_path(settings)
        self.start = start
        self.trusted = trusted
        self.start_digest = map_digest(start)
        self.uses_vehicle = attitude and (
            settings.live_map_attitude_sigma_deg > 0 or settings.live_map_depth_sigma_m > 0
        )
        self.resumed = self._resume()
        self._prior = start if self.resumed is None else self.resumed
        self.current = self.held(self._prior)
        self.published = 0
        self.corrections = 0
        self._epoch = 0
        self._begun: tuple[CameraModel, str] | None = None
        self._selector: KeyframeSelector | None = None
        self._sent = self._done = self._sent_total = self._skipped = self._capped = 0
        self._skipped_seen = 0
        self._info: dict[str, Any] = {}
        self._error: str | None = None
        self._process: subprocess.Popen[bytes] | None = None
        self._conn: Connection | None = None
        self._ready = False
        self._localizers: dict[CameraModel, Localizer] = {}

    # -- the mapping process --------------------------------------------------------------

    def open(self) -> LiveMap:
        """Start the mapping process and wait until it has imported GTSAM."""
        ours, theirs = socket.socketpair()
        path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
        env = {**os.environ, "PYTHONPATH": path}
        code = f"from onboard.livemap_process import serve; serve({theirs.fileno()})"
        self._process = subprocess.Popen(
            [sys.executable, "-c", code], pass_fds=[theirs.fileno()], env=env, close_fds=True
        )
        theirs.close()
        self._conn = Connection(ours.detach())
        if self._conn.poll(READY_TIMEOUT_S):
            self._receive()
        if not self._ready:
            self._fail("the mapping process did not start")
        return self

    def close(self) -> None:
        """Stop the mapping process (it persists its last map first)."""
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.send(("stop",))
        if self._process is not None:
            try:
                self._process.wait(timeout=20.0)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        if self._conn is not None:
            self._conn.close()
        self._conn = None
        self._process = None

    @property
    def pid(self) -> int | None:
        """The mapping process's id while it runs."""
        return None if self._process is None else self._process.pid

    def __enter__(self) -> LiveMap:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _send(self, message: tuple[Any, ...]) -> bool:
        if self._conn is None or self._error is not None:
            return False
        try:
            self._conn.send(message)
        except OSError as exc:
            self._fail(f"the mapping process is gone ({exc})")
            return False
        return True

    def _fail(self, reason: str) -> None:
        if self._error is None:
            log.error("live map: %s; the last live map stays in use", reason)
        self._error = reason

    # -- frames in ----------------------------------------------------------------------------

    def _begin(self, camera: CameraModel, family: str) -> None:
        """A new mapping run (epoch) from ``self._prior`` for this camera and family."""
        if self._prior is not None and self._prior.family != family:
            log.warning(
                "live map: the start map's family %s is not the tags' (%s); mapping starts fresh",
                self._prior.family,
                family,
            )
            self._prior = None
        s = self.settings
        config = MappingConfig(
            family=family,
            attitude_sigma_deg=(s.live_map_attitude_sigma_deg or None)
            if self.uses_vehicle
            else None,
            depth_sigma_m=(s.live_map_depth_sigma_m or None) if self.uses_vehicle else None,
        )
        self._epoch += 1
        self._sent = self._done = 0
        self._selector = KeyframeSelector(config)
        self._begun = (camera, family)
        meta = {
            "vehicle": s.vehicle,
            "start": self.start_digest,
            "start_version": map_version(self.start),
        }
        body_T_camera = make_body_T_camera(s.camera_position, s.camera_rpy_deg)
        self._send(
            ("begin", self._epoch, camera, config, self._prior, body_T_camera, meta,
             str(self.path), 1.0 / s.live_map_rate)
        )  # fmt: skip

    def offer(
        self,
        stamp: float,
        tags: list[TagDetection],
        camera: CameraModel,
        family: str,
        attitude: Attitude | None = None,
        depth: float | None = None,
    ) -> bool:
        """One frame's detections: a keyframe goes to the mapper unless it is behind
        (then it is skipped and counted), or the graph holds
        ``--live-map-max-keyframes`` and every tag in view has CAPPED_TAG_VIEWS
        keyframes (counted as capped). True when a keyframe was sent."""
        if len(tags) < 2 or self._error is not None or not self._ready:
            return False
        if self._begun != (camera, family):
            if self._begun is not None:  # another image size: go on from the map so far
                self._prior = self.current
            self._begin(camera, family)
        tags_by_id = by_id(tags)
        assert self._selector is not None
        if not self._selector.wants(tags_by_id):
            return False
        if self._sent - self._done >= self.settings.live_map_backlog:
            self._skipped += 1
            return False
        if self._sent >= self.settings.live_map_max_keyframes and all(
            self._selector.views[i] >= CAPPED_TAG_VIEWS for i in tags_by_id
        ):
            self._capped += 1
            return False
        self._selector.keep(tags_by_id)
        if not self._send(("keyframe", self._epoch, float(stamp), tags, attitude, depth)):
            return False
        self._sent += 1
        self._sent_total += 1
        return True

    def restart(self, start: TagMap | None) -> None:
        """A map from the topside replaced the live one: it is the new start."""
        self.start = start
        self.start_digest = map_digest(start)
        self.current = self._prior = start
        self.resumed = None
        if self._begun is not None:
            self._begin(*self._begun)

    # -- maps out -----------------------------------------------------------------------------

    def poll(self) -> LiveSnapshot | None:
        """The newest map the mapper sent since the last call (of the current start),
        with the JSON of the newest one to publish among them; None when none came.
        Never blocks."""
        newest: TagMap | None = None
        text: str | None = None
        while self._conn is not None and self._error is None:
            try:
                if not self._conn.poll():
                    break
            except OSError:
                break
            snapshot = self._receive()
            if snapshot is not None:
                newest = self.current = snapshot.tag_map
                text = snapshot.text or text
        if self._process is not None and self._error is None and self._process.poll() is not None:
            self._fail(f"the mapping process ended (exit code {self._process.returncode})")
        return None if newest is None else LiveSnapshot(newest, text)

    def _receive(self) -> LiveSnapshot | None:
        assert self._conn is not None
        try:
            message = self._conn.recv()
        except (EOFError, OSError) as exc:
            self._fail(f"the mapping process is gone ({exc!r})")
            return None
        kind = message[0]
        if kind == "ready":
            self._ready = True
            return None
        epoch, done, info = message[1], message[2], message[3]
        if epoch != self._epoch:
            return None  # from before a restart
        self._done, self._info = done, info
        if kind == "error":
            log.warning("live map: %s", info.get("error"))
            return None
        if kind != "map":
            return None
        return LiveSnapshot(self.held(message[4]), message[5])

    def held(self, tag_map: TagMap | None) -> TagMap | None:
        """``tag_map`` to localize with: when ``trusted``, the start map's tags as the
        operator's map has them (the live map adds the others)."""
        if not self.trusted or self.start is None or tag_map is None or tag_map is self.start:
            return tag_map
        return replace(tag_map, tags={**tag_map.tags, **self.start.tags})

    def moves_pose(self, new_map: TagMap, last: LastFix | None) -> bool:
        """Whether ``new_map`` moves the last fix's pose past ``--live-map-reset-m``
        (its detections localized again against it); counted as a correction."""
        if last is None:
            return False
        localizer = self._localizers.get(last.camera)
        if localizer is None:
            localizer = self._localizers.setdefault(last.camera, Localizer(last.camera))
        localizer.reset()
        result = localizer.localize(last.tags, new_map, "pnp", last.map_T_camera)
        if not result.ok:
            return False
        moved = float(np.linalg.norm(result.map_T_camera[:3, 3] - last.map_T_camera[:3, 3]))
        if moved <= self.settings.live_map_reset_m:
            return False
        self.corrections += 1
        log.info("live map: the update moved the pose %.3f m; MAVLink reset_counter steps", moved)
        return True

    def state(self) -> LiveMapState:
        """What the status says about the live map."""
        behind = self._skipped > self._skipped_seen
        self._skipped_seen = self._skipped
        info = self._info
        if self._error is not None:
            state = "failed"
        elif not self._ready:
            state = "starting"
        elif behind:
            state = "behind"
        elif self.current is None or not len(self.current):
            state = "waiting"
        else:
            state = "mapping"
        return LiveMapState(
            state=state,
            tags=0 if self.current is None else len(self.current),
            keyframes=self._sent_total,
            keyframes_mapped=info.get("keyframes_mapped", 0),
            keyframes_skipped=self._skipped,
            keyframes_capped=self._capped,
            backlog=max(0, self._sent - self._done),
            gravity_aligned=bool(self.current is not None and self.current.gravity_aligned),
            vehicle_priors=info.get("vehicle_priors"),
            rejected=info.get("rejected", 0),
            anchor=info.get("anchor"),
            revoted=info.get("revoted", 0),
            update_p95_ms=info.get("update_p95_ms"),
            update_cpu_p95_ms=info.get("update_cpu_p95_ms"),
            corrections=self.corrections,
            published=self.published,
            mapper_cpu_s=info.get("cpu_s"),
            mapper_rss_mb=info.get("rss_mb"),
            error=self._error or info.get("error"),
        )

    # -- the persisted map ----------------------------------------------------------------------

    def _resume(self) -> TagMap | None:
        """The persisted live map when it grew from this start map (else set aside)."""
        path = self.path
        if not path.is_file():
            return None
        if self.settings.reset_map:
            _set_aside(path, ".previous")
            return None
        try:
            tag_map = load_map(path)
        except (MapError, RecursionError) as exc:
            aside = _set_aside(path, ".corrupt")
            log.warning("live map %s set aside as %s, mapping starts fresh: %s", path, aside, exc)
            return None
        info = tag_map.extra.get("live_map")
        if not isinstance(info, dict) or info.get("start") != self.start_digest:
            aside = _set_aside(path, ".previous")
            log.info("live map %s grew from another start map: kept as %s", path, aside)
            return None
        log.info("live map resumed from %s: %d tags", path, len(tag_map))
        return tag_map


def _set_aside(path: Path, suffix: str) -> str:
    aside = path.with_name(path.name + suffix)
    try:
        path.replace(aside)
    except OSError as exc:
        return f"(not moved: {exc})"
    return str(aside)
