"""The closed loop in the simulator: vehicle + autopilot + camera, and a docking run
that feeds the autopilot the camera's true pose.

:class:`ClosedLoop` builds a :class:`~tagdock.sim.autopilot.SimulatedSub` in a scene,
renders the camera from the vehicle's true pose through the camera mount and yields
frames ``(stamp, image, map_T_camera)`` like :class:`tagdock.sim.SimRig`, so the
agent's ``sim:`` source can use it. In process it steps the physics itself (as fast
as it renders, or paced); behind an :class:`~tagdock.sim.autopilot.AutopilotServer`
(:meth:`ClosedLoop.serve`) the server's thread steps it in real time and the frames
follow the server's clock. MAVLink goes in and out as bytes either way.

:func:`run_truth_docking` closes the loop without the agent: each frame's true camera
pose (with a little seeded noise and a matching covariance) goes to the autopilot as
VISION_POSITION_ESTIMATE after a latency, the :class:`~tagdock.docking.DockingMachine`
runs on the same fixes and its setpoints go out as SET_POSITION_TARGET_LOCAL_NED in
GUIDED. It proves the controller, estimator and state machine dock together; the
agent's own localization is in the loop in :mod:`tagdock.sim.agent_loop`. MAVLink is
encoded by :mod:`tagdock.mavlink_codec`, as the agent's is.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from tagdock.docking import DockingConfig, DockingMachine
from tagdock.errors import SimError
from tagdock.geometry import se3_exp
from tagdock.mavlink_codec import arm, position_target, set_mode, vision_position_estimate
from tagdock.mission import Dropout, Fix, Links, dock_error
from tagdock.sim import RenderOptions, Scene, get_scene, render
from tagdock.sim.autopilot import AutopilotConfig, AutopilotServer, SimulatedSub
from tagdock.sim.vehicle import Vehicle, VehicleLimits, WaterCurrent
from tagdock.tagmap import Dock
from tagdock.vehicle import (
    make_body_T_camera,
    make_ned_T_map,
    rotation_from_euler,
    to_ned,
)


def scene_dock(scene: Scene | str, name: str = "dock") -> Dock:
    """The dock ``name`` of a scene's map (the ``dock`` scene has one)."""
    scene = get_scene(scene) if isinstance(scene, str) else scene
    dock = scene.tag_map.dock(name)
    if dock is None:
        raise SimError(f"scene {scene.name!r} has no dock {name!r} in its map")
    return dock


@dataclass(frozen=True)
class ClosedLoopConfig:
    """The simulated world of one run."""

    scene: str = "dock"
    seed: int = 0
    current: float = 0.0  # m/s
    current_direction_deg: float = 90.0  # compass direction the water flows toward
    heading_deg: float = 0.0  # compass heading of the map's +x axis
    camera_position: tuple[float, float, float] = (0.20, 0.0, 0.05)  # in the body, FRD
    camera_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fps: float = 10.0
    physics_dt: float = 0.02
    width: int | None = 640
    height: int | None = None
    render: bool = True
    render_options: RenderOptions = field(default_factory=RenderOptions)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    limits: VehicleLimits = field(default_factory=VehicleLimits)


