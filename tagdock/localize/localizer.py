"""The :class:`Localizer`: one camera's frames against a tag map, one call a frame.

It matches the detections to the map (:mod:`~tagdock.localize.observations`),
runs the chosen method (:mod:`~tagdock.localize.pnp` or
:mod:`~tagdock.localize.trilateration`), and keeps what carries over between
frames: the last ``pnp`` fix (the tie-breaker between twin poses), the depth offset
between the map and the autopilot's depth, and the consistency check of the
autopilot's attitude (:mod:`~tagdock.localize.priors`). The autopilot's sample for
the frame comes in as ``vehicle``; a pose from outside (one propagated with the
autopilot) as ``prior_map_T_camera``.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from tagdock.camera import CameraModel
from tagdock.detect import TagDetection
from tagdock.errors import LocalizationError
from tagdock.localize.config import LocalizerConfig
from tagdock.localize.observations import MapCorners, match_tags
from tagdock.localize.pnp import PnpSolver
from tagdock.localize.priors import (
    DepthOffset,
    FramePriors,
    PriorMonitor,
    VehicleSample,
)
from tagdock.localize.projection import Reprojection
from tagdock.localize.result import LocalizationResult, Method, PriorsReport, Reason, dropout
from tagdock.localize.trilateration import trilaterate
from tagdock.tagmap import TagMap


class Localizer:
    """Localizes frames of one camera against a tag map.

    Keeps the last ``pnp`` fix to resolve single-tag ambiguity in the next frames,
    the depth offset and the attitude check; call :meth:`reset` when the map
    changes. Not thread-safe; cheap to build.
    """

    def __init__(self, camera: CameraModel, config: LocalizerConfig | None = None) -> None:
        self.camera = camera
        self.config = config or LocalizerConfig()
        self._reprojection = Reprojection(camera)
        self._pnp = PnpSolver(self._reprojection, self.config)
        self._last_map_T_camera: np.ndarray | None = None
        self._frames_since_fix = 0
        self._corners = MapCorners()
        self.depth_offset = DepthOffset(self.config.depth_offset_walk_m_s)
        self.monitor = PriorMonitor(self.config)

    @property
    def last_map_T_camera(self) -> np.ndarray | None:
        """The last ``pnp`` fix, the prior of the next frames (None once it is older
        than ``prior_max_frames`` calls)."""
        if self._last_map_T_camera is None:
            return None
        if self._frames_since_fix > self.config.prior_max_frames:
            return None
        return self._last_map_T_camera.copy()

    def reset(self) -> None:
        """Forget the previous fix, the depth offset and the attitude checks (call on
        a map swap: the new map's origin and level may differ)."""
        self._last_map_T_camera = None
        self._corners.clear()
        self.depth_offset.reset()
        self.monitor.reset()

    def localize(
        self,
        tags: list[TagDetection],
        tag_map: TagMap | None,
        method: str = "pnp",
        prior_map_T_camera: np.ndarray | None = None,
        vehicle: VehicleSample | None = None,
        vehicle_missing: str | None = None,
    ) -> LocalizationResult:
        """The camera pose of one frame from its detected tags.

        ``vehicle``: the autopilot's roll, pitch and depth at the frame's capture and
        the camera mount; in a gravity-aligned map (and with ``pnp``) they pick the
        twin and enter the fit as priors (see :mod:`~tagdock.localize.priors`);
        ``vehicle_missing`` says why there is none (reported in ``priors``).
        ``prior_map_T_camera`` (for example a pose propagated with the autopilot's
        attitude) replaces the previous fix as the tie-breaker between twin poses
        that the tags (and priors) allow about equally well (see
        :class:`LocalizerConfig`); it never moves a pose and never enters the fit.
        Only its rotation is used, so an attitude with any translation will do.
        Raises :class:`LocalizationError` only for bad arguments (unknown method,
        malformed prior); every frame yields a fix or a dropout.
        """
        try:
            method = Method(method)
        except ValueError:
            raise LocalizationError(
                f"unknown localization method {method!r} (pnp or trilateration)"
            ) from None
        prior = _check_prior(prior_map_T_camera)
        if method == Method.PNP:
            self._frames_since_fix += 1
        if tag_map is None:
            return dropout(method, Reason.NO_MAP)
        if not tags:
            return dropout(method, Reason.NO_TAGS)
        observations, rejected = match_tags(tags, tag_map, self._corners)
        if method != Method.PNP:
            return trilaterate(observations, rejected, self.config, self._reprojection)
        if prior is None:
            prior = self.last_map_T_camera
        priors, missing = self._frame_priors(tag_map, vehicle, vehicle_missing)
        # a live map's tags were placed from a few viewpoints at first: their errors
        # are shared (tagdock.localize.pnp, PnpSolver._shared_map_error)
        shared = isinstance(tag_map.extra.get("live_map"), dict)
        result = self._pnp.solve(observations, rejected, prior, priors, shared)
        if missing is not None and result.priors is None:
            result = replace(result, priors=PriorsReport(reason=missing))
        self._learn(result, priors)
        if result.ok:
            self._last_map_T_camera = result.map_T_camera.copy()
            self._frames_since_fix = 0
        return result

    def _frame_priors(
        self, tag_map: TagMap, vehicle: VehicleSample | None, missing: str | None
    ) -> tuple[FramePriors | None, str | None]:
        cfg = self.config
        if vehicle is None:
            return None, missing
        if not tag_map.gravity_aligned:
            return None, "the map is not gravity-aligned"
        attitude = None if cfg.attitude_sigma_deg is None else math.radians(cfg.attitude_sigma_deg)
        z_target = depth_sigma = None
        offset = self.depth_offset
        if cfg.depth_sigma_m is not None and vehicle.depth is not None and offset.value is not None:
            z_target = offset.value - vehicle.depth
            depth_sigma = math.sqrt(cfg.depth_sigma_m**2 + offset.predicted_variance(vehicle.stamp))
        return FramePriors(vehicle, attitude, z_target, depth_sigma, self.monitor.reason), None

    def _learn(self, result: LocalizationResult, priors: FramePriors | None) -> None:
        """The attitude check and the depth offset learn from this frame."""
        report = result.priors
        if priors is None or report is None:
            return
        if report.check is not None:
            self.monitor.record(report.check == "failed", report.tilt_error_deg or 0.0)
        sample, sigma = priors.sample, self.config.depth_sigma_m
        if result.ok and report.body_height is not None and sample.depth is not None and sigma:
            z, variance = report.body_height
            self.depth_offset.update(sample.depth + z, variance + sigma**2, sample.stamp)


def _check_prior(prior_map_T_camera: np.ndarray | None) -> np.ndarray | None:
    if prior_map_T_camera is None:
        return None
    prior = np.asarray(prior_map_T_camera, dtype=float)
    if prior.shape != (4, 4) or not np.all(np.isfinite(prior)):
        raise LocalizationError("prior_map_T_camera must be a finite 4x4 transform")
    return prior
