"""The autopilot's gravity and depth as priors on a fix (issue 11): roll/pitch and
depth residual rows for the fit, the depth offset between the map and the depth
sensor, and the consistency check that turns the priors off when they disagree
with the tags.

Frames (:mod:`tagdock.vehicle`): the autopilot reports roll and pitch of
``ned_R_body`` (ZYX) and the body origin's depth (m below the surface, down
positive). Only in a gravity-aligned map (z up) do they say anything about
``map_T_camera``; the map's heading against north is unknown and not needed: roll
and pitch do not depend on it. So the rows compare the direction of gravity seen
from the body: ``g_body = body_R_camera @ camera_R_map @ (0, 0, -1)``, whose roll
``atan2(g_y, g_z)`` and pitch ``asin(-g_x)`` the autopilot measures.

Depth: the map's z is up from an arbitrary origin, the sensor's depth is down from
the surface, and their sum ``d0 = depth + z_body`` (the map origin's depth) is
unknown (water level, surface-pressure calibration). :class:`DepthOffset` estimates it
online, as the mapper does, from each fix's vertical position *without* the depth
row (so a fix never confirms itself), as a random walk of ``depth_offset_walk_m_s``;
the depth row is used once the offset is known, with its uncertainty added to the
sensor's. Nothing about the depth needs configuring.

Consistency (:class:`PriorMonitor`): on frames where the tags alone fix roll and
pitch well (``prior_check_max_deg``) and unambiguously, the normalized innovation of
the autopilot's roll/pitch against that solution is tested at the chi-square gate.
A frame that fails is solved without priors; while more than
``prior_fail_fraction`` of the last ``prior_window`` such checks failed (a wrong
camera mount, a biased IMU, a map that is not level) the priors are off on every
frame, and the result says why.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from tagdock.errors import LocalizationError
from tagdock.geometry import invert, skew
from tagdock.localize.config import LocalizerConfig
from tagdock.stats import chi2_isf
from tagdock.tagmap import TagMap


@dataclass(frozen=True, eq=False)
class VehicleSample:
    """The autopilot's state at one frame's capture: roll and pitch (rad, of
    ``ned_R_body``), depth (m, down, of the body origin; None when unknown) and the
    camera mount ``body_T_camera`` (camera optical → body FRD)."""

    roll: float
    pitch: float
    depth: float | None
    body_T_camera: np.ndarray
    stamp: float | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.body_T_camera, dtype=float)
        R = T[:3, :3] if T.shape == (4, 4) else None
        if (
            R is None
            or not np.all(np.isfinite(T))
            or not np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        ):
            raise LocalizationError("body_T_camera must be a finite 4x4 rigid transform")
        if not (math.isfinite(self.roll) and math.isfinite(self.pitch)):
            raise LocalizationError("roll and pitch must be finite")
        if abs(self.pitch) > math.pi / 2 or abs(self.roll) > math.pi:
            raise LocalizationError("roll must be within ±180° and pitch within ±90°")
        if self.depth is not None and not math.isfinite(self.depth):
            raise LocalizationError("depth must be finite or None")


class AutopilotTrack:
    """The autopilot's samples on the frames' clock, sampled at a frame's stamp.

    ``attitude``: (N, 4) rows ``stamp, roll, pitch, yaw`` (yaw unused, may be NaN);
    ``depth``: (M, 2) rows ``stamp, depth``. Rows with a non-finite stamp, roll or
    pitch (depth) are dropped; stamps are sorted. A value at a frame is interpolated
    linearly between the samples around it when both are within ``max_age`` seconds,
    else it is the nearest sample within ``max_age``, else unknown.
    """

    def __init__(self, attitude: np.ndarray, depth: np.ndarray, body_T_camera: np.ndarray) -> None:
        att = np.asarray(attitude, dtype=float).reshape(-1, 4)[:, :3]
        dep = np.asarray(depth, dtype=float).reshape(-1, 2)
        att = att[np.all(np.isfinite(att), axis=1)]
        dep = dep[np.all(np.isfinite(dep), axis=1)]
        self.attitude = att[np.argsort(att[:, 0], kind="stable")]
        self.depth = dep[np.argsort(dep[:, 0], kind="stable")]
        self.body_T_camera = np.asarray(body_T_camera, dtype=float)

    @classmethod
    def from_samples(cls, samples: object, body_T_camera: np.ndarray) -> AutopilotTrack:
        """From anything with ``attitude`` (N, 4) and ``depth`` (M, 2) arrays (a
        dataset's or a recording's autopilot samples)."""
        return cls(samples.attitude, samples.depth, body_T_camera)  # type: ignore[attr-defined]

    def at(self, stamp: float, max_age: float) -> tuple[VehicleSample | None, str | None]:
        """The sample at ``stamp``, or None and why."""
        tilt = _sample(self.attitude, stamp, max_age)
        if tilt is None:
            return None, f"no autopilot attitude within {max_age:g} s of the frame"
        depth = _sample(self.depth, stamp, max_age)
        roll, pitch = float(tilt[0]), float(tilt[1])
        return (
            VehicleSample(
                roll, pitch, None if depth is None else float(depth[0]), self.body_T_camera, stamp
            ),
            None,
        )


def _sample(rows: np.ndarray, stamp: float, max_age: float) -> np.ndarray | None:
    if len(rows) == 0:
        return None
    stamps = rows[:, 0]
    i = int(np.searchsorted(stamps, stamp))
    before = i - 1 if i > 0 else None
    after = i if i < len(rows) else None
    if before is not None and after is not None:
        t0, t1 = stamps[before], stamps[after]
        if stamp - t0 <= max_age and t1 - stamp <= max_age and t1 > t0:
            a = (stamp - t0) / (t1 - t0)
            return (1 - a) * rows[before, 1:] + a * rows[after, 1:]
    near = [j for j in (before, after) if j is not None and abs(stamps[j] - stamp) <= max_age]
    if not near:
        return None
    return rows[min(near, key=lambda j: abs(stamps[j] - stamp)), 1:]


def source_track(source: object, tag_map: TagMap) -> tuple[AutopilotTrack | None, str | None]:
    """The autopilot track of a dataset or recording (its ``autopilot`` samples and
    ``body_T_camera`` mount, :class:`tagdock.source.FrameSource`), or None and why
    the priors cannot be used with it and this map."""
    samples = getattr(source, "autopilot", None)
    mount = getattr(source, "body_T_camera", None)
    if samples is None or len(samples.attitude) == 0:
        return None, "no autopilot samples (autopilot.csv) in the dataset"
    if mount is None:
        return None, "no camera mount (vehicle.json) in the dataset"
    if not tag_map.gravity_aligned:
        return None, "the map is not gravity-aligned"
    return AutopilotTrack.from_samples(samples, mount), None


# --- residual rows ------------------------------------------------------------------------


def tilt_rows(
    map_T_camera: np.ndarray, sample: VehicleSample, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Whitened (roll, pitch) residuals ``(estimate - autopilot) / sigma`` and their
    Jacobian (2, 6) for a right perturbation of ``map_T_camera``."""
    B = sample.body_T_camera[:3, :3]
    g_cam = -map_T_camera[2, :3]  # camera_R_map @ (0, 0, -1)
    g = B @ g_cam
    d_g = B @ skew(g_cam)  # d g_body / d rotation
    gx, gy, gz = g
    roll = math.atan2(gy, gz)
    pitch = math.asin(max(-1.0, min(1.0, -gx)))
    yz = max(gy * gy + gz * gz, 1e-12)
    d_roll = (gz * d_g[1] - gy * d_g[2]) / yz
    d_pitch = -d_g[0] / math.sqrt(max(1.0 - gx * gx, 1e-12))
    r = np.array([_wrap(roll - sample.roll), pitch - sample.pitch]) / sigma
    J = np.zeros((2, 6))
    J[0, :3], J[1, :3] = d_roll / sigma, d_pitch / sigma
    return r, J


