"""The mapping process of ``--live-map`` (started by :class:`onboard.livemap.LiveMap`):
begin/keyframe/stop messages in on a socket, the iSAM2 Mapper's maps out.

It imports only what mapping needs (GTSAM, the mapping package, the map file), not
the agent's parts, so that it holds little memory of its own; it runs at nice 10.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import replace
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from tagdock.camera import CameraModel
from tagdock.detect import TagDetection
from tagdock.errors import MappingError
from tagdock.mapping.config import MappingConfig
from tagdock.mapping.incremental import Mapper
from tagdock.mapping.vehicle import VehiclePriorError, vehicle_sample
from tagdock.tagmap import TagMap, write_text_atomic
from tagdock.vehicle import Attitude

MAPPER_NICE = 10
# While the graph is young (fewer keyframes than YOUNG_KEYFRAMES) its map changes by
# millimetres from one keyframe to the next: it goes back after a keyframe at most every
# QUICK_PERIOD_S; later only when a tag was placed, and with each publication.
QUICK_PERIOD_S = 0.25
YOUNG_KEYFRAMES = 60


def serve(fd: int) -> None:
    """The mapping process: begin/keyframe/stop messages in on ``fd``, maps out."""
    with contextlib.suppress(OSError):
        os.nice(MAPPER_NICE)
    conn = Connection(fd)
    conn.send(("ready", os.getpid()))
    session: MapperSession | None = None
    while True:
        timeout = None if session is None else session.until_due()
        try:
            if not conn.poll(timeout):
                if session is not None:
                    session.publish_if_due()
                continue
            message = conn.recv()
        except (EOFError, OSError):
            break
        kind = message[0]
        if kind == "stop":
            break
        if kind == "begin":
            if session is not None:
                session.finish()
            session = MapperSession(conn, *message[1:])
        elif kind == "keyframe" and session is not None and message[1] == session.epoch:
            session.add(*message[2:])
    if session is not None:
        session.finish()
    conn.close()


class MapperSession:
    """One mapping run in the mapping process (one start map, one camera): the
    iSAM2 Mapper from the prior, its map sent back after each keyframe that placed
    a tag and, when it changed and is due, to publish and persist. Every map sent
    has the tags' covariances: the localizer takes them into each fix's noise, and
    without them a fix on a young map claims a tenth of its error. A MappingError
    starts a new Mapper from the map so far (its frame kept), without the vehicle
    priors when they were refused."""

    def __init__(
        self,
        conn: Connection,
        epoch: int,
        camera: CameraModel,
        config: MappingConfig,
        prior: TagMap | None,
        body_T_camera: np.ndarray,
        meta: dict[str, Any],
        path: str,
        period: float,
    ) -> None:
        self.conn, self.epoch, self.camera, self.config = conn, epoch, camera, config
        self.body_T_camera, self.meta, self.path, self.period = body_T_camera, meta, path, period
        self.mapper = Mapper(camera, config, prior)
        self.last_map = prior
        self.done = 0
        self.mapped_before = 0
        self.placed: list[int] = []
        self.dirty = False
        self.last_full = self.last_sent = -math.inf
        self.error: str | None = None

    def add(
        self, stamp: float, tags: list[TagDetection], attitude: Attitude | None, depth: float | None
    ) -> None:
        """One keyframe; the map goes back when it placed a tag or, while the graph is
        young, QUICK_PERIOD_S passed; with its JSON when a publication is due."""
        sample = None
        if self.config.vehicle_priors and (attitude is not None or depth is not None):
            sample = vehicle_sample(attitude, depth, self.body_T_camera)
        try:
            self.mapper.add_keyframe(stamp, tags, sample)
        except MappingError as exc:
            self._recover(exc)
        self.done += 1
        self.dirty = True
        placed = self.mapper.placed_tags
        if self.publish_if_due():
            self.placed = placed
        elif placed != self.placed or (
            self.mapper.keyframes_integrated < YOUNG_KEYFRAMES
            and time.monotonic() >= self.last_sent + QUICK_PERIOD_S
        ):
            self.placed = placed
            self._send_map(full=False)
        else:
            self.conn.send(("progress", self.epoch, self.done, self._info()))

    def until_due(self) -> float | None:
        """Seconds until the next publication is due (None: nothing changed)."""
        if not self.dirty:
            return None
        return max(0.0, self.last_full + self.period - time.monotonic())

    def publish_if_due(self) -> bool:
        """Send (and persist) the converged map when it changed and is due."""
        if not self.dirty or time.monotonic() < self.last_full + self.period:
            return False
        self._send_map(full=True)
        return True

    def finish(self) -> None:
        """Persist the last changes (nothing is sent: the agent may have stopped reading)."""
        if self.dirty:
            self._send_map(full=True, send=False)

    def _send_map(self, full: bool, send: bool = True) -> None:
        try:
            # iSAM2's estimate as it stands: settling (relinearizing everything) would
            # cost a batch solve per publication and moves a tag by hundredths of a mm
            tag_map = self.mapper.current_map(covariances=True, settle=False)
        except (MappingError, RuntimeError) as exc:
            self._recover(exc)
            return
        if full:
            self.last_full, self.dirty = time.monotonic(), False
        if not len(tag_map):
            if send:
                self.conn.send(("progress", self.epoch, self.done, self._info()))
            return
        live = {**self.meta, "keyframes": self.mapped(), "updated": round(time.time(), 3)}
        if self.mapper.anchor is not None:
            live["anchor"] = self.mapper.anchor
        tag_map = replace(tag_map, extra={**tag_map.extra, "live_map": live})
        self.last_map = tag_map
        text = None
        if full:
            text = tag_map.dumps()
            try:
                write_text_atomic(Path(self.path), text)
            except OSError as exc:
                self.error = f"{self.path}: cannot persist the live map ({exc})"
        if send:  # the map itself (our own child's, pickled: unpickling is 20x parsing)
            self.last_sent = time.monotonic()
            self.conn.send(("map", self.epoch, self.done, self._info(), tag_map, text))

    def _recover(self, exc: Exception) -> None:
        self.error = f"{exc} (mapping goes on from the map so far"
        prior, config = self.last_map, self.config
        if isinstance(exc, VehiclePriorError):
            self.error += ", without the vehicle priors"
            config = replace(config, attitude_sigma_deg=None, depth_sigma_m=None)
            if prior is not None and prior.gravity_aligned and self.mapper.vehicle_priors == "on":
                extra = {k: v for k, v in prior.extra.items() if k != "gravity_aligned"}
                prior = replace(prior, extra=extra)  # that up came from the refused samples
        self.error += ")"
        self.mapped_before += self.mapper.keyframes_integrated
        self.config = config
        self.mapper = Mapper(self.camera, config, prior)
        self.placed = []

    def mapped(self) -> int:
        return self.mapped_before + self.mapper.keyframes_integrated

    def _info(self) -> dict[str, Any]:
        times = self.mapper.update_times[-200:]
        cpu = self.mapper.update_cpu_times[-200:]
        return {
            "keyframes_mapped": self.mapped(),
            "rejected": self.mapper.rejections,
            "revoted": self.mapper.revotes,
            "anchor": self.mapper.anchor,
            "vehicle_priors": self.mapper.vehicle_priors,
            "update_p95_ms": round(1e3 * float(np.percentile(times, 95)), 3) if times else None,
            "update_cpu_p95_ms": round(1e3 * float(np.percentile(cpu, 95)), 3) if cpu else None,
            "cpu_s": round(time.process_time(), 3),
            "rss_mb": round(_rss_mb(), 1),
            "error": self.error,
        }


def _rss_mb() -> float:
    """Resident memory of this process now (MiB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