class ClosedLoop:
    """Vehicle + autopilot + camera in a scene. The vehicle starts with its camera at
    ``start_map_T_camera`` (the scene's first path pose by default)."""

    def __init__(
        self, config: ClosedLoopConfig | None = None, start_map_T_camera: np.ndarray | None = None
    ) -> None:
        self.config = c = config or ClosedLoopConfig()
        if not (math.isfinite(c.fps) and c.fps > 0):
            raise SimError(f"closed loop: fps must be positive, got {c.fps!r}")
        self.scene = get_scene(c.scene)
        self.camera = self.scene.camera_for(c.width, c.height)
        surface = float(self.scene.tank.hi[2])
        self.ned_T_map = make_ned_T_map(c.heading_deg, [0.0, 0.0, surface])
        self.body_T_camera = make_body_T_camera(c.camera_position, c.camera_rpy_deg)
        if start_map_T_camera is None:
            start_map_T_camera = self.scene.trajectory(2, c.seed)[0][1]
        current = WaterCurrent(c.current, c.current_direction_deg)
        vehicle = Vehicle.at_camera_pose(
            start_map_T_camera,
            self.ned_T_map,
            self.body_T_camera,
            limits=c.limits,
            current=current,
            seed=c.seed,
        )
        self.sub = SimulatedSub(vehicle, c.autopilot, seed=c.seed)
        self.server: AutopilotServer | None = None
        self._mav = mavlink2.MAVLink(None, srcSystem=c.autopilot.system, srcComponent=1)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._outbox: list[bytes] = []
        self.frame_index = 0

    # time and truth ----------------------------------------------------------------------
    @property
    def time(self) -> float:
        return self.sub.time

    def true_map_T_camera(self) -> np.ndarray:
        if self.server is not None:
            return self.server.read(self._truth)
        return self._truth(self.sub)

    def _truth(self, sub: SimulatedSub) -> np.ndarray:
        return sub.vehicle.state.map_T_camera(self.ned_T_map, self.body_T_camera)

    def step(self) -> None:
        """One physics step in process; the autopilot's messages go to the outbox."""
        if self.server is not None:
            raise SimError("closed loop: the autopilot server steps this simulation")
        for msg in self.sub.step(self.config.physics_dt):
            self._outbox.append(msg.pack(self._mav))

    def advance_to(self, t: float) -> None:
        while self.sub.time < t - 1e-9:
            self.step()

    # MAVLink as bytes -------------------------------------------------------------------
    def send(self, data: bytes) -> None:
        """Bytes from the agent side; the autopilot's replies go to the outbox."""
        for msg in self._parser.parse_buffer(data) or []:
            for reply in self.sub.receive(msg):
                self._outbox.append(reply.pack(self._mav))

    def take(self) -> list[bytes]:
        """The autopilot's messages (packed) since the last call."""
        out, self._outbox = self._outbox, []
        return out

    def serve(self, url: str = "udpin:127.0.0.1:14550", speed: float = 1.0) -> AutopilotServer:
        """Put the autopilot behind real MAVLink on ``url``; use as a context manager.
        The server steps the simulation from then on."""
        self.server = AutopilotServer(self.sub, url, self.config.physics_dt, speed)
        return self.server

    # frames ------------------------------------------------------------------------------
    def render(self, map_T_camera: np.ndarray, index: int) -> np.ndarray | None:
        if not self.config.render:
            return None
        rng = np.random.default_rng([int(self.config.seed) & 0xFFFFFFFF, int(index)])
        return render(self.scene, self.camera, map_T_camera, rng, self.config.render_options)

    def frames(self, speed: float = 0.0) -> Iterator[tuple[float, np.ndarray | None, np.ndarray]]:
        """``(stamp, image, map_T_camera)`` at the multiples of ``1/fps`` of simulation
        time, forever; ``stamp`` is the simulation time the pose was taken at. In
        process the physics advances to each frame time (``speed`` > 0 sleeps to keep
        that multiple of real time; 0 runs as fast as it renders); behind a server this
        waits for the server's clock, and a frame that comes late (rendering slower
        than the server) is stamped when it was taken, the slots it missed skipped.
        ``image`` is None when rendering is off."""
        period = 1.0 / self.config.fps
        wall0, sim0 = time.monotonic(), self.time
        slot = (math.floor(sim0 / period + 1e-6) + 1) * period
        while True:
            if self.server is None:
                self.advance_to(slot)
                if speed > 0:
                    time.sleep(max(0.0, wall0 + (slot - sim0) / speed - time.monotonic()))
                stamp, truth = self.time, self._truth(self.sub)
            else:
                while self.server.read(lambda sub: sub.time) < slot - 1e-9:
                    time.sleep(0.002)
                stamp, truth = self.server.read(lambda sub: (sub.time, self._truth(sub)))
            slot = (math.floor(stamp / period + 1e-6) + 1) * period
            self.frame_index += 1
            yield stamp, self.render(truth, self.frame_index), truth


# --------------------------------------------------------------------------- true-pose docking


#: The autopilot for docking on vision: VISO_DELAY_MS set to the vision latency, and
#: VISO_POS_M_NSE / VISO_YAW_M_NSE lowered toward the fixes' real noise (ArduPilot's
#: 0.2 m and 0.2 rad floors smooth a millimetre fix over seconds: with them the
#: vehicle wanders out of the final corridor; see bench/docking.py).
DOCKING_AUTOPILOT = AutopilotConfig(viso_delay_ms=80.0, viso_pos_m_nse=0.01, viso_yaw_m_nse=0.01)


def docking_world(**changes) -> ClosedLoopConfig:
    """The dock scene without rendering, flown by :data:`DOCKING_AUTOPILOT`."""
    return ClosedLoopConfig(**{"render": False, "autopilot": DOCKING_AUTOPILOT, **changes})


