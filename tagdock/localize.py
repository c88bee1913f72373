"""One frame's camera pose from detected tags and a tag map.

Two methods:

- ``pnp`` (default): every corner of every visible map tag in one perspective-n-point
  problem for ``map_T_camera``.

  1. Candidates: each tag's two IPPE solutions (``TagDetection.camera_T_tag`` and
     ``camera_T_tag_alt``, translation rescaled to the map's tag size) composed with
     its ``map_T_tag``; each is scored on all tags with a per-tag Cauchy loss.
  2. The best candidate is refined with Levenberg-Marquardt on all corners (pixels,
     through the camera's distortion model): OpenCV's ``solvePnPRefineLM`` when every
     tag agrees, else our own iteratively reweighted LM with the Cauchy loss, so a
     moved or misread tag cannot drag the pose. If the result leaves no agreeing
     majority, a few other candidates are tried.
  3. Only (nearly) coplanar tags admit a mirrored second pose: then the other twin
     and the best different-looking candidate are refined too. Two distinct minima
     whose errors are close (see :class:`LocalizerConfig`) are ``ambiguous``: the one
     closest to the previous fix (or the given prior) is taken, else the frame is an
     ``ambiguous`` dropout. This is what makes a single tag usable without flips.
  4. Tags whose RMS corner error exceeds ``outlier_px`` are rejected and named in
     ``tags_rejected``; the rest (a strict majority, or the frame is an ``outlier``
     dropout) get a final least-squares fit and a 6x6 covariance
     ``sigma_px^2 (J^T J)^-1``, inflated when the residual is larger than the noise.

- ``trilateration``: the original study's range-only method, kept for comparison:
  ranges to four or more tag centres, least squares for the position only (see
  :meth:`Localizer._trilaterate` for the orientation it reports).

Every call returns a :class:`LocalizationResult`: a fix, or a dropout with a
:class:`Reason`. Tags seen but absent from the map are ``too_few_tags`` (each named
``not_in_map`` in ``tags_rejected``). Pure numpy, OpenCV and scipy; no threads,
logging or I/O.

Covariances are 6x6 in GTSAM's Pose3 tangent order (rx, ry, rz, tx, ty, tz) for a
perturbation on the right, in the camera frame: ``map_T_camera @ Exp(xi)``, so the
translation block is in camera axes. The position covariance in the map frame is
``R @ cov[3:, 3:] @ R.T`` with ``R = map_T_camera[:3, :3]``
(:attr:`LocalizationResult.position_covariance_map`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from tagdock.camera import CameraModel
from tagdock.detect import TagDetection
from tagdock.errors import LocalizationError
from tagdock.geometry import invert, make_transform, rotation_error
from tagdock.tagmap import TagMap

MIN_DEPTH = 1e-3  # metres: corners closer to (or behind) the camera plane make a pose invalid
PLANAR_DEG = 25.0  # tags whose normals are all this close may have a mirrored twin pose
MORE_SEEDS = 4  # extra seeds tried when the best one leaves no agreeing majority
FINAL_TOLERANCE = 1e-10  # LM stops when the cost falls by less than this (relative)
SEED_TOLERANCE = 1e-6  # the same for the seeds that only look for other minima
LM_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 1e-9)  # OpenCV's LM


class Status(StrEnum):
    FIX = "fix"
    DROPOUT = "dropout"


class Method(StrEnum):
    PNP = "pnp"
    TRILATERATION = "trilateration"


class Reason(StrEnum):
    """Why a frame has no fix (shown by the agent, the topside and the dashboard)."""

    NO_TAGS = "no_tags"  # no tag detected in the frame
    TOO_FEW_TAGS = "too_few_tags"  # tags seen, but too few usable ones in the map
    AMBIGUOUS = "ambiguous"  # the geometry allows two poses and nothing tells them apart
    OUTLIER = "outlier"  # the tags disagree and no consistent majority remains
    NO_MAP = "no_map"  # no map to localize against


class TagReason(StrEnum):
    """Why one tag was left out of a fix (values of ``tags_rejected``, possibly
    followed by ``": detail"``)."""

    NOT_IN_MAP = "not_in_map"
    DUPLICATE_ID = "duplicate_id"  # the id was detected more than once in the frame
    NON_FINITE = "non_finite"  # corners or pose with NaN/inf
    OUTLIER = "outlier"  # disagrees with the other tags (moved or misread)


@dataclass(frozen=True)
class LocalizerConfig:
    """Noise model and gates of the localizer.

    ``sigma_px`` is the corner noise (pixels, per image coordinate) that the
    covariance and the ambiguity test assume; ``outlier_px`` is the largest RMS
    corner error (pixels) a tag may have under the fitted pose and still count
    as agreeing. Two solutions are ambiguous when the worse one's squared error
    exceeds the better one's by less than ``ambiguity_gap * sigma_px**2`` or when
    their RMS errors have a ratio above ``ambiguity_ratio``; solutions whose
    rotations differ by less than ``twin_merge_deg`` count as one. A previous pose
    resolves an ambiguity only if the chosen twin is within ``prior_max_deg`` of it.
    A prior also overrides a solution that is clear by the numbers above but whose
    gap is below ``prior_override_gap`` (in ``sigma_px**2``) when only the other twin
    agrees with the prior: corners biased by blur can make the wrong twin fit better.
    The localizer's own previous fix serves as the prior for at most
    ``prior_max_frames`` calls after it (a stale pose says little about the twins).
    """

    sigma_px: float = 0.15
    outlier_px: float = 2.5
    ambiguity_gap: float = 25.0
    ambiguity_ratio: float = 0.5
    twin_merge_deg: float = 2.0
    prior_max_deg: float = 30.0
    prior_override_gap: float = 100.0
    prior_max_frames: int = 50
    inflate_covariance: bool = True
    max_iterations: int = 30
    trilateration_min_tags: int = 4
    trilateration_rotation_sigma: float = 1.0  # rad: the "don't trust me" rotation block

    def __post_init__(self) -> None:
        for name in (
            "sigma_px",
            "outlier_px",
            "ambiguity_gap",
            "twin_merge_deg",
            "prior_max_deg",
            "prior_override_gap",
            "trilateration_rotation_sigma",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LocalizationError(f"LocalizerConfig.{name} must be positive, got {value!r}")
        if not 0 < self.ambiguity_ratio <= 1:
            raise LocalizationError(
                f"LocalizerConfig.ambiguity_ratio must be in (0, 1], got {self.ambiguity_ratio!r}"
            )
        if self.prior_max_frames < 1:
            raise LocalizationError("LocalizerConfig.prior_max_frames must be at least 1")
        if self.max_iterations < 1:
            raise LocalizationError("LocalizerConfig.max_iterations must be at least 1")
        if self.trilateration_min_tags < 4:
            raise LocalizationError("LocalizerConfig.trilateration_min_tags must be at least 4")


@dataclass(frozen=True, eq=False)
class LocalizationResult:
    """One frame's outcome: a fix (``map_T_camera`` set) or a dropout (``reason`` set).

    ``covariance`` is 6x6, order (rx, ry, rz, tx, ty, tz), for a right perturbation in
    the camera frame (``map_T_camera @ Exp(xi)``, GTSAM's Pose3 convention).
    ``reprojection_rms`` is the RMS corner distance in pixels over the tags used.
    ``tags_rejected`` maps an id to a :class:`TagReason` value, maybe with ``": detail"``.
    ``used_prior`` says that the previous (or given) pose picked between ambiguous twins.
    """

    status: Status
    method: Method
    map_T_camera: np.ndarray | None = None
    covariance: np.ndarray | None = None
    tags_used: list[int] = field(default_factory=list)
    tags_rejected: dict[int, str] = field(default_factory=dict)
    reason: Reason | None = None
    reprojection_rms: float | None = None
    used_prior: bool = False

    @property
    def ok(self) -> bool:
        return self.status == Status.FIX

    @property
    def position_covariance_map(self) -> np.ndarray | None:
        """The 3x3 position covariance in the map frame."""
        if self.covariance is None or self.map_T_camera is None:
            return None
        R = self.map_T_camera[:3, :3]
        return R @ self.covariance[3:, 3:] @ R.T


@dataclass(frozen=True, eq=False)
class _Observation:
    """A detected tag that is in the map, with everything the solvers need."""

    id: int
    detection: TagDetection
    corners_px: np.ndarray  # (4, 2)
    corners_map: np.ndarray  # (4, 3)
    centre_map: np.ndarray  # (3,)
    map_R_tag: np.ndarray  # (3, 3)
    twins: tuple[np.ndarray, np.ndarray]  # map_T_camera from the two IPPE solutions
    range: float  # metres, scaled to the map's tag size


@dataclass(frozen=True, eq=False)
class _Fit:
    map_T_camera: np.ndarray
    tag_rms: np.ndarray  # (n,) RMS corner distance per tag, px
    cost: float
    tight: bool = False  # converged to the final tolerance (no need to refine again)


class Localizer:
    """Localizes frames of one camera against a tag map.

    Keeps the last ``pnp`` fix to resolve single-tag ambiguity in the next frames;
    call :meth:`reset` when the map changes. Not thread-safe; cheap to build.
    """

    def __init__(self, camera: CameraModel, config: LocalizerConfig | None = None) -> None:
        self.camera = camera
        self.config = config or LocalizerConfig()
        self._last_map_T_camera: np.ndarray | None = None
        self._frames_since_fix = 0
        self._corner_cache: tuple[TagMap | None, dict[int, np.ndarray]] = (None, {})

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
        """Forget the previous fix (call on a map swap)."""
        self._last_map_T_camera = None
        self._corner_cache = (None, {})

    def localize(
        self,
        tags: list[TagDetection],
        tag_map: TagMap | None,
        method: str = "pnp",
        prior_map_T_camera: np.ndarray | None = None,
    ) -> LocalizationResult:
        """The camera pose of one frame from its detected tags.

        ``prior_map_T_camera`` (for example a pose propagated with the autopilot's
        attitude) replaces the previous fix as the tie-breaker between twin poses
        that the tags allow about equally well (see :class:`LocalizerConfig`); it
        never moves a pose and never enters the fit. Only its rotation is used, so
        an attitude with any translation will do.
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
            return _dropout(method, Reason.NO_MAP)
        if not tags:
            return _dropout(method, Reason.NO_TAGS)
        observations, rejected = self._observations(tags, tag_map)
        if method == Method.PNP:
            if prior is None:
                prior = self.last_map_T_camera
            result = self._pnp(observations, rejected, prior)
            if result.ok:
                self._last_map_T_camera = result.map_T_camera.copy()
                self._frames_since_fix = 0
            return result
        return self._trilaterate(observations, rejected)

    # -- shared ---------------------------------------------------------------------------

    def _observations(
        self, tags: list[TagDetection], tag_map: TagMap
    ) -> tuple[list[_Observation], dict[int, str]]:
        rejected: dict[int, str] = {}
        counts: dict[int, int] = {}
        for det in tags:
            counts[det.id] = counts.get(det.id, 0) + 1
        observations = []
        for det in tags:
            if counts[det.id] > 1:
                rejected[det.id] = TagReason.DUPLICATE_ID.value
                continue
            if det.id not in tag_map:
                rejected[det.id] = TagReason.NOT_IN_MAP.value
                continue
            corners = np.asarray(det.corners, dtype=float).reshape(4, 2)
            if not (
                np.all(np.isfinite(corners))
                and np.all(np.isfinite(det.camera_T_tag))
                and np.all(np.isfinite(det.camera_T_tag_alt))
            ):
                rejected[det.id] = TagReason.NON_FINITE.value
                continue
            tag = tag_map[det.id]
            scale = tag.size / det.size  # the map's size wins over the detector's guess
            corners_map = self._corners_map(tag_map, det.id)
            twins = []
            for camera_T_tag in (det.camera_T_tag, det.camera_T_tag_alt):
                # map_T_camera = map_T_tag @ inv(camera_T_tag), translation scaled
                tag_R_camera = camera_T_tag[:3, :3].T
                tag_T_camera = make_transform(
                    tag_R_camera, -scale * tag_R_camera @ camera_T_tag[:3, 3]
                )
                twins.append(tag.map_T_tag @ tag_T_camera)
            observations.append(
                _Observation(
                    id=det.id,
                    detection=det,
                    corners_px=corners,
                    corners_map=corners_map,
                    centre_map=tag.map_T_tag[:3, 3],
                    map_R_tag=tag.map_T_tag[:3, :3],
                    twins=(twins[0], twins[1]),
                    range=det.range * scale,
                )
            )
        return observations, rejected

    def _corners_map(self, tag_map: TagMap, tag_id: int) -> np.ndarray:
        """``tag_map[tag_id].corners_map()``, cached for the map last used."""
        if self._corner_cache[0] is not tag_map:
            self._corner_cache = (tag_map, {})
        cache = self._corner_cache[1]
        if tag_id not in cache:
            cache[tag_id] = tag_map[tag_id].corners_map()
        return cache[tag_id]

    def _project(self, points_camera: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of points (N, 3) in the camera frame."""
        cam = self.camera
        if cam.model == "pinhole" and not cam.is_distorted:
            z = points_camera[:, 2]
            return np.stack(
                [
                    cam.fx * points_camera[:, 0] / z + cam.cx,
                    cam.fy * points_camera[:, 1] / z + cam.cy,
                ],
                axis=1,
            )
        return cam.project(points_camera)

    def _project_jacobian(self, points_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and their derivative (N, 2, 3) w.r.t. the camera-frame point."""
        cam = self.camera
        n = len(points_camera)
        if cam.model == "pinhole" and not cam.is_distorted:
            x, y, z = points_camera.T
            inv_z = 1.0 / z
            px = np.stack([cam.fx * x * inv_z + cam.cx, cam.fy * y * inv_z + cam.cy], axis=1)
            d = np.zeros((n, 2, 3))
            d[:, 0, 0] = cam.fx * inv_z
            d[:, 0, 2] = -cam.fx * x * inv_z**2
            d[:, 1, 1] = cam.fy * inv_z
            d[:, 1, 2] = -cam.fy * y * inv_z**2
            return px, d
        pts = points_camera.reshape(-1, 1, 3)
        zero = np.zeros(3)
        if cam.model == "fisheye":
            px, jac = cv2.fisheye.projectPoints(pts, zero, zero, cam.K, cam.dist)
            d_dt = jac[:, 11:14]  # columns: f(2), c(2), k(4), rvec(3), tvec(3), alpha
        else:
            px, jac = cv2.projectPoints(pts, zero, zero, cam.K, cam.dist)
            d_dt = jac[:, 3:6]  # columns: rvec(3), tvec(3), f(2), c(2), distortion
        # With rvec = tvec = 0 the derivative w.r.t. tvec is the one w.r.t. the point.
        return px.reshape(n, 2), d_dt.reshape(n, 2, 3)

    def _residuals(
        self, map_T_camera: np.ndarray, points_map: np.ndarray, pixels: np.ndarray, jacobian: bool
    ) -> tuple[np.ndarray, np.ndarray | None] | None:
        """Reprojection residuals (N*2,) and, if asked, their Jacobian (N*2, 6) w.r.t. a
        right perturbation ``map_T_camera @ Exp(rx, ry, rz, tx, ty, tz)``; None when a
        point is behind the camera."""
        # camera_T_map applied to the points: R^T (p - t)
        p_c = (points_map - map_T_camera[:3, 3]) @ map_T_camera[:3, :3]
        if np.any(p_c[:, 2] < MIN_DEPTH):
            return None
        if not jacobian:
            return (self._project(p_c) - pixels).reshape(-1), None
        px, d_px = self._project_jacobian(p_c)
        # p_c' = Exp(-xi) p_c ~= p_c + [p_c]x r - t, and a [p]x = (a x p) for a row a.
        J = np.empty((len(p_c), 2, 6))
        a0, a1, a2 = d_px[:, :, 0], d_px[:, :, 1], d_px[:, :, 2]
        x, y, z = p_c[:, None, 0], p_c[:, None, 1], p_c[:, None, 2]
        J[:, :, 0] = a1 * z - a2 * y
        J[:, :, 1] = a2 * x - a0 * z
        J[:, :, 2] = a0 * y - a1 * x
        J[:, :, 3:] = -d_px
        J = J.reshape(-1, 6)
        return (px - pixels).reshape(-1), J

    # -- pnp ------------------------------------------------------------------------------

    def _tag_rms(self, residuals: np.ndarray) -> np.ndarray:
        return np.sqrt(np.square(residuals).reshape(-1, 8).sum(axis=1) * 0.25)

    def _tag_errors(
        self, map_T_camera: np.ndarray, points_map: np.ndarray, pixels: np.ndarray
    ) -> np.ndarray:
        """RMS corner distance (px) of each tag; inf for a tag with a corner behind."""
        camera_T_map = invert(map_T_camera)
        p_c = points_map @ camera_T_map[:3, :3].T + camera_T_map[:3, 3]
        behind = np.any((p_c[:, 2] < MIN_DEPTH).reshape(-1, 4), axis=1)
        p_c[:, 2] = np.maximum(p_c[:, 2], MIN_DEPTH)
        rms = self._tag_rms(self._project(p_c) - pixels)
        rms[behind] = np.inf
        return rms

    def _robust_cost(self, tag_rms: np.ndarray) -> float:
        """Sum over tags of a Cauchy loss of the tag's RMS corner error, scale
        ``outlier_px``: the squared error (4 rms^2) for agreeing tags, only
        logarithmic growth for the others, so one far-off tag cannot drag the pose."""
        c2 = self.config.outlier_px**2
        return float(4.0 * c2 * np.sum(np.log1p(tag_rms**2 / c2)))

    def _score_candidates(
        self, candidates: list[np.ndarray], points_map: np.ndarray, pixels: np.ndarray
    ) -> np.ndarray:
        """Robust cost of each candidate pose over all tags (inf if a point is behind)."""
        stacked = np.stack(candidates)
        R, t = stacked[:, :3, :3], stacked[:, :3, 3]
        p_c = np.einsum("cji,cnj->cni", R, points_map[None] - t[:, None, :])  # R^T (p - t)
        valid = np.all(p_c[:, :, 2] >= MIN_DEPTH, axis=1)
        p_c[:, :, 2] = np.maximum(p_c[:, :, 2], MIN_DEPTH)
        px = self._project(p_c.reshape(-1, 3)).reshape(len(candidates), -1, 2)
        r2 = np.square(px - pixels).reshape(len(candidates), -1, 8).sum(axis=2)
        c2 = self.config.outlier_px**2
        cost = 4.0 * c2 * np.log1p(0.25 * r2 / c2).sum(axis=1)
        return np.where(valid, cost, np.inf)

    def _fit(
        self,
        map_T_camera: np.ndarray,
        points_map: np.ndarray,
        pixels: np.ndarray,
        robust: bool,
        tolerance: float = FINAL_TOLERANCE,
    ) -> _Fit | None:
        """Levenberg-Marquardt on the corner reprojection error, with per-tag Cauchy
        weights (iteratively reweighted) when ``robust``; stops when the cost falls by
        less than ``tolerance`` (relative) or the step is below 1e-9."""
        cfg = self.config
        c = cfg.outlier_px

        def cost_of(residuals: np.ndarray) -> float:
            if robust:
                return self._robust_cost(self._tag_rms(residuals))
            return float(residuals @ residuals)

        state = self._residuals(map_T_camera, points_map, pixels, jacobian=True)
        if state is None:
            return None
        r, J = state
        cost = cost_of(r)
        lam = 1e-4
        T = map_T_camera
        for _ in range(cfg.max_iterations):
            if robust:
                rms = self._tag_rms(r)
                w = np.repeat(1.0 / (1.0 + (rms / c) ** 2), 8)
            else:
                w = np.ones(len(r))
            H = J.T @ (J * w[:, None])
            g = J.T @ (w * r)
            accepted = converged = False
            for _attempt in range(8):
                A = H + lam * np.diag(np.diag(H)) + 1e-12 * np.eye(6)
                step = -np.linalg.solve(A, g)
                # Decrease the quadratic model promises; too small means converged.
                predicted = -2.0 * float(g @ step) - float(step @ H @ step)
                if predicted <= tolerance * cost or np.linalg.norm(step) < 1e-9:
                    converged = True
                    break
                T_new = T @ _exp(step)
                new = self._residuals(T_new, points_map, pixels, jacobian=True)
                if new is not None and cost_of(new[0]) <= cost:
                    new_cost = cost_of(new[0])
                    T, (r, J) = T_new, new
                    decrease = cost - new_cost
                    cost = new_cost
                    lam = max(lam * 0.1, 1e-9)
                    accepted = True
                    break
                lam *= 10.0
            if converged or not accepted or decrease <= tolerance * cost:
                break
        return _Fit(T, self._tag_rms(r), cost, tolerance <= FINAL_TOLERANCE)

    def _pnp(
        self, observations: list[_Observation], rejected: dict[int, str], prior: np.ndarray | None
    ) -> LocalizationResult:
        cfg = self.config
        if not observations:
            return _dropout(Method.PNP, Reason.TOO_FEW_TAGS, rejected)
        points_map = np.concatenate([o.corners_map for o in observations])
        pixels = np.concatenate([o.corners_px for o in observations])
        candidates = [twin for o in observations for twin in o.twins]
        scores = self._score_candidates(candidates, points_map, pixels)
        order = [int(i) for i in np.argsort(scores) if np.isfinite(scores[i])]
        if not order:
            return _dropout(Method.PNP, Reason.OUTLIER, rejected)

        # Seed the robust fit with the best candidate. Only tags that are (nearly)
        # coplanar leave room for a second, mirrored minimum: then also seed with that
        # tag's other twin and the best candidate that looks different from the first.
        first = order[0]
        normals = np.stack([o.map_R_tag[:, 2] for o in observations])
        planar = bool(np.all(normals @ normals[0] > math.cos(math.radians(PLANAR_DEG))))

        def different() -> list[int]:
            return [
                i
                for i in order[1:]
                if i != (first ^ 1)
                and rotation_error(candidates[i], candidates[first]) > math.radians(3.0)
            ]

        seeds = [first, first ^ 1, *different()[:1]] if planar else [first]
        fits = self._fit_seeds(seeds, candidates, scores, points_map, pixels)
        if not fits or 2 * int(np.sum(fits[0].tag_rms <= cfg.outlier_px)) <= len(observations):
            # The best candidate may come from a misfit tag: try a few others.
            extra = [i for i in different() if i not in seeds][:MORE_SEEDS]
            fits += self._fit_seeds(extra, candidates, scores, points_map, pixels)
        if not fits:
            return _dropout(Method.PNP, Reason.OUTLIER, rejected)
        fits.sort(key=lambda f: f.cost)
        minima = [fits[0]]
        for fit in fits[1:]:
            if all(
                rotation_error(fit.map_T_camera, m.map_T_camera) > math.radians(cfg.twin_merge_deg)
                for m in minima
            ):
                minima.append(fit)

        chosen, used_prior = minima[0], False
        if 2 * int(np.sum(chosen.tag_rms <= cfg.outlier_px)) <= len(observations):
            outliers = _outliers(observations, chosen.tag_rms, chosen.tag_rms > cfg.outlier_px)
            return _dropout(Method.PNP, Reason.OUTLIER, {**rejected, **outliers})
        if len(minima) > 1:
            gap = self._gap(minima[0], minima[1])
            ambiguous = gap < cfg.ambiguity_gap or self._ratio(minima[0], minima[1]) > (
                cfg.ambiguity_ratio
            )
            if prior is not None and (ambiguous or gap < cfg.prior_override_gap):
                errors = [rotation_error(m.map_T_camera, prior) for m in minima[:2]]
                k = int(np.argmin(errors))
                if errors[k] <= math.radians(cfg.prior_max_deg):
                    chosen, used_prior = minima[k], k == 1 or ambiguous
                elif ambiguous:
                    return _dropout(Method.PNP, Reason.AMBIGUOUS, rejected)
            elif ambiguous:
                return _dropout(Method.PNP, Reason.AMBIGUOUS, rejected)

        return self._finish(observations, rejected, points_map, pixels, chosen, used_prior)

    def _fit_seeds(
        self,
        seeds: list[int],
        candidates: list[np.ndarray],
        scores: np.ndarray,
        points_map: np.ndarray,
        pixels: np.ndarray,
    ) -> list[_Fit]:
        fits = []
        for k, i in enumerate(seeds):
            if not np.isfinite(scores[i]):
                continue
            fit = self._fit_fast(candidates[i], points_map, pixels)
            if fit is None:
                tolerance = FINAL_TOLERANCE if k == 0 else SEED_TOLERANCE
                fit = self._fit(candidates[i], points_map, pixels, robust=True, tolerance=tolerance)
            if fit is not None:
                fits.append(fit)
        return fits

    def _fit_fast(
        self, map_T_camera: np.ndarray, points_map: np.ndarray, pixels: np.ndarray
    ) -> _Fit | None:
        """OpenCV's Levenberg-Marquardt (C++, radial-tangential model) on all corners;
        None for a fisheye lens or when some tag disagrees (then the robust fit runs)."""
        if self.camera.model != "pinhole":
            return None
        camera_T_map = invert(map_T_camera)
        rvec, _ = cv2.Rodrigues(camera_T_map[:3, :3])
        tvec = camera_T_map[:3, 3:].copy()
        rvec, tvec = cv2.solvePnPRefineLM(
            points_map, pixels, self.camera.K, self.camera.dist, rvec, tvec, LM_CRITERIA
        )
        R, _ = cv2.Rodrigues(rvec)
        refined = invert(make_transform(R, tvec))
        tag_rms = self._tag_errors(refined, points_map, pixels)
        if not np.all(tag_rms <= self.config.outlier_px):
            return None
        return _Fit(refined, tag_rms, float(4.0 * np.sum(tag_rms**2)), tight=True)

    def _gap(self, best: _Fit, other: _Fit) -> float:
        """How much worse ``other`` explains the tags that agree with ``best``: the
        difference of squared errors in units of ``sigma_px**2``."""
        cfg = self.config
        inliers = best.tag_rms <= cfg.outlier_px
        sse_best = float(4.0 * np.sum(best.tag_rms[inliers] ** 2))
        sse_other = float(4.0 * np.sum(other.tag_rms[inliers] ** 2))
        return (sse_other - sse_best) / cfg.sigma_px**2

    def _ratio(self, best: _Fit, other: _Fit) -> float:
        """RMS error ratio (best / other, 0..1) over the tags that agree with ``best``."""
        inliers = best.tag_rms <= self.config.outlier_px
        sse_best = float(np.sum(best.tag_rms[inliers] ** 2))
        sse_other = float(np.sum(other.tag_rms[inliers] ** 2))
        return math.sqrt(sse_best / max(sse_other, 1e-300))

    def _finish(
        self,
        observations: list[_Observation],
        rejected: dict[int, str],
        points_map: np.ndarray,
        pixels: np.ndarray,
        chosen: _Fit,
        used_prior: bool,
    ) -> LocalizationResult:
        """Keep the agreeing tags (a strict majority), refine on them, add a covariance."""
        cfg = self.config
        n = len(observations)
        inliers = chosen.tag_rms <= cfg.outlier_px
        T = chosen.map_T_camera
        tag_rms = chosen.tag_rms
        # A tight robust fit in which every tag agrees is already the least-squares fit.
        for _ in range(0 if inliers.all() and chosen.tight else 3):
            if 2 * int(inliers.sum()) <= n:
                break
            mask = np.repeat(inliers, 4)
            fit = self._fit(T, points_map[mask], pixels[mask], robust=False)
            if fit is None:
                break
            T = fit.map_T_camera
            tag_rms = self._tag_errors(T, points_map, pixels)
            updated = tag_rms <= cfg.outlier_px
            if np.array_equal(updated, inliers):
                break
            inliers = updated
        if 2 * int(inliers.sum()) <= n or not np.array_equal(tag_rms <= cfg.outlier_px, inliers):
            return _dropout(
                Method.PNP,
                Reason.OUTLIER,
                {**rejected, **_outliers(observations, tag_rms, ~inliers)},
            )

        mask = np.repeat(inliers, 4)
        r, J = self._residuals(T, points_map[mask], pixels[mask], jacobian=True)
        sse = float(r @ r)
        covariance = self._covariance(J, sse)
        return LocalizationResult(
            status=Status.FIX,
            method=Method.PNP,
            map_T_camera=T,
            covariance=covariance,
            tags_used=sorted(o.id for o, keep in zip(observations, inliers, strict=True) if keep),
            tags_rejected={**rejected, **_outliers(observations, tag_rms, ~inliers)},
            reprojection_rms=math.sqrt(sse / (len(r) // 2)),
            used_prior=used_prior,
        )

    def _covariance(self, J: np.ndarray, sse: float) -> np.ndarray | None:
        """sigma^2 (J^T J)^-1, inflated when the residual is larger than the noise."""
        cfg = self.config
        H = J.T @ J
        if np.linalg.cond(H) > 1e14:
            return None
        scale = 1.0
        dof = len(J) - 6
        if cfg.inflate_covariance and dof > 0:
            scale = max(1.0, sse / (dof * cfg.sigma_px**2))
        covariance = np.linalg.inv(H) * cfg.sigma_px**2 * scale
        return 0.5 * (covariance + covariance.T)

    # -- trilateration --------------------------------------------------------------------

    def _trilaterate(
        self, observations: list[_Observation], rejected: dict[int, str]
    ) -> LocalizationResult:
        """The seed study's method: position from ranges to tag centres.

        The study had no orientation; the rotation reported here is the mean of the
        per-tag rotations ``map_R_tag @ tag_R_camera`` (from each tag's chosen IPPE
        solution, flips included), and its covariance block is a large constant
        (``trilateration_rotation_sigma``): only the position block is meaningful.
        """
        cfg = self.config
        if len(observations) < cfg.trilateration_min_tags:
            return _dropout(Method.TRILATERATION, Reason.TOO_FEW_TAGS, rejected)
        centres = np.stack([o.centre_map for o in observations])
        ranges = np.array([o.range for o in observations])
        # Range noise from the corner noise: r ~ f s / side, so dr ~ r * dside / side.
        sigmas = np.array(
            [
                max(o.range * cfg.sigma_px / max(o.detection.side_px, 1e-6), 1e-6)
                for o in observations
            ]
        )
        normals = np.stack([o.map_R_tag[:, 2] for o in observations])
        start = _trilateration_start(centres, ranges, normals)
        if start is None:
            return _dropout(Method.TRILATERATION, Reason.AMBIGUOUS, rejected)

        def residuals(p: np.ndarray) -> np.ndarray:
            return (np.linalg.norm(centres - p, axis=1) - ranges) / sigmas

        solution = least_squares(residuals, start, method="lm")
        position = solution.x
        J = solution.jac
        H = J.T @ J
        if not np.all(np.isfinite(position)) or np.linalg.cond(H) > 1e12:
            return _dropout(Method.TRILATERATION, Reason.AMBIGUOUS, rejected)
        scale = 1.0
        dof = len(ranges) - 3
        if cfg.inflate_covariance and dof > 0:
            scale = max(1.0, float(solution.fun @ solution.fun) / dof)
        position_cov_map = np.linalg.inv(H) * scale

        map_R_cameras = [
            (o.twins[0])[:3, :3] for o in observations
        ]  # twins[0] = map_T_tag @ inv(camera_T_tag) of the chosen IPPE solution
        map_R_camera = Rotation.from_matrix(np.stack(map_R_cameras)).mean().as_matrix()
        map_T_camera = make_transform(map_R_camera, position)
        covariance = np.zeros((6, 6))
        covariance[:3, :3] = np.eye(3) * cfg.trilateration_rotation_sigma**2
        covariance[3:, 3:] = map_R_camera.T @ position_cov_map @ map_R_camera

        points_map = np.concatenate([o.corners_map for o in observations])
        pixels = np.concatenate([o.corners_px for o in observations])
        state = self._residuals(map_T_camera, points_map, pixels, jacobian=False)
        rms = None if state is None else math.sqrt(float(state[0] @ state[0]) / len(pixels))
        return LocalizationResult(
            status=Status.FIX,
            method=Method.TRILATERATION,
            map_T_camera=map_T_camera,
            covariance=0.5 * (covariance + covariance.T),
            tags_used=sorted(o.id for o in observations),
            tags_rejected=dict(rejected),
            reprojection_rms=rms,
        )


def _trilateration_start(
    centres: np.ndarray, ranges: np.ndarray, normals: np.ndarray
) -> np.ndarray | None:
    """Linearised closed form: subtracting the first sphere from the others gives
    ``2 (c_i - c_0) . p = r_0^2 - r_i^2 + |c_i|^2 - |c_0|^2``. With (nearly) coplanar
    centres the offset from the plane comes from the mean range, on the side the tags
    face. None when the centres are (nearly) collinear."""
    origin = centres.mean(axis=0)
    c = centres - origin
    A = 2.0 * (c[1:] - c[0])
    b = ranges[0] ** 2 - ranges[1:] ** 2 + np.sum(c[1:] ** 2, axis=1) - np.sum(c[0] ** 2)
    _, s, Vt = np.linalg.svd(A)
    if len(s) < 2 or s[1] < 1e-3 * s[0]:
        return None
    if len(s) >= 3 and s[2] >= 0.05 * s[0]:
        return origin + np.linalg.lstsq(A, b, rcond=None)[0]
    # Planar: solve in the plane, then step off it along the normal.
    basis = Vt[:2]
    in_plane = np.linalg.lstsq(A @ basis.T, b, rcond=None)[0] @ basis
    normal = Vt[2]
    if normal @ normals.mean(axis=0) < 0:
        normal = -normal
    distances = ranges**2 - np.sum((in_plane - c) ** 2, axis=1)
    height = math.sqrt(max(float(np.mean(distances)), 0.0))
    return origin + in_plane + height * normal


def _exp(xi: np.ndarray) -> np.ndarray:
    """Retraction used by the solver: rotation ``exp(r)`` and translation ``t``."""
    R, _ = cv2.Rodrigues(xi[:3].reshape(3, 1))
    return make_transform(R, xi[3:])


def _outliers(
    observations: list[_Observation], tag_rms: np.ndarray, mask: np.ndarray
) -> dict[int, str]:
    return {
        o.id: f"{TagReason.OUTLIER.value}: {rms:.1f} px rms"
        for o, rms, bad in zip(observations, tag_rms, mask, strict=True)
        if bad
    }


def _dropout(
    method: Method, reason: Reason, rejected: dict[int, str] | None = None
) -> LocalizationResult:
    return LocalizationResult(
        status=Status.DROPOUT, method=method, reason=reason, tags_rejected=dict(rejected or {})
    )


def _check_prior(prior_map_T_camera: np.ndarray | None) -> np.ndarray | None:
    if prior_map_T_camera is None:
        return None
    prior = np.asarray(prior_map_T_camera, dtype=float)
    if prior.shape != (4, 4) or not np.all(np.isfinite(prior)):
        raise LocalizationError("prior_map_T_camera must be a finite 4x4 transform")
    return prior
