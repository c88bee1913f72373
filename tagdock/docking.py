"""Docking and survey: a pure state machine and setpoint generator (no I/O, no clock).

The agent calls :meth:`DockingMachine.tick` once a frame with the time, the frame's
fix or dropout, the operator's commands, the docks and tags of the map and the state
of its links; it gets back the ``mission`` message of CONTRACT.md and, only while an
operator command is active, a setpoint: the camera pose wanted in the map
(``map_T_camera``; :meth:`Setpoint.ned_T_body` turns it into the vehicle's pose in
ArduSub's local frame through :mod:`tagdock.vehicle`). The values it reads and writes
are in :mod:`tagdock.mission`; survey planning is :mod:`tagdock.survey`.

States (CONTRACT.md ``mission.state``)::

    idle --dock--> search --fix--> staging --settled--> approach --inside 2 s--> docked
                                      ^                     |                      |
                                      +---- aborting <------+ (no fix, integrity,  | release
                                      |     (retries, then      corridor, operator)|
                                      |      hold + reason)                        v
                                      +---------------------------------------- staging -> idle
    idle/hold --survey--> survey --every planned and found tag seen--> idle (remap requested)
    any --hold--> hold;  MAVLink lost --> hold, no setpoint;  topside lost in approach --> hold

A dock (CONTRACT.md ``docks``) is the camera's pose in the map when the vehicle sits
in it; the staging pose is that pose moved back ``staging_distance`` along the
camera's -z. Distances along the approach are ``s`` (metres in front of the dock along
its axis); the approach corridor is a cone of radius ``tolerance.position +
corridor_slope * s``. A fix's integrity bound is its protection level, or
``INTEGRITY_K`` times the largest position standard deviation of its covariance; during
the approach it must fit inside the corridor radius, and the vehicle counts as inside
the tolerance only while the dock error plus that bound is. A fix with neither a
protection level nor a covariance is not used for the approach (a wrong fix is worse
than a dropout).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tagdock.errors import MessageError
from tagdock.geometry import make_transform, rotation_angle, rotation_vector, rvec_tvec_to_transform
from tagdock.messages import CommandMsg
from tagdock.mission import (
    DockError,
    Dropout,
    Fix,
    Links,
    Mission,
    Output,
    Setpoint,
    dock_error,
    parse_command,
    state_refusal,
)
from tagdock.survey import SurveyConfig, SurveyPlan, Viewpoint
from tagdock.tagmap import Dock, TagMap

# --------------------------------------------------------------------------- docks


def parse_docks(tag_map: TagMap | None) -> dict[str, Dock]:
    """The docks of a map, by name (the map file's schema has validated them)."""
    if tag_map is None:
        return {}
    return {d.name: d for d in tag_map.docks}


@dataclass(frozen=True)
class DockingConfig:
    """Timings (s), speeds (m/s) and margins of the docking and survey behaviour."""

    no_fix_limit_s: float = 1.0  # approach: abort after this long without a usable fix
    integrity_grace_s: float = 0.0  # approach: how long a too-weak fix is tolerated
    docked_hold_s: float = 2.0  # inside the tolerance this long: docked
    max_retries: int = 3
    search_timeout_s: float = 30.0
    staging_timeout_s: float = 90.0
    approach_timeout_s: float = 120.0
    staging_position: float = 0.05  # settled at staging within this (m) ...
    staging_angle_deg: float = 3.0  # ... and this
    staging_settle_s: float = 1.5
    transit_speed: float = 0.3  # carrot speed toward staging / survey viewpoints
    turn_rate_deg: float = 20.0  # carrot turn rate
    approach_gain: float = 0.3  # approach speed = gain * s, clipped to the two below
    approach_speed_max: float = 0.15
    approach_speed_min: float = 0.02
    approach_lead: float = 0.15  # the carrot stays at most this far ahead
    corridor_slope: float = 0.2  # corridor radius grows by this per metre of s
    corridor_angle_deg: float = 10.0
    abort_speed: float = 0.2
    abort_step: float = 0.1  # an abort puts the carrot this far behind the vehicle at once
    backout_settle_s: float = 3.0  # without a fix, wait this long at staging after a backout
    survey: SurveyConfig = field(default_factory=SurveyConfig)


# --------------------------------------------------------------------------- helpers


def _move_toward(
    current: np.ndarray, target: np.ndarray, max_step: float, max_turn: float
) -> np.ndarray:
    """``current`` moved toward ``target`` by at most ``max_step`` m and ``max_turn`` rad."""
    delta = target[:3, 3] - current[:3, 3]
    distance = float(np.linalg.norm(delta))
    if distance > max_step:
        delta *= max_step / distance
    rotvec = rotation_vector(current[:3, :3].T @ target[:3, :3])
    angle = float(np.linalg.norm(rotvec))
    if angle > max_turn:
        rotvec *= max_turn / angle
    R = current[:3, :3] @ rvec_tvec_to_transform(rotvec, np.zeros(3))[:3, :3]
    return make_transform(R, current[:3, 3] + delta)


def _pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(position distance m, angle deg) between two poses."""
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), math.degrees(
        rotation_angle(a[:3, :3].T @ b[:3, :3])
    )


# --------------------------------------------------------------------------- the machine


class DockingMachine:
    """The docking and survey state machine. Feed it one :meth:`tick` a frame; it
    holds the state between ticks and nothing else (no clock, no I/O)."""

    def __init__(self, config: DockingConfig | None = None) -> None:
        self.config = config or DockingConfig()
        self.state = "idle"
        self.dock: Dock | None = None
        self.command_id: str | None = None
        self.reason: str | None = None
        self.refused: str | None = None
        self.retries = 0
        self.now = 0.0
        self._started = False
        self.since = 0.0
        self.fix: Fix | None = None
        self.fix_time: float | None = None
        self.carrot: np.ndarray | None = None
        self.carrot_s = 0.0
        self.settled_since: float | None = None
        self.weak_since: float | None = None
        self.usable_time = 0.0
        self.error: DockError | None = None
        self.bound = 0.0
        self.backing = False
        self.then = "retry"
        self.backout_reached: float | None = None
        self.plan: SurveyPlan | None = None
        self.viewpoint: Viewpoint | None = None
        self.viewpoint_since = 0.0
        self.dwell_since: float | None = None
        self.dwell_seen: set[int] = set()
        self.remap_requested = False
        self.mavlink_lost = False

    # the tick ---------------------------------------------------------------------------
    def tick(
        self,
        now: float,
        fix: Fix | Dropout | None = None,
        commands: Iterable[Any] = (),
        docks: Mapping[str, Dock] | None = None,
        tag_map: TagMap | None = None,
        links: Links | None = None,
    ) -> Output:
        """Advance to ``now`` with this frame's ``fix`` (a :class:`Fix`, a
        :class:`Dropout`, or None when no frame came), the operator ``commands``
        (:class:`~tagdock.messages.CommandMsg` or payload dicts), the map's ``docks``
        and ``tag_map`` and the ``links``. Returns the mission and the setpoint (None:
        send nothing)."""
        dt = min(max(now - self.now, 0.0), 0.5) if self._started else 0.0
        self._started = True
        self.now = now
        self.remap_requested = False
        if isinstance(fix, Fix) and not fix.finite:
            fix = Dropout("non-finite fix")  # never steer on a broken pose
        if isinstance(fix, Fix):
            self.fix, self.fix_time = fix, now
        self._links(links or Links())
        for raw in commands:
            self._command(raw, docks or {}, tag_map)
        setpoint = self._run(dt, fix if isinstance(fix, Fix) else None)
        return Output(self._mission(), None if self.mavlink_lost else setpoint)

    def refuse(self, why: str) -> None:
        """A command refused before it reached the machine (malformed inside a
        verified envelope): reported in ``refused`` as the machine's own refusals are.
        Nothing else changes."""
        self.refused = f"refused: {why}"

    def _mission(self) -> Mission:
        fresh = self._fresh()
        error = dock_error(self.dock, fresh.map_T_camera) if self.dock and fresh else None
        coverage = dict(self.plan.views) if self.plan is not None else None
        go = bound = None
        if error is not None and fresh is not None and self.state != "idle":
            bound = fresh.integrity_bound()
            allowed = self._corridor(error.s)
            go = bound is not None and bound <= allowed and error.lateral <= allowed
        return Mission(
            state=self.state,
            dock=self.dock.name if self.dock else None,
            command_id=self.command_id,
            dock_error=error,
            reason=self.reason,
            refused=self.refused,
            retries=self.retries,
            remap_requested=self.remap_requested,
            coverage=coverage,
            go=go,
            bound=bound,
        )

    def _fresh(self) -> Fix | None:
        if self.fix_time is None or self.now - self.fix_time > self.config.no_fix_limit_s:
            return None
        return self.fix

    def _goto(self, state: str, reason: str | None = None) -> None:
        self.state = state
        self.since = self.now
        self.settled_since = None
        if reason is not None:
            self.reason = reason

    def _hold(self, reason: str) -> Setpoint | None:
        fresh = self._fresh()
        self.carrot = fresh.map_T_camera.copy() if fresh else self.carrot
        self.backing = False
        self._goto("hold", reason)
        return Setpoint(self.carrot) if self.carrot is not None else None

    def _links(self, links: Links) -> None:
        if not links.mavlink:
            if not self.mavlink_lost and self.state != "idle":
                self.carrot = None
                self.backing = False
                self._goto("hold")
            self.mavlink_lost = True
            self.reason = "MAVLink lost: stopped, no setpoints"
            return
        self.mavlink_lost = False
        if not links.topside and self.state == "approach":
            self._hold("topside link lost during approach")

    # commands -----------------------------------------------------------------------------
    def _command(self, raw: Any, docks: Mapping[str, Dock], tag_map: TagMap | None) -> None:
        try:
            cmd = parse_command(raw)
        except MessageError as exc:
            self.refused = f"refused: {exc}"
            return
        why = self._refusal(cmd, docks, tag_map)
        if why is not None:
            self.refused = f"refused {cmd.command} (id {cmd.id}): {why}"
            return
        self.refused = None
        self.command_id = cmd.id
        if cmd.command == "dock":
            self.dock = docks[cmd.dock or ""]
            self.retries = 0
            self.reason = None
            self.plan = None
            fresh = self._fresh()
            if fresh is None:
                self._goto("search")
            else:
                self._start_staging(fresh.map_T_camera)
        elif cmd.command == "abort":
            self._operator_abort()
        elif cmd.command == "hold":
            self._hold("operator hold")
        elif cmd.command == "survey":
            assert tag_map is not None
            self.plan = SurveyPlan(tag_map, self.config.survey, tags=cmd.tags)
            self.dock = None
            self.viewpoint = None
            fresh = self._fresh()
            self.carrot = fresh.map_T_camera.copy() if fresh else None
            self._goto("survey", None)
            self.reason = None
        elif cmd.command == "release":
            self._backout("released", then="idle")

    def _refusal(self, cmd: CommandMsg, docks: Mapping[str, Dock], tag_map: TagMap | None):
        if self.mavlink_lost and cmd.command in ("dock", "survey", "release"):
            return "MAVLink lost"
        why = state_refusal(cmd.command, self.state)
        if why is None and cmd.command == "dock" and cmd.dock not in docks:
            known = ", ".join(sorted(docks)) or "none"
            why = f"unknown dock {cmd.dock!r} (known: {known})"
        if why is None and cmd.command == "survey" and (tag_map is None or len(tag_map) == 0):
            why = "no tags in the map to survey"
        if why is None and cmd.command == "survey" and cmd.tags is not None:
            assert tag_map is not None
            unknown = sorted(set(cmd.tags) - set(tag_map.ids))
            if unknown:
                why = f"tags not in the map: {', '.join(map(str, unknown))}"
        return why

    def _operator_abort(self) -> None:
        if (
            self.state == "survey"
            or self.dock is None
            or (self.state == "staging" and not self.backing)
        ):
            self._hold("operator abort")
        elif self.state == "search" or (self._fresh() is None and self.carrot is None):
            self.carrot = None
            self._goto("hold", "operator abort")
        elif self.state == "aborting":
            self.then = "hold"
            self.reason = "operator abort"
        else:
            self._backout("operator abort", then="hold")

    # docking --------------------------------------------------------------------------------
    def _start_staging(self, start: np.ndarray) -> None:
        self.carrot = start.copy()
        self.backing = False
        self._goto("staging")

    def _corridor(self, s: float) -> float:
        assert self.dock is not None
        return self.dock.position_tolerance + self.config.corridor_slope * max(s, 0.0)

    def _backout(self, reason: str, then: str) -> None:
        """Back out along the dock axis to staging; then retry, hold or go idle."""
        assert self.dock is not None
        fresh = self._fresh()
        pose = fresh.map_T_camera if fresh else self.carrot
        s_now = dock_error(self.dock, pose).s if pose is not None else self.carrot_s
        self.carrot_s = max(s_now, 0.0) + self.config.abort_step
        self.backing = True
        self.then = then
        self.backout_reached = None
        self._goto("staging" if then == "idle" else "aborting", reason)

    def _abort(self, reason: str) -> Setpoint | None:
        if self.retries >= self.config.max_retries:
            self._backout(f"{reason}; gave up after {self.retries} retries", then="hold")
        else:
            self._backout(reason, then="retry")
        return self._backing(0.0)

    def _run(self, dt: float, fix: Fix | None) -> Setpoint | None:
        state = self.state
        if state == "idle":
            return None
        if state == "search":
            fresh = self._fresh()
            if fresh is not None:
                self._start_staging(fresh.map_T_camera)
                return self._staging(dt)
            if self.now - self.since > self.config.search_timeout_s:
                self.carrot = None
                self._goto("hold", f"search: no fix in {self.config.search_timeout_s:.0f} s")
            return None
        if self.backing:
            return self._backing(dt)
        if state == "staging":
            return self._staging(dt)
        if state == "approach":
            return self._approach(dt, fix)
        if state == "docked":
            assert self.dock is not None
            return Setpoint(self.dock.map_T_camera)
        if state == "survey":
            return self._survey(dt, fix)
        return Setpoint(self.carrot) if self.carrot is not None else None  # hold

    def _staging(self, dt: float) -> Setpoint | None:
        c, dock = self.config, self.dock
        assert dock is not None
        fresh = self._fresh()
        if self.carrot is None:
            if fresh is None:
                return None
            self.carrot = fresh.map_T_camera.copy()
        target = dock.staging_map_T_camera()
        turn = math.radians(c.turn_rate_deg) * dt
        self.carrot = _move_toward(self.carrot, target, c.transit_speed * dt, turn)
        if fresh is not None:
            d, a = _pose_error(fresh.map_T_camera, target)
            carrot_there = _pose_error(self.carrot, target)[0] < 1e-6
            if carrot_there and d <= c.staging_position and a <= c.staging_angle_deg:
                self.settled_since = self.now if self.settled_since is None else self.settled_since
                if self.now - self.settled_since >= c.staging_settle_s:
                    self._start_approach(fresh)
                    return Setpoint(self.carrot)
            else:
                self.settled_since = None
        if self.now - self.since > c.staging_timeout_s:
            return self._hold(f"could not settle at staging in {c.staging_timeout_s:.0f} s")
        return Setpoint(self.carrot)

    def _start_approach(self, fix: Fix) -> None:
        assert self.dock is not None
        self.error = dock_error(self.dock, fix.map_T_camera)
        self.carrot_s = min(max(self.error.s, 0.0), self.dock.staging_distance)
        self.usable_time = self.now
        self.weak_since = None
        self._goto("approach")

    def _check_fix(self, fix: Fix) -> str | None:
        """Why this approach fix aborts, or None; keeps the newest usable error."""
        c, dock = self.config, self.dock
        assert dock is not None
        error = dock_error(dock, fix.map_T_camera)
        allowed = self._corridor(error.s)
        bound = fix.integrity_bound()
        if bound is None or bound > allowed:
            self.weak_since = self.weak_since if self.weak_since is not None else self.now
            if bound is not None and self.now - self.weak_since >= c.integrity_grace_s:
                return (
                    f"integrity: error bound {bound:.3f} m > {allowed:.3f} m allowed "
                    f"at {error.s:.2f} m"
                )
            return None
        self.weak_since = None
        self.usable_time = self.now
        self.error = error
        self.bound = bound
        max_angle = max(c.corridor_angle_deg, dock.angle_tolerance_deg)
        if error.lateral > allowed or error.angle_deg > max_angle:
            return (
                f"left the approach corridor: {error.lateral:.3f} m off axis, "
                f"{error.angle_deg:.1f} deg at {error.s:.2f} m"
            )
        if error.s < -allowed:
            return f"past the dock by {-error.s:.3f} m"
        return None

    def _approach(self, dt: float, fix: Fix | None) -> Setpoint | None:
        c, dock = self.config, self.dock
        assert dock is not None and self.error is not None
        why = self._check_fix(fix) if fix is not None else None
        if why is None and self.now - self.usable_time > c.no_fix_limit_s:
            why = f"no usable fix for {self.now - self.usable_time:.1f} s"
        if why is None and self.now - self.since > c.approach_timeout_s:
            why = f"approach took longer than {c.approach_timeout_s:.0f} s"
        if why is not None:
            return self._abort(why)
        s_vehicle = self.error.s
        speed = min(
            max(c.approach_gain * max(s_vehicle, 0.0), c.approach_speed_min), c.approach_speed_max
        )
        self.carrot_s = max(self.carrot_s - speed * dt, s_vehicle - c.approach_lead, 0.0)
        fresh_inside = (
            fix is not None
            and self.usable_time == self.now
            and self.error.within(dock, margin=self.bound)
        )
        if self.carrot_s == 0.0 and fresh_inside:
            self.settled_since = self.now if self.settled_since is None else self.settled_since
            if self.now - self.settled_since >= c.docked_hold_s:
                self._goto("docked")
        elif not fresh_inside:
            self.settled_since = None
        return Setpoint(dock.along_axis(self.carrot_s))

    def _backing(self, dt: float) -> Setpoint | None:
        c, dock = self.config, self.dock
        assert dock is not None
        target_s = dock.staging_distance
        step = c.abort_speed * dt
        self.carrot_s += min(max(target_s - self.carrot_s, -step), step)
        setpoint = Setpoint(dock.along_axis(self.carrot_s))
        if abs(self.carrot_s - target_s) > 1e-9:
            return setpoint
        self.backout_reached = self.now if self.backout_reached is None else self.backout_reached
        fresh = self._fresh()
        if fresh is not None:
            d, a = _pose_error(fresh.map_T_camera, dock.staging_map_T_camera())
            arrived = d <= c.staging_position and a <= c.staging_angle_deg
        else:
            arrived = self.now - self.backout_reached >= c.backout_settle_s
        if not arrived:
            return setpoint
        self.backing = False
        if self.then == "retry":
            self.retries += 1
            self._start_staging(dock.staging_map_T_camera())
        elif self.then == "hold":
            self.carrot = dock.staging_map_T_camera()
            self._goto("hold")
        else:
            self.carrot = None
            self._goto("idle")
            return None
        return Setpoint(self.carrot)

    # survey ---------------------------------------------------------------------------------
    def _survey(self, dt: float, fix: Fix | None) -> Setpoint | None:
        c, sc, plan = self.config, self.config.survey, self.plan
        assert plan is not None
        age = self.now - (self.fix_time if self.fix_time is not None else self.since)
        if age > sc.dropout_hold_s:
            if age > sc.dropout_give_up_s:
                return self._hold(f"survey stopped: no fix for {age:.0f} s")
            self.reason = f"survey paused: no fix for {age:.1f} s"
            if self.fix is not None:
                self.carrot = self.fix.map_T_camera.copy()
            return Setpoint(self.carrot) if self.carrot is not None else None
        self.reason = None
        assert self.fix is not None
        pose = self.fix.map_T_camera
        for tag in fix.new_tags if fix is not None else ():
            plan.discover(tag.id, tag.size, tag.map_T_tag, tag.ambiguity)
        if self.carrot is None:
            self.carrot = pose.copy()
        if self.viewpoint is None:
            self.viewpoint = plan.next_viewpoint(pose[:3, 3])
            self.viewpoint_since, self.dwell_since, self.dwell_seen = self.now, None, set()
            if self.viewpoint is None:
                seen = sum(1 for n in plan.views.values() if n > 0)
                self.carrot = None
                self.remap_requested = True
                found = f" ({len(plan.found)} new)" if plan.found else ""
                why = f"survey done: {seen} of {len(plan.views)} tags seen{found}; remap"
                self._goto("idle", why)
                return None
        vp = self.viewpoint
        turn = math.radians(c.turn_rate_deg) * dt
        self.carrot = _move_toward(self.carrot, vp.map_T_camera, c.transit_speed * dt, turn)
        d, a = _pose_error(pose, vp.map_T_camera)
        if fix is not None and d <= sc.view_position and a <= sc.view_angle_deg:
            self.dwell_since = self.dwell_since if self.dwell_since is not None else self.now
            self.dwell_seen |= set(fix.tags_seen) | {t.id for t in fix.new_tags}
            if self.now - self.dwell_since >= sc.dwell_s:
                plan.record(vp, self.dwell_seen)
                self.viewpoint = None
        elif self.now - self.viewpoint_since > sc.viewpoint_timeout_s:
            plan.skip(vp)
            self.viewpoint = None
        return Setpoint(self.carrot)