@dataclass(frozen=True)
class DockingRun:
    """One true-pose docking run: the world, where it starts and what goes wrong."""

    world: ClosedLoopConfig = field(default_factory=lambda: docking_world())
    docking: DockingConfig = field(default_factory=DockingConfig)
    start_distance: float = 4.0  # m in front of the dock along its axis
    start_spread: tuple[float, float, float] = (0.5, 0.3, 20.0)  # lateral m, vertical m, yaw deg
    fix_noise_m: float = 0.002
    fix_noise_deg: float = 0.05
    fix_latency_s: float = 0.08
    blackout_after_approach_s: float | None = None  # a vision blackout this long into approach
    blackout_s: float = 3.0
    abort_after_approach_s: float | None = None  # an operator abort this long into approach
    timeout_s: float = 240.0
    settle_after_docked_s: float = 2.0


@dataclass(frozen=True)
class DockingResult:
    docked: bool
    time_to_dock: float | None  # s from the dock command to the docked state
    max_position_error: float | None  # the true error (m) from docked until the run ends
    max_angle_error_deg: float | None
    retries: int
    states: tuple[tuple[float, str, str | None], ...]
    backaway_s: float | None  # after an operator abort: until the camera backed 1 cm
    sim_seconds: float


class TruthAgent:
    """The agent's side of a true-pose run: vision out, setpoints out, links.
    :meth:`see` is where the fix comes from (subclasses put a camera there)."""

    def __init__(self, loop: ClosedLoop, run: DockingRun, rng: np.random.Generator) -> None:
        self.loop, self.run, self.rng = loop, run, rng
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=197)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.pending: deque[tuple[float, bytes]] = deque()
        self.mode: int | None = None
        self.armed = False
        self.position_ok = False
        self.heard: float | None = None
        r, p = math.radians(run.fix_noise_deg), run.fix_noise_m
        self.covariance = np.diag([r * r] * 3 + [p * p] * 3)

    def send(self, msg) -> None:
        self.loop.send(msg.pack(self.mav))

    def listen(self) -> None:
        for data in self.loop.take():
            for msg in self.parser.parse_buffer(data) or []:
                self.heard = self.loop.time
                kind = msg.get_type()
                if kind == "HEARTBEAT":
                    self.mode = msg.custom_mode
                    self.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                elif kind == "LOCAL_POSITION_NED":
                    self.position_ok = True

    def see(self, now: float, truth: np.ndarray, blind: bool) -> Fix | Dropout:
        """This frame's fix: the true pose with seeded noise (none while ``blind``)."""
        if blind:
            return Dropout("no_tags")
        noise = self.rng.multivariate_normal(np.zeros(6), self.covariance)
        return Fix(truth @ se3_exp(noise), self.covariance, tags_seen=(0, 1, 2, 3))

    def observe(self, now: float, truth: np.ndarray, blind: bool) -> Fix | Dropout:
        """This frame's fix or dropout; a fix goes to the autopilot after the latency."""
        fix = self.see(now, truth, blind)
        if isinstance(fix, Fix):
            loop = self.loop
            pose = to_ned(fix.map_T_camera, fix.covariance, loop.ned_T_map, loop.body_T_camera)
            msg = vision_position_estimate(pose, round(now * 1e6), 0)
            self.pending.append((now + self.run.fix_latency_s, msg.pack(self.mav)))
        return fix

    def deliver(self) -> None:
        while self.pending and self.pending[0][0] <= self.loop.time + 1e-9:
            self.loop.send(self.pending.popleft()[1])

    def links(self) -> Links:
        alive = self.heard is not None and self.loop.time - self.heard < 3.0
        return Links(topside=True, mavlink=alive)


def _start_pose(dock: Dock, run: DockingRun, rng: np.random.Generator) -> np.ndarray:
    lateral, vertical, yaw_deg = run.start_spread
    start = dock.along_axis(run.start_distance)
    offset = np.array([rng.uniform(-lateral, lateral), 0.0, 0.0])
    shift = start[:3, :3] @ offset + np.array([0.0, 0.0, rng.uniform(-vertical, vertical)])
    turn = rotation_from_euler(0.0, 0.0, math.radians(rng.uniform(-yaw_deg, yaw_deg)))
    out = start.copy()
    out[:3, :3] = turn @ start[:3, :3]
    out[:3, 3] = start[:3, 3] + shift
    return out


