"""A survey for mapping in the closed loop, in process: explore, remap, look again.

The vehicle (the simulated BlueROV2 behind the simulated ArduSub, MAVLink as bytes)
starts with a map that holds only some of the scene's tags. The operator's ``survey``
command puts the :class:`~tagdock.docking.DockingMachine` to work: it flies the
plan's viewpoints (:mod:`tagdock.survey`), and every tag our detector finds that the
map does not hold joins the plan with its own viewpoints, so the survey spreads from
the known tags to their neighbours. When the plan is done the machine goes idle and
asks for a remap; the run maps every frame so far with the batch mapper
(:func:`tagdock.mapping.batch.build_map`, the start map as the prior: its frame and
initial guess) and, while :func:`tagdock.quality.needs_views` names tags (too few
views, or a position sigma above 5 mm), sends another ``survey`` for just those tags
on the new map, as the topside's remap would. The survey is complete when a remap
leaves no tag needing views and every tag found is mapped; it stops without that
after ``max_rounds``, or when a round shrank the largest sigma still needing views
by less than 5 % (more of the same views do not help: the sigma has a floor).

Navigation is the true-pose loop's (:class:`~tagdock.sim.closed_loop.TruthAgent`:
the camera's true pose with 2 mm / 0.05 deg of seeded noise, 80 ms late, every
frame); every ``render_every``-th frame is rendered from the true pose in the run's
water and goes through our detector: its tags are what the machine sees (views,
discoveries) and what the map is made from. The agent's own localization on the
growing map is not in this loop (see :mod:`tagdock.sim.agent_loop` for docking).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from tagdock.detect import Detector, DetectorConfig, TagDetection
from tagdock.docking import DockingConfig, DockingMachine
from tagdock.errors import MappingError, SimError
from tagdock.evaluate import map_error
from tagdock.geometry import look_at
from tagdock.mapping.batch import build_map
from tagdock.mavlink_codec import arm, position_target, set_mode
from tagdock.mission import Dropout, Fix, new_tags
from tagdock.quality import MAX_SIGMA_M, MIN_VIEWS, needs_views, tag_quality
from tagdock.sim.closed_loop import (
    DOCKING_AUTOPILOT,
    ClosedLoop,
    ClosedLoopConfig,
    DockingRun,
    TruthAgent,
    run_frames,
)
from tagdock.sim.visibility import visibility_options
from tagdock.survey import SurveyConfig
from tagdock.tagmap import TagMap


def survey_world(visibility: str = "moderate", width: int = 640, **changes) -> ClosedLoopConfig:
    """The ``tank_corner`` scene rendered at ``width`` in ``visibility`` water."""
    fields = {
        "scene": "tank_corner",
        "render": True,
        "width": width,
        "render_options": visibility_options(visibility),
        "autopilot": DOCKING_AUTOPILOT,
        **changes,
    }
    return ClosedLoopConfig(**fields)


@dataclass(frozen=True)
class SurveyRun:
    """One survey run: the world, the tags the start map holds, where it starts."""

    world: ClosedLoopConfig = field(default_factory=survey_world)
    known_tags: tuple[int, ...] = (0, 1)  # the start map's tags (true poses, no covariance)
    start: tuple[float, ...] = (1.9, 1.9, 0.9)  # camera position, m
    look: tuple[float, ...] = (0.4, 0.8, 0.6)  # ... looking at this point
    survey: SurveyConfig = field(default_factory=lambda: SurveyConfig(viewpoint_timeout_s=20.0))
    wall_margin: float = 0.3  # m: viewpoints this close to the tank's walls are dropped
    render_every: int = 5  # render and detect every this many frames
    max_rounds: int = 4  # survey rounds (each ends with a remap)
    max_sigma_m: float = MAX_SIGMA_M
    min_views: int = MIN_VIEWS
    timeout_s: float = 1500.0  # simulation seconds


#: Where a survey of each scene starts: the camera's position and the point it looks
#: at (the start map's tags in view), and the tags the start map holds.
SCENE_STARTS: dict[str, tuple[tuple[float, ...], tuple[float, ...], tuple[int, ...]]] = {
    "tank_corner": ((1.9, 1.9, 0.9), (0.4, 0.8, 0.6), (0, 1)),
    "dock": ((2.0, 0.3, 1.0), (0.0, 0.0, 0.9), (0, 1)),
}


def survey_run(
    scene: str = "tank_corner", visibility: str = "moderate", width: int = 640, **changes
) -> SurveyRun:
    """A survey of ``scene`` from its :data:`SCENE_STARTS` entry (``changes``: other
    :class:`SurveyRun` fields; ``seed`` and ``current`` go to the world)."""
    if scene not in SCENE_STARTS:
        known = ", ".join(sorted(SCENE_STARTS))
        raise SimError(f"no survey start for scene {scene!r} (known: {known})")
    world = {
        k: changes.pop(k) for k in ("seed", "current", "current_direction_deg") if k in changes
    }
    start, look, known_tags = SCENE_STARTS[scene]
    return SurveyRun(
        world=survey_world(visibility, width, scene=scene, **world),
        known_tags=known_tags,
        start=start,
        look=look,
        **changes,
    )


@dataclass(frozen=True)
class SurveyResult:
    complete: bool  # a remap left no tag needing views and nothing new was found
    tag_map: TagMap | None  # the last remap
    found: int  # the scene's tags in the last remap
    total: int  # the scene's tags
    max_sigma_m: float | None  # the largest position sigma of the last remap (RMS trace)
    max_error_m: float | None  # the largest true position error of the last remap
    mean_error_m: float | None
    rounds: int
    states: tuple[tuple[float, str, str | None], ...]
    reason: str
    sim_seconds: float
    frames_detected: int
    mapping_cpu_s: float


MIN_PROGRESS = 0.05  # a round must shrink the largest sigma needing views by this share


class SurveyAgent(TruthAgent):
    """The true-pose agent plus our detector on every ``render_every``-th frame."""

    def __init__(self, loop: ClosedLoop, run: DockingRun, rng: np.random.Generator) -> None:
        super().__init__(loop, run, rng)
        self.detector = Detector(loop.camera, loop.scene.spec, DetectorConfig())
        self.render_every = 1
        self.tag_map: TagMap | None = None
        self.frames: list[tuple[float, list[TagDetection]]] = []
        self.count = 0

    def see(self, now: float, truth: np.ndarray, blind: bool) -> Fix | Dropout:
        fix = super().see(now, truth, blind)
        self.count += 1
        if not isinstance(fix, Fix):
            return fix
        if self.count % self.render_every:
            return replace(fix, tags_seen=())
        image = self.loop.render(truth, self.count)
        if image is None:
            raise ValueError("the survey loop needs rendered frames (world.render)")
        detections = self.detector.detect(image).tags
        self.frames.append((now, detections))
        known = set() if self.tag_map is None else set(self.tag_map.ids)
        return replace(
            fix,
            tags_seen=tuple(d.id for d in detections if d.id in known),
            new_tags=new_tags(fix.map_T_camera, detections, self.tag_map),
        )


def _max_sigma(tag_map: TagMap) -> float | None:
    sigmas = [tag_quality(tag_map[i]).position_sigma_m for i in tag_map.ids]
    known = [s for s in sigmas if s is not None]
    return max(known) if known and len(known) == len(sigmas) else None


class _SurveyRun:
    """One :func:`run_survey`: the loop, the agent, the machine, the rounds."""

    def __init__(self, run: SurveyRun) -> None:
        self.run = run
        start = look_at(np.array(run.start), np.array(run.look))
        self.loop = ClosedLoop(run.world, start)
        truth = self.loop.scene.tag_map
        self.truth = truth
        self.prior = truth.with_tags({i: truth[i] for i in run.known_tags})
        rng = np.random.default_rng([int(run.world.seed) & 0xFFFFFFFF, 202])
        self.agent = SurveyAgent(self.loop, DockingRun(world=run.world), rng)
        self.agent.render_every = run.render_every
        self.agent.tag_map = self.prior
        survey = run.survey
        if survey.bounds is None:
            tank, m = self.loop.scene.tank, run.wall_margin
            lo = tuple(v + m for v in tank.lo)
            hi = tuple(v - m for v in tank.hi)
            survey = replace(survey, bounds=(lo, hi))
        self.machine = DockingMachine(DockingConfig(survey=survey))
        self.tag_map: TagMap = self.prior
        self.remapped: TagMap | None = None
        self.pending: list[dict] = []
        self.commanded = False
        self.rounds = 0
        self.states: list[tuple[float, str, str | None]] = []
        self.reason = "timeout"
        self.complete = False
        self.mapping_cpu = 0.0
        self.last_worst: float | None = None  # the largest sigma needing views, last remap

    def _operate(self) -> list[dict]:
        agent = self.agent
        if not self.commanded and agent.position_ok:
            if not agent.armed:
                agent.send(arm())
            elif agent.mode != mavlink2.SUB_MODE_GUIDED:
                agent.send(set_mode(mavlink2.SUB_MODE_GUIDED))
            else:
                self.commanded = True
                self.rounds = 1
                return [{"id": "s1", "command": "survey"}]
        out, self.pending = self.pending, []
        return out

    def _remap(self, found: list[int]) -> bool:
        """Map every frame so far; queue the next round. False when the run ends."""
        started = time.process_time()
        try:
            result = build_map(self.agent.frames, self.loop.camera, prior=self.prior)
        except MappingError as exc:
            self.reason = f"remap failed: {exc}"
            return False
        finally:
            self.mapping_cpu += time.process_time() - started
        self.remapped = self.tag_map = self.agent.tag_map = result.tag_map
        needs = needs_views(self.tag_map, self.run.min_views, self.run.max_sigma_m)
        unmapped = [i for i in found if i not in self.tag_map]
        if not needs and not unmapped:
            self.complete = True
            sigma = _max_sigma(self.tag_map)
            shown = "-" if sigma is None else f"{1000 * sigma:.1f} mm"
            self.reason = (
                f"survey complete: {len(self.tag_map)} tags mapped, max sigma {shown}, "
                f"{self.rounds} rounds"
            )
            return False
        worst = (
            max((tag_quality(self.tag_map[i]).position_sigma_m or 0.0) for i in needs)
            if needs
            else 0.0
        )
        stalled = self.last_worst is not None and worst > (1.0 - MIN_PROGRESS) * self.last_worst
        self.last_worst = worst
        if stalled and not unmapped:
            self.reason = (
                f"stopped after {self.rounds} rounds: no progress, the largest sigma of the "
                f"tags needing views {1000 * worst:.1f} mm; need views: {needs}"
            )
            return False
        if self.rounds >= self.run.max_rounds:
            self.reason = (
                f"stopped after {self.rounds} rounds; need views: {needs}, unmapped: {unmapped}"
            )
            return False
        self.rounds += 1
        command: dict = {"id": f"s{self.rounds}", "command": "survey"}
        if not unmapped:  # else all tags again: the plan finds the unmapped ones anew
            command["tags"] = needs
        self.pending.append(command)
        return True

    def frame(self, now: float) -> bool:
        """One camera frame; False when the run is over."""
        loop = self.loop
        truth = loop.true_map_T_camera()
        fix = self.agent.observe(now, truth, False)
        commands = self._operate()
        out = self.machine.tick(now, fix, commands, {}, self.tag_map, self.agent.links())
        state = out.mission.state
        if not self.states or self.states[-1][1] != state:
            self.states.append((now, state, out.mission.reason))
        if out.setpoint is not None and self.agent.mode == mavlink2.SUB_MODE_GUIDED:
            ned_T_body = out.setpoint.ned_T_body(loop.ned_T_map, loop.body_T_camera)
            self.agent.send(position_target(ned_T_body, round(1000 * now)))
        if out.mission.remap_requested:
            plan = self.machine.plan
            return self._remap([] if plan is None else plan.found)
        if state == "hold":
            self.reason = f"hold: {out.mission.reason}"
            return False
        return True

    def result(self) -> SurveyResult:
        tag_map = self.remapped
        found = 0 if tag_map is None else sum(1 for i in self.truth.ids if i in tag_map)
        max_error = mean_error = sigma = None
        if tag_map is not None and len(tag_map):
            accuracy = map_error(tag_map, self.truth)
            max_error, mean_error = accuracy.position_max, accuracy.position_mean
            sigma = _max_sigma(tag_map)
        return SurveyResult(
            complete=self.complete,
            tag_map=tag_map,
            found=found,
            total=len(self.truth),
            max_sigma_m=sigma,
            max_error_m=max_error,
            mean_error_m=mean_error,
            rounds=self.rounds,
            states=tuple(self.states),
            reason=self.reason,
            sim_seconds=self.loop.time,
            frames_detected=len(self.agent.frames),
            mapping_cpu_s=self.mapping_cpu,
        )


def run_survey(run: SurveyRun | None = None) -> SurveyResult:
    """Survey once (see the module docstring); deterministic per seed. Ends when a
    remap leaves nothing to look at, after ``run.max_rounds``, in ``hold`` or at
    ``run.timeout_s``."""
    survey = _SurveyRun(run or SurveyRun())
    run_frames(survey.loop, survey.agent, survey.run.world.fps, survey.run.timeout_s, survey.frame)
    return survey.result()