def body_height(map_T_camera: np.ndarray, body_T_camera: np.ndarray) -> tuple[float, np.ndarray]:
    """The body origin's z in the map and its derivative (6,) for a right
    perturbation of ``map_T_camera``."""
    p_cb = invert(body_T_camera)[:3, 3]  # the body origin in the camera frame
    a = map_T_camera[2, :3]
    z = float(map_T_camera[2, 3] + a @ p_cb)
    return z, np.concatenate([-a @ skew(p_cb), a])


def depth_rows(
    map_T_camera: np.ndarray, sample: VehicleSample, z_target: float, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """The whitened depth residual ``(z_body - z_target) / sigma`` and its Jacobian."""
    z, d = body_height(map_T_camera, sample.body_T_camera)
    return np.array([(z - z_target) / sigma]), (d / sigma)[None]


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True, eq=False)
class FramePriors:
    """One frame's priors: the sample, the sigmas, and the depth the offset says the
    body is at (``z_target``, None: no depth row). ``rows`` stacks them. With an
    ``off_reason`` they only check the frame (the consistency monitor turned them off)."""

    sample: VehicleSample
    attitude_sigma: float | None  # rad
    z_target: float | None
    depth_sigma: float | None  # m, the sensor's and the offset's together
    off_reason: str | None = None  # set: only check the frame, do not use the priors

    @property
    def active(self) -> bool:
        return self.off_reason is None

    @property
    def dof(self) -> int:
        return (2 if self.attitude_sigma is not None else 0) + (
            1 if self.z_target is not None else 0
        )

    def rows(self, map_T_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        parts = []
        if self.attitude_sigma is not None:
            parts.append(tilt_rows(map_T_camera, self.sample, self.attitude_sigma))
        if self.z_target is not None and self.depth_sigma is not None:
            parts.append(depth_rows(map_T_camera, self.sample, self.z_target, self.depth_sigma))
        if not parts:
            return np.zeros(0), np.zeros((0, 6))
        return np.concatenate([p[0] for p in parts]), np.vstack([p[1] for p in parts])

    def gate(self, probability: float) -> float:
        return chi2_isf(probability, max(self.dof, 1))


# --- the depth offset ----------------------------------------------------------------------


class DepthOffset:
    """``d0 = depth + z_body``: the map origin's depth, a scalar Kalman filter with a
    random walk; updated from fixes' vertical positions without the depth row."""

    INNOVATION_GATE = 16.0  # chi-square (1 dof): a jump beyond 4 sigma is not taken in
    MAX_START_SIGMA_M = 0.05  # a first fix must know its height this well to start

    def __init__(self, walk_m_s: float) -> None:
        self.walk_m_s = walk_m_s
        self.value: float | None = None
        self.variance = math.inf
        self.stamp: float | None = None
        self.rejected = 0

    def reset(self) -> None:
        self.value, self.variance, self.stamp, self.rejected = None, math.inf, None, 0

    def predicted_variance(self, stamp: float | None) -> float:
        if self.value is None:
            return math.inf
        dt = 0.0 if stamp is None or self.stamp is None else max(0.0, stamp - self.stamp)
        return self.variance + (self.walk_m_s * dt) ** 2

    def update(self, measured: float, variance: float, stamp: float | None) -> bool:
        """Take in one measurement of ``d0`` (m) with its variance; False if gated out."""
        if not (math.isfinite(measured) and math.isfinite(variance) and variance > 0):
            return False
        if self.value is None:
            if variance > self.MAX_START_SIGMA_M**2:
                return False
            self.value, self.variance, self.stamp = measured, variance, stamp
            return True
        prior = self.predicted_variance(stamp)
        innovation = measured - self.value
        if innovation**2 > self.INNOVATION_GATE * (prior + variance):
            self.rejected += 1
            if self.rejected >= 5:  # the offset itself moved (a new dive, a re-zeroed sensor)
                self.reset()
            return False
        gain = prior / (prior + variance)
        self.value += gain * innovation
        self.variance = (1 - gain) * prior
        self.stamp = stamp
        self.rejected = 0
        return True


# --- the consistency check -----------------------------------------------------------------


class PriorMonitor:
    """Informative checks of the attitude prior against the tags, over a window."""

    MIN_FAILURES = 3  # one or two failed checks (a misread tag, a twin) do not turn it off

    def __init__(self, config: LocalizerConfig) -> None:
        self.config = config
        self.checks: deque[tuple[bool, float]] = deque(maxlen=config.prior_window)
        self.total = 0
        self.failed_total = 0

    def reset(self) -> None:
        self.checks.clear()

    def record(self, failed: bool, tilt_error_deg: float) -> None:
        self.checks.append((failed, tilt_error_deg))
        self.total += 1
        self.failed_total += int(failed)

    @property
    def reason(self) -> str | None:
        """Why the priors are off now (the window's verdict), or None when they are on."""
        failed = [err for bad, err in self.checks if bad]
        if len(failed) < self.MIN_FAILURES or len(failed) <= (
            self.config.prior_fail_fraction * len(self.checks)
        ):
            return None
        return (
            f"attitude disagrees with the tags on {len(failed)} of the last {len(self.checks)} "
            f"checks (median {float(np.median(failed)):.1f} deg): camera mount or IMU wrong?"
        )