class _TruthRun:
    """One :func:`run_truth_docking`: the loop, the agent's side, the machine, the log."""

    def __init__(self, run: DockingRun, dock: Dock, agent: type[TruthAgent]) -> None:
        self.run, self.dock = run, dock
        rng = np.random.default_rng([int(run.world.seed) & 0xFFFFFFFF, 101])
        self.loop = ClosedLoop(run.world, _start_pose(dock, run, rng))
        self.agent = agent(self.loop, run, rng)
        self.machine = DockingMachine(run.docking)
        self.states: list[tuple[float, str, str | None]] = []
        self.errors: list[tuple[float, float, float]] = []
        self.commanded: float | None = None
        self.approach_at: float | None = None
        self.docked_at: float | None = None
        self.abort_at: float | None = None
        self.abort_s = 0.0
        self.backaway: float | None = None

    def _operate(self, now: float, true_s: float) -> list[dict]:
        """The operator and the agent's start-up: arm, GUIDED, then dock (and abort)."""
        agent, run = self.agent, self.run
        if self.commanded is None and agent.position_ok:
            if not agent.armed:
                agent.send(arm())
            elif agent.mode != mavlink2.SUB_MODE_GUIDED:
                agent.send(set_mode(mavlink2.SUB_MODE_GUIDED))
            else:
                self.commanded = now
                return [{"id": "1", "command": "dock", "dock": self.dock.name}]
        if (
            self.abort_at is None
            and self.approach_at is not None
            and run.abort_after_approach_s is not None
            and now - self.approach_at >= run.abort_after_approach_s
        ):
            self.abort_at, self.abort_s = now, true_s
            return [{"id": "2", "command": "abort"}]
        return []

    def frame(self, now: float) -> bool:
        """One camera frame; False when the run is over."""
        loop, run = self.loop, self.run
        truth = loop.true_map_T_camera()
        true_error = dock_error(self.dock, truth)
        self.errors.append((now, float(np.linalg.norm(true_error.position)), true_error.angle_deg))
        blind = (
            self.approach_at is not None
            and run.blackout_after_approach_s is not None
            and 0.0 <= now - self.approach_at - run.blackout_after_approach_s < run.blackout_s
        )
        fix = self.agent.observe(now, truth, blind)
        commands = self._operate(now, true_error.s)
        backed = self.abort_at is not None and true_error.s >= self.abort_s + 0.01
        if backed and self.backaway is None:
            self.backaway = now - (self.abort_at or now)
        docks = {self.dock.name: self.dock}
        out = self.machine.tick(now, fix, commands, docks, None, self.agent.links())
        state = out.mission.state
        if not self.states or self.states[-1][1] != state:
            self.states.append((now, state, out.mission.reason))
            if state == "approach" and self.approach_at is None:
                self.approach_at = now
            if state == "docked" and self.docked_at is None:
                self.docked_at = now
        if out.setpoint is not None and self.agent.mode == mavlink2.SUB_MODE_GUIDED:
            ned_T_body = out.setpoint.ned_T_body(loop.ned_T_map, loop.body_T_camera)
            self.agent.send(position_target(ned_T_body, round(1000 * now)))
        if self.docked_at is not None:
            return now - self.docked_at < run.settle_after_docked_s
        return state != "hold"

    def result(self) -> DockingResult:
        max_pos = max_ang = None
        if self.docked_at is not None:
            window = [e for e in self.errors if e[0] >= self.docked_at - 1e-9]
            max_pos = max(e[1] for e in window)
            max_ang = max(e[2] for e in window)
        return DockingResult(
            docked=self.docked_at is not None,
            time_to_dock=(
                None
                if self.docked_at is None or self.commanded is None
                else self.docked_at - self.commanded
            ),
            max_position_error=max_pos,
            max_angle_error_deg=max_ang,
            retries=self.machine.retries,
            states=tuple(self.states),
            backaway_s=self.backaway,
            sim_seconds=self.loop.time,
        )


def run_frames(
    loop: ClosedLoop,
    agent: TruthAgent,
    fps: float,
    timeout_s: float,
    frame: Callable[[float], bool],
) -> None:
    """Step the loop, the agent's MAVLink both ways, and ``frame`` at ``fps`` of
    simulated time until it returns False or ``timeout_s`` of it has passed."""
    period = 1.0 / fps
    next_frame = period
    while loop.time < timeout_s:
        loop.step()
        agent.deliver()
        agent.listen()
        if loop.time + 1e-9 >= next_frame:
            next_frame += period
            if not frame(loop.time):
                break


def run_truth_docking(
    run: DockingRun | None = None, dock: Dock | None = None, agent: type[TruthAgent] = TruthAgent
) -> DockingResult:
    """Dock once on the true pose (see the module docstring); deterministic per seed.
    The run ends 2 s after docked, in ``hold``, or at ``run.timeout_s``. ``agent``
    gives the fixes (:class:`TruthAgent`: the true pose with noise)."""
    run = run or DockingRun()
    truth_run = _TruthRun(run, dock or scene_dock(run.world.scene), agent)
    run_frames(truth_run.loop, truth_run.agent, run.world.fps, run.timeout_s, truth_run.frame)
    return truth_run.result()
