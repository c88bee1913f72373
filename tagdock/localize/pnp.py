"""Multi-tag PnP: every corner of every visible map tag in one problem for
``map_T_camera``, with the autopilot's roll/pitch and depth as extra rows.

1. Candidates (:meth:`PnpSolver.solve`): each tag's two IPPE twins composed with
   its ``map_T_tag``, scored on all tags with a per-tag Cauchy loss.
2. The best candidate is refined on all corners (pixels, through the lens model):
   OpenCV's ``solvePnPRefineLM`` when every tag agrees (:meth:`PnpSolver.fit_fast`),
   else an iteratively reweighted LM with the Cauchy loss, so a moved or misread tag
   cannot drag the pose. If that leaves no agreeing majority, a few other candidates
   are tried.
3. Only (nearly) coplanar tags admit a mirrored second pose: then the other twin and
   the best different-looking candidate are refined too. With vehicle priors
   (:mod:`~tagdock.localize.priors`) every distinct minimum is refined again with
   them and the joint costs decide (a twin whose roll/pitch disagree with gravity
   loses by hundreds of chi-square units); without them, or when they cannot tell,
   close minima are ambiguous and the previous fix (or a given pose) picks one
   (:meth:`PnpSolver.choose`), else the frame is an ``ambiguous`` dropout.
4. Tags whose RMS corner error exceeds ``outlier_px`` are rejected and named; the
   rest (a strict majority, or an ``outlier`` dropout) get a final least-squares fit
   on corners whitened by the noise model (:mod:`~tagdock.localize.noise`) and the
   prior rows, a covariance and a protection level (:meth:`PnpSolver.finish`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from tagdock.geometry import invert, rotation_error, rvec_tvec_to_transform
from tagdock.localize.config import LocalizerConfig
from tagdock.localize.covariance import pnp_covariance
from tagdock.localize.integrity import multipliers, protection_level
from tagdock.localize.lm import FINAL_TOLERANCE, corner_rows, levenberg_marquardt
from tagdock.localize.noise import scale_pattern, tag_sigmas, whiteners
from tagdock.localize.observations import Observation, has_pose
from tagdock.localize.priors import FramePriors, body_height
from tagdock.localize.projection import MIN_DEPTH, Reprojection, tag_rms
from tagdock.localize.result import (
    LocalizationResult,
    Method,
    PriorsReport,
    Reason,
    Status,
    TagReason,
    dropout,
    outlier_reasons,
)

PLANAR_DEG = 25.0  # tags whose normals are all this close may have a mirrored twin pose
MORE_SEEDS = 4  # extra seeds tried when the best one leaves no agreeing majority
SEED_TOLERANCE = 1e-6  # LM tolerance for the seeds that only look for other minima
LM_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 1e-9)  # OpenCV's LM
JOINT_MINIMA = 3  # distinct minima refined again with the vehicle priors


@dataclass(frozen=True, eq=False)
class Fit:
    """One local minimum of the corner fit (``cost``: pixels squared, or chi-square
    units for a whitened fit with priors)."""

    map_T_camera: np.ndarray
    tag_rms: np.ndarray  # (n,) RMS corner distance per tag, px
    cost: float
    tight: bool = False  # converged to the final tolerance
    weighted: bool = False  # the whitened fit with this frame's priors (finish's own kind)


@dataclass(frozen=True, eq=False)
class Problem:
    """One frame's observations stacked for the solvers."""

    observations: list[Observation]
    rejected: dict[int, str]
    points_map: np.ndarray  # (4n, 3)
    pixels: np.ndarray  # (4n, 2)
    sigmas: np.ndarray  # (n,) corner noise per tag, px
    shared_map_error: bool = False  # the map tags' errors are taken as one (a live map)

    @property
    def ids(self) -> list[int]:
        return [o.id for o in self.observations]


class PnpSolver:
    """The ``pnp`` method for one camera and config (stateless between frames)."""

    def __init__(self, reprojection: Reprojection, config: LocalizerConfig) -> None:
        self.reprojection = reprojection
        self.config = config

    def solve(
        self,
        observations: list[Observation],
        rejected: dict[int, str],
        prior: np.ndarray | None,
        priors: FramePriors | None = None,
        shared_map_error: bool = False,
    ) -> LocalizationResult:
        """The fix of one frame's observations, or a dropout. ``prior`` (a
        ``map_T_camera``, only its rotation is used) picks between ambiguous twins;
        ``priors`` are the autopilot's attitude and depth for this frame;
        ``shared_map_error``: the map tags' covariances are one shared error (a live
        map), not independent ones."""
        if not observations:
            return dropout(Method.PNP, Reason.TOO_FEW_TAGS, rejected)
        problem = Problem(
            observations,
            rejected,
            np.concatenate([o.corners_map for o in observations]),
            np.concatenate([o.corners_px for o in observations]),
            tag_sigmas(observations, self.config),
            shared_map_error,
        )
        candidates = [twin for o in observations for twin in o.twins]
        scores = self.score_candidates(candidates, problem.points_map, problem.pixels)
        order = [int(i) for i in np.argsort(scores) if np.isfinite(scores[i])]
        if not any(has_pose(o) for o in observations):
            no_pose = {o.id: TagReason.NON_FINITE.value for o in observations}
            return dropout(Method.PNP, Reason.TOO_FEW_TAGS, {**rejected, **no_pose})
        fits = self._seed_fits(problem, candidates, scores, order) if order else []
        if not fits:
            return dropout(Method.PNP, Reason.OUTLIER, rejected)
        fits.sort(key=lambda f: f.cost)
        minima = self._distinct(fits)
        chosen = self.choose(problem, minima, prior, priors)
        if isinstance(chosen, LocalizationResult):
            return chosen
        fit, used_prior, frame_priors, report = chosen
        return self.finish(problem, fit, used_prior, frame_priors, report)

    def _distinct(self, fits: list[Fit]) -> list[Fit]:
        minima = [fits[0]]
        for fit in fits[1:]:
            if all(
                rotation_error(fit.map_T_camera, m.map_T_camera)
                > math.radians(self.config.twin_merge_deg)
                for m in minima
            ):
                minima.append(fit)
        return minima

    def _seed_fits(
        self, problem: Problem, candidates: list[np.ndarray], scores: np.ndarray, order: list[int]
    ) -> list[Fit]:
        """Seed the robust fit with the best candidate. Only tags that are (nearly)
        coplanar leave room for a second, mirrored minimum: then also seed with that
        tag's other twin and the best candidate that looks different from the first."""
        first = order[0]
        normals = np.stack([o.map_R_tag[:, 2] for o in problem.observations])
        planar = bool(np.all(normals @ normals[0] > math.cos(math.radians(PLANAR_DEG))))

        def different() -> list[int]:
            return [
                i
                for i in order[1:]
                if i != (first ^ 1)
                and rotation_error(candidates[i], candidates[first]) > math.radians(3.0)
            ]

        seeds = [first, first ^ 1, *different()[:1]] if planar else [first]
        fits = self._fit_seeds(seeds, candidates, scores, problem)
        n = len(problem.observations)
        if not fits or 2 * int(np.sum(fits[0].tag_rms <= self.config.outlier_px)) <= n:
            # The best candidate may come from a misfit tag: try a few others.
            extra = [i for i in different() if i not in seeds][:MORE_SEEDS]
            fits += self._fit_seeds(extra, candidates, scores, problem)
        return fits

    # -- choosing between minima -----------------------------------------------------------

    def choose(
        self,
        problem: Problem,
        minima: list[Fit],
        prior: np.ndarray | None,
        priors: FramePriors | None,
    ) -> tuple[Fit, bool, FramePriors | None, PriorsReport | None] | LocalizationResult:
        """The minimum to keep, whether something besides the tags picked it, the
        priors to finish with and their report; or the dropout when no majority
        agrees or the minima are ambiguous and nothing tells them apart."""
        cfg = self.config
        chosen = minima[0]
        n = len(problem.observations)
        if 2 * int(np.sum(chosen.tag_rms <= cfg.outlier_px)) <= n:
            outliers = outlier_reasons(problem.ids, chosen.tag_rms, chosen.tag_rms > cfg.outlier_px)
            return dropout(Method.PNP, Reason.OUTLIER, {**problem.rejected, **outliers})
        gap = self._gap(problem, minima[0], minima[1]) if len(minima) > 1 else math.inf
        ambiguous = len(minima) > 1 and (
            gap < cfg.ambiguity_gap or self._ratio(minima[0], minima[1]) > cfg.ambiguity_ratio
        )
        report = None
        if priors is not None:
            report = self._check(problem, chosen, priors, clear=gap >= cfg.prior_override_gap)
            if not priors.active:
                report = replace(report, attitude=False, depth=False, reason=priors.off_reason)
            elif len(minima) == 1:
                if report.check == "failed" or priors.dof == 0:
                    return chosen, False, None, report
                return chosen, False, priors, report
            else:
                joint = self._joint(problem, minima, priors, prior)
                if joint:
                    picked = self._pick(joint, prior)
                    if picked is None:
                        return dropout(Method.PNP, Reason.AMBIGUOUS, problem.rejected, report)
                    fit, by_prior = picked
                    used = PriorsReport(
                        attitude=priors.attitude_sigma is not None,
                        depth=priors.z_target is not None,
                        # a vision twin that gravity overturned says nothing against it
                        check=None if report.check == "failed" else report.check,
                        tilt_error_deg=report.tilt_error_deg,
                    )
                    turned = rotation_error(fit.map_T_camera, minima[0].map_T_camera)
                    flipped = turned > math.radians(cfg.twin_merge_deg)
                    return fit, flipped or ambiguous or by_prior, priors, used
                report = replace(
                    report, attitude=False, depth=False, reason="no twin agrees with it"
                )
        if len(minima) > 1 and prior is not None and (ambiguous or gap < cfg.prior_override_gap):
            errors = [rotation_error(m.map_T_camera, prior) for m in minima[:2]]
            k = int(np.argmin(errors))
            if errors[k] <= math.radians(cfg.prior_max_deg):
                return minima[k], k == 1 or ambiguous, None, report
        if ambiguous:
            return dropout(Method.PNP, Reason.AMBIGUOUS, problem.rejected, report)
        return chosen, False, None, report

    def _check(self, problem: Problem, fit: Fit, priors: FramePriors, clear: bool) -> PriorsReport:
        """The vision-only minimum against the autopilot: the normalized innovation of
        roll/pitch (its covariance the tags' plus the autopilot's), a ``check`` only
        when the tags alone fix roll/pitch to ``prior_check_max_deg`` and ``clear``
        (no near twin)."""
        cfg = self.config
        report = PriorsReport(
            attitude=priors.attitude_sigma is not None, depth=priors.z_target is not None
        )
        if priors.attitude_sigma is None:
            return report
        inliers = fit.tag_rms <= cfg.outlier_px
        state = self._whitened_state(problem, fit.map_T_camera, inliers, None)
        if state is None:
            return report
        _, J = state
        H = J.T @ J
        if np.linalg.cond(H) > 1e14:
            return report
        tilt = FramePriors(priors.sample, priors.attitude_sigma, None, None)
        r_p, J_p = tilt.rows(fit.map_T_camera)
        vision = J_p @ np.linalg.solve(H, J_p.T)  # in units of the prior's variance
        nis = float(r_p @ np.linalg.solve(vision + np.eye(2), r_p))
        error_deg = math.degrees(float(np.linalg.norm(r_p)) * priors.attitude_sigma)
        vision_sd_deg = math.degrees(
            math.sqrt(float(np.linalg.eigvalsh(vision)[-1])) * priors.attitude_sigma
        )
        if not clear or vision_sd_deg > cfg.prior_check_max_deg:
            return replace(report, tilt_error_deg=error_deg)
        if nis > tilt.gate(cfg.prior_gate_probability):
            return PriorsReport(
                reason=f"attitude disagrees with the tags by {error_deg:.1f} deg on this frame",
                check="failed",
                tilt_error_deg=error_deg,
            )
        return replace(report, check="passed", tilt_error_deg=error_deg)

    def _joint(
        self, problem: Problem, minima: list[Fit], priors: FramePriors, prior: np.ndarray | None
    ) -> list[Fit]:
        """The minima refined with the priors on the tags that agree with the best
        one (so their costs compare), and a start with the previous pose's rotation
        (a small far tag's twins can both be well off the truth, whose minimum with
        gravity only a start near it finds); those that agree with the priors
        (chi-square gate), distinct and best first."""
        cfg = self.config
        gate = priors.gate(cfg.prior_gate_probability)
        inliers = minima[0].tag_rms <= cfg.outlier_px
        starts = [fit.map_T_camera for fit in minima[:JOINT_MINIMA]]
        if prior is not None:
            starts.append(_rotated_seed(prior, minima[0].map_T_camera, problem, inliers))
        joint = []
        for start in starts:
            refined = self.refine(problem, start, inliers, priors)
            if refined is not None:
                r_p, _ = priors.rows(refined.map_T_camera)
                if float(r_p @ r_p) <= gate:
                    joint.append(refined)
        joint.sort(key=lambda f: f.cost)
        return self._distinct(joint) if joint else []

    def _pick(self, fits: list[Fit], prior: np.ndarray | None) -> tuple[Fit, bool] | None:
        """The best of the joint minima if clearly better than the next (by
        ``ambiguity_gap``), else the one the previous pose is near (``True``: it
        decided), else None (ambiguous)."""
        cfg = self.config
        if len(fits) == 1 or fits[1].cost - fits[0].cost >= cfg.ambiguity_gap:
            return fits[0], False
        if prior is None:
            return None
        errors = [rotation_error(f.map_T_camera, prior) for f in fits[:2]]
        k = int(np.argmin(errors))
        return (fits[k], True) if errors[k] <= math.radians(cfg.prior_max_deg) else None

    # -- scoring and fitting ---------------------------------------------------------------

    def robust_cost(self, rms: np.ndarray) -> float:
        """Sum over tags of a Cauchy loss of the tag's RMS corner error, scale
        ``outlier_px``: the squared error (4 rms^2) for agreeing tags, only
        logarithmic growth for the others, so one far-off tag cannot drag the pose."""
        c2 = self.config.outlier_px**2
        return float(4.0 * c2 * np.sum(np.log1p(rms**2 / c2)))

    def score_candidates(
        self, candidates: list[np.ndarray], points_map: np.ndarray, pixels: np.ndarray
    ) -> np.ndarray:
        """Robust cost of each candidate pose over all tags (inf if a point is behind)."""
        stacked = np.stack(candidates)
        R, t = stacked[:, :3, :3], stacked[:, :3, 3]
        p_c = np.einsum("cji,cnj->cni", R, points_map[None] - t[:, None, :])  # R^T (p - t)
        valid = np.all(p_c[:, :, 2] >= MIN_DEPTH, axis=1)
        p_c[:, :, 2] = np.maximum(p_c[:, :, 2], MIN_DEPTH)
        px = self.reprojection.project(p_c.reshape(-1, 3)).reshape(len(candidates), -1, 2)
        r2 = np.square(px - pixels).reshape(len(candidates), -1, 8).sum(axis=2)
        c2 = self.config.outlier_px**2
        cost = 4.0 * c2 * np.log1p(0.25 * r2 / c2).sum(axis=1)
        return np.where(valid, cost, np.inf)

    def fit_robust(
        self,
        map_T_camera: np.ndarray,
        points_map: np.ndarray,
        pixels: np.ndarray,
        tolerance: float = FINAL_TOLERANCE,
    ) -> Fit | None:
        """Levenberg-Marquardt on the pixel corner error with per-tag Cauchy weights
        (iteratively reweighted): finds the minimum a seed leads to."""
        c = self.config.outlier_px

        def weights(r: np.ndarray) -> np.ndarray:
            return np.repeat(1.0 / (1.0 + (tag_rms(r) / c) ** 2), 8)

        out = levenberg_marquardt(
            map_T_camera,
            corner_rows(self.reprojection, points_map, pixels),
            self.config.max_iterations,
            tolerance,
            cost=lambda r: self.robust_cost(tag_rms(r)),
            weights=weights,
        )
        if out is None:
            return None
        T, r, cost = out
        return Fit(T, tag_rms(r), cost, tolerance <= FINAL_TOLERANCE)

    def refine(
        self,
        problem: Problem,
        map_T_camera: np.ndarray,
        inliers: np.ndarray,
        priors: FramePriors | None,
    ) -> Fit | None:
        """Least squares on the inlier tags' whitened corners and the prior rows;
        ``cost`` in chi-square units, ``tag_rms`` in pixels over every tag."""
        rows = self._rows(problem, map_T_camera, inliers, priors)
        out = levenberg_marquardt(map_T_camera, rows, self.config.max_iterations)
        if out is None:
            return None
        T, _, cost = out
        rms = self.reprojection.tag_errors(T, problem.points_map, problem.pixels)
        return Fit(T, rms, cost, tight=True, weighted=True)

    def _rows(
        self,
        problem: Problem,
        map_T_camera: np.ndarray,
        inliers: np.ndarray,
        priors: FramePriors | None,
    ):
        kept = [o for o, keep in zip(problem.observations, inliers, strict=True) if keep]
        mask = np.repeat(inliers, 4)
        whiten = whiteners(kept, map_T_camera, self.reprojection, self.config)
        extra = None if priors is None or priors.dof == 0 else priors.rows
        return corner_rows(
            self.reprojection, problem.points_map[mask], problem.pixels[mask], whiten, extra
        )

    def _whitened_state(
        self,
        problem: Problem,
        map_T_camera: np.ndarray,
        inliers: np.ndarray,
        priors: FramePriors | None,
    ) -> tuple[np.ndarray, np.ndarray] | None:
        return self._rows(problem, map_T_camera, inliers, priors)(map_T_camera)

    def fit_fast(
        self, map_T_camera: np.ndarray, points_map: np.ndarray, pixels: np.ndarray
    ) -> Fit | None:
        """OpenCV's Levenberg-Marquardt (C++, radial-tangential model) on all corners;
        None for a fisheye lens or when some tag disagrees (then the robust fit runs)."""
        camera = self.reprojection.camera
        if camera.model != "pinhole":
            return None
        camera_T_map = invert(map_T_camera)
        # only a seed for the LM: cv2's conversion (1e-7 off near a half turn) is 20x faster
        rvec, _ = cv2.Rodrigues(camera_T_map[:3, :3])
        tvec = camera_T_map[:3, 3:].copy()
        rvec, tvec = cv2.solvePnPRefineLM(
            points_map, pixels, camera.K, camera.dist, rvec, tvec, LM_CRITERIA
        )
        refined = invert(rvec_tvec_to_transform(rvec, tvec))
        rms = self.reprojection.tag_errors(refined, points_map, pixels)
        if not np.all(rms <= self.config.outlier_px):
            return None
        return Fit(refined, rms, float(4.0 * np.sum(rms**2)), tight=True)

    def _fit_seeds(
        self, seeds: list[int], candidates: list[np.ndarray], scores: np.ndarray, problem: Problem
    ) -> list[Fit]:
        fits = []
        for k, i in enumerate(seeds):
            if not np.isfinite(scores[i]):
                continue
            fit = self.fit_fast(candidates[i], problem.points_map, problem.pixels)
            if fit is None:
                tolerance = FINAL_TOLERANCE if k == 0 else SEED_TOLERANCE
                fit = self.fit_robust(candidates[i], problem.points_map, problem.pixels, tolerance)
            if fit is not None:
                fits.append(fit)
        return fits

    def _gap(self, problem: Problem, best: Fit, other: Fit) -> float:
        """How much worse ``other`` explains the tags that agree with ``best``: the
        difference of squared corner errors in units of each tag's corner variance."""
        inliers = best.tag_rms <= self.config.outlier_px
        variance = problem.sigmas[inliers] ** 2
        sse_best = float(np.sum(4.0 * best.tag_rms[inliers] ** 2 / variance))
        sse_other = float(np.sum(4.0 * other.tag_rms[inliers] ** 2 / variance))
        return sse_other - sse_best

    def _ratio(self, best: Fit, other: Fit) -> float:
        """RMS error ratio (best / other, 0..1) over the tags that agree with ``best``."""
        inliers = best.tag_rms <= self.config.outlier_px
        sse_best = float(np.sum(best.tag_rms[inliers] ** 2))
        sse_other = float(np.sum(other.tag_rms[inliers] ** 2))
        return math.sqrt(sse_best / max(sse_other, 1e-300))

    # -- the fix ---------------------------------------------------------------------------

    def finish(
        self,
        problem: Problem,
        chosen: Fit,
        used_prior: bool,
        priors: FramePriors | None,
        report: PriorsReport | None,
    ) -> LocalizationResult:
        """Keep the agreeing tags (a strict majority), refine on them with the priors,
        add a covariance and a protection level."""
        cfg = self.config
        n = len(problem.observations)
        inliers = chosen.tag_rms <= cfg.outlier_px
        T, rms = chosen.map_T_camera, chosen.tag_rms
        # a joint fit with the priors on these very tags is already the final fit
        for _ in range(0 if chosen.weighted and priors is not None else 3):
            if 2 * int(inliers.sum()) <= n:
                break
            fit = self.refine(problem, T, inliers, priors)
            if fit is None:
                break
            T, rms = fit.map_T_camera, fit.tag_rms
            updated = rms <= cfg.outlier_px
            if np.array_equal(updated, inliers):
                break
            inliers = updated
        rejected = {**problem.rejected, **outlier_reasons(problem.ids, rms, ~inliers)}
        if 2 * int(inliers.sum()) <= n or not np.array_equal(rms <= cfg.outlier_px, inliers):
            return dropout(Method.PNP, Reason.OUTLIER, rejected, report)
        state = self._whitened_state(problem, T, inliers, priors)
        kept = [o for o, keep in zip(problem.observations, inliers, strict=True) if keep]
        whiten = whiteners(kept, T, self.reprojection, cfg)
        solved = None
        if state is not None:
            pattern = scale_pattern(kept, cfg)
            shared = None
            if pattern is not None:
                shared = np.einsum("kij,kj->ki", whiten, pattern.reshape(-1, 8)).reshape(-1)
            solved = pnp_covariance(state[1], state[0], cfg, shared)
        if solved is None:
            return dropout(Method.PNP, Reason.AMBIGUOUS, rejected, report)
        covariance, inflation, shared_v = solved
        common = self._shared_map_error(problem, kept, inliers, whiten, state[1], inflation)
        if common is not None:
            covariance = covariance + common
        rotation_sd = math.sqrt(max(float(np.linalg.eigvalsh(covariance[:3, :3])[-1]), 0.0))
        if multipliers(cfg.integrity_risk)[1] * rotation_sd > math.radians(
            cfg.max_rotation_uncertainty_deg
        ):
            return dropout(Method.PNP, Reason.AMBIGUOUS, rejected, report)
        r, J = state
        corner = 8 * len(kept)
        level = protection_level(
            T,
            covariance,
            J[:corner].reshape(-1, 8, 6),
            r[:corner].reshape(-1, 8),
            J[corner:],
            inflation,
            shared_v,
            common,
            cfg.integrity_risk,
            cfg.tag_fault_probability,
        )
        if report is not None and priors is not None:
            report = replace(
                report, body_height=self._height_without_depth(T, r, J, corner, priors, inflation)
            )
        pixels = self.reprojection.residuals(
            T,
            problem.points_map[np.repeat(inliers, 4)],
            problem.pixels[np.repeat(inliers, 4)],
            False,
        )
        sse = float(pixels[0] @ pixels[0]) if pixels is not None else math.nan
        status, reason = Status.FIX, None
        if (cfg.alert_limit_h_m is not None and level.horizontal > cfg.alert_limit_h_m) or (
            cfg.alert_limit_v_m is not None and level.vertical > cfg.alert_limit_v_m
        ):
            status, reason = Status.DROPOUT, Reason.INTEGRITY
        return LocalizationResult(
            status=status,
            method=Method.PNP,
            map_T_camera=T,
            covariance=covariance,
            tags_used=sorted(i for i, keep in zip(problem.ids, inliers, strict=True) if keep),
            tags_rejected=rejected,
            reason=reason,
            reprojection_rms=math.sqrt(sse / (4 * len(kept))),
            used_prior=used_prior,
            protection_level=level,
            priors=report,
        )

    def _shared_map_error(
        self,
        problem: Problem,
        kept: list[Observation],
        inliers: np.ndarray,
        whiten: np.ndarray,
        J: np.ndarray,
        inflation: float,
    ) -> np.ndarray | None:
        """With ``problem.shared_map_error`` (a live map), the map's share of the fix
        covariance as if the k tags' errors were one shared error, to add to the fix:
        ``(k - 1)`` times the share the whitening gives when they are independent
        (their marginal covariances averaging out over the tags). A young live map's
        tag errors are shared (its anchor's, carried to every tag it placed): on a
        cold start in the dock scene 3.6-21 % of fixes were beyond three sigmas
        without it, none with it. A batch map's are not taken as shared (its fixes
        already claim twice their error, and would claim four times). None without
        map covariances or with one tag. ``kept``: the inlier tags' observations,
        ``whiten`` their whiteners, ``J`` the fix's whitened Jacobian."""
        if not problem.shared_map_error or len(kept) < 2:
            return None
        if all(o.tag_covariance is None for o in kept):
            return None
        # the corner rows without the map's covariance: each tag's block unwhitened by
        # its factor (whiten's inverse) and whitened by its corner sigma alone
        corner = 8 * len(kept)
        blocks = np.linalg.inv(whiten) @ J[:corner].reshape(-1, 8, 6)
        plain = blocks / problem.sigmas[inliers][:, None, None]
        J_plain = np.vstack([plain.reshape(corner, 6), J[corner:]])
        H_map, H_plain = J.T @ J, J_plain.T @ J_plain
        if np.linalg.cond(H_map) > 1e14 or np.linalg.cond(H_plain) > 1e14:
            return None
        share = np.linalg.inv(H_map) - np.linalg.inv(H_plain)
        values, vectors = np.linalg.eigh(0.5 * (share + share.T))
        share = (vectors * np.maximum(values, 0.0)) @ vectors.T
        return (len(kept) - 1) * inflation * share

    def _height_without_depth(
        self,
        T: np.ndarray,
        r: np.ndarray,
        J: np.ndarray,
        corner: int,
        priors: FramePriors,
        inflation: float,
    ) -> tuple[float, float] | None:
        """The body's height in the map and its variance from this frame's rows less
        the depth row (one Gauss-Newton step away from the joint solution)."""
        keep = len(r) - (1 if priors.z_target is not None else 0)
        H = J[:keep].T @ J[:keep]
        if np.linalg.cond(H) > 1e12:
            return None
        H_inv = np.linalg.inv(H)
        delta = -H_inv @ (J[:keep].T @ r[:keep])
        z, d = body_height(T, priors.sample.body_T_camera)
        return z + float(d @ delta), float(d @ H_inv @ d) * inflation


def _rotated_seed(
    prior: np.ndarray, fit: np.ndarray, problem: Problem, inliers: np.ndarray
) -> np.ndarray:
    """A ``map_T_camera`` with the prior's rotation that sees the agreeing tags'
    centres where ``fit`` does: camera position ``c - R_prior t`` with ``c`` their mean
    centre in the map and ``t`` in the camera."""
    centre = np.mean(
        [o.centre_map for o, ok in zip(problem.observations, inliers, strict=True) if ok], axis=0
    )
    centre_camera = fit[:3, :3].T @ (centre - fit[:3, 3])
    out = np.eye(4)
    out[:3, :3] = prior[:3, :3]
    out[:3, 3] = centre - prior[:3, :3] @ centre_camera
    return out
