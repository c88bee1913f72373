"""Incremental mapping with iSAM2 (:class:`Mapper`): feed frames, read the map any time.

The same keyframes, measurements and factors as ``build_map``, added to one
iSAM2 graph keyframe by keyframe, for live updates where a batch solve per frame
would not pay off: the agent's ``--live-map`` runs it on board. The vehicle priors
(roll/pitch, depth) enter keyframe by keyframe too
(:class:`~tagdock.mapping.vehicle.IncrementalPriors`).

Outliers are handled as in batch mapping, without its hindsight: a detection of a
placed tag that reprojects worse than LOCALIZE_INLIER_PX from the camera the other
tags give never enters (a misread), and after each update the new measurements
reprojecting worse than ``reject_px`` at the estimate are taken out of the graph
again (a moved tag, a bad corner), never a camera's last two or a tag's last one.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, P, X

from tagdock.camera import CameraModel
from tagdock.detect import TagDetection
from tagdock.errors import MappingError
from tagdock.geometry import invert, rotation_error
from tagdock.mapping.assemble import Assembly, assemble, finite
from tagdock.mapping.config import DEFAULT_CONFIG, MappingConfig, check_prior
from tagdock.mapping.graph import GraphBuilder, first_line, gauge_factors, poses_from_values
from tagdock.mapping.initialize import (
    LOCALIZE_INLIER_PX,
    MAPPER_VIEWS_TO_PLACE,
    choose_tag_pose,
    localize_camera,
    pinning_sigma,
)
from tagdock.mapping.keyframes import FrameStats, Keyframe, KeyframeSelector, by_id
from tagdock.mapping.measurements import (
    Measurement,
    Poses,
    measurement_rms,
    pick_twin,
    reprojection_rms,
)
from tagdock.mapping.vehicle import IncrementalPriors, VehicleSample, VehicleSamples, anchor_gauge
from tagdock.tagmap import Tag, TagMap

# iSAM2 relinearizes a variable whose update exceeds this (rad / m): 2 mm keeps the
# incremental map within half a millimetre of the batch one.
ISAM2_RELINEARIZE_THRESHOLD = 0.002
# ... checked every this many updates (a relinearization is the slow update: about
# one in 25, so p95 stays low); current_map() relinearizes before it reads the
# estimate unless told not to. New cameras and tags are placed from the estimate
# (not the first guesses of the tags they are placed from), so the estimate between
# relinearizations stays close: about 0.1 mm off the converged one.
ISAM2_RELINEARIZE_SKIP = 25
ISAM2_SETTLE_UPDATES = 2
# A long run must not grow what every keyframe revisits: keyframes waiting to be
# placed, and the held views of a tag not placed yet, keep only the newest this many.
MAX_WAITING_KEYFRAMES = 100
MAX_HELD_VIEWS = 100
# A placed tag votes on its pose again after every this many views of it were rejected
# (it may sit on its wrong IPPE twin); a new pose needs all but a tenth of its kept
# views and half of its rejected ones to fit it (within reject_px), and a temporary
# prior of these sigmas (rad, m) carries the estimate there.
REVOTE_VIEWS = 4
REVOTE_KEPT_FIT = 0.9
REVOTE_REJECTED_FIT = 0.5
REVOTE_PRIOR_SIGMAS = (0.01, 0.001)
REVOTE_SETTLE_UPDATES = 2


class Mapper:
    """Incremental mapping with iSAM2: feed frames, read the current map any time.

    Keyframes follow the same rules as ``build_map``. A keyframe enters the
    graph once two of its tags are placed, or one seen unambiguously; until then
    it waits (the first keyframe that sees the anchor starts the map). A new tag
    waits for MAPPER_VIEWS_TO_PLACE keyframe views before it is placed, so that
    the views vote on its IPPE twin.

    ``vehicle``: the attitude/depth samples that ``config.attitude_sigma_deg`` /
    ``config.depth_sigma_m`` use, looked up by stamp (a frame may also bring its own
    :class:`~tagdock.mapping.vehicle.VehicleSample`); the map is then gravity-aligned
    from the keyframe that starts it, or stays in the anchor's frame when that
    keyframe has no attitude sample (the report says so). Not thread-safe.
    """

    def __init__(
        self,
        camera: CameraModel,
        config: MappingConfig = DEFAULT_CONFIG,
        prior: TagMap | None = None,
        vehicle: VehicleSamples | None = None,
    ) -> None:
        check_prior(prior, config)
        self.camera = camera
        self.config = config
        self.prior = prior
        self.vehicle = vehicle
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(ISAM2_RELINEARIZE_THRESHOLD)
        params.relinearizeSkip = ISAM2_RELINEARIZE_SKIP
        # Cholesky is about 3x faster than QR and keeps a quarter of the memory per
        # keyframe; the vehicle priors' gauge leaves directions almost free (FREE_SIGMA
        # against HELD_SIGMA), which only QR factors
        params.setFactorization("QR" if config.vehicle_priors else "CHOLESKY")
        self._isam = gtsam.ISAM2(params)
        self._builder = GraphBuilder(camera, config)  # the builder of the one iSAM2 graph
        self._selector = KeyframeSelector(config)
        self._stats = FrameStats()
        self._priors = IncrementalPriors(config, prior) if config.vehicle_priors else None
        self._keyframes: list[Keyframe] = []
        self._samples: dict[int, VehicleSample | None] = {}
        self._waiting: list[Keyframe] = []
        self._cameras: dict[int, np.ndarray] = {}
        self._tags: dict[int, np.ndarray] = {}
        self._held: dict[int, list[tuple[int, TagDetection]]] = {}
        self._contested: dict[int, list[tuple[int, TagDetection]]] = {}  # rejected views
        self._rejected_since_vote: Counter[int] = Counter()
        self._revoted: list[dict[str, Any]] = []
        self._measurements: list[Measurement] = []
        self._slots: dict[int, list[int]] = {}  # id(measurement) -> its factors in iSAM2
        self._kept_per_keyframe: Counter[int] = Counter()
        self._kept_per_tag: Counter[int] = Counter()
        self._anchor: int | None = None
        self._seeded = False
        self._dropped_waiting = 0
        self._update_s: list[float] = []
        self._update_cpu_s: list[float] = []
        self._rejected: list[dict[str, Any]] = []

    # -- feeding ----------------------------------------------------------------------------

    def add_frame(
        self, stamp: float, tags: list[TagDetection], sample: VehicleSample | None = None
    ) -> bool:
        """Take one frame's detections (any frame: non-keyframes are only counted);
        True when it became a keyframe. ``sample``: the autopilot's attitude and depth
        at this frame (default: looked up in ``vehicle``)."""
        self._stats.add(tags, self.config.max_ambiguity, self.config.min_tags)
        tags_by_id = by_id(tags)
        if not self._selector.accept(tags_by_id):
            return False
        self._add(stamp, tags_by_id, sample)
        return True

    def add_keyframe(
        self, stamp: float, tags: list[TagDetection], sample: VehicleSample | None = None
    ) -> None:
        """Take a frame already chosen as a keyframe by a
        :class:`~tagdock.mapping.keyframes.KeyframeSelector` elsewhere (the agent
        chooses them in its frame loop); the report counts only these frames."""
        self._stats.add(tags, self.config.max_ambiguity, self.config.min_tags)
        self._add(stamp, by_id(tags), sample)

    def _add(
        self, stamp: float, tags: dict[int, TagDetection], sample: VehicleSample | None
    ) -> None:
        if sample is None and self.vehicle is not None:
            sample = self.vehicle.at(stamp, self.config.vehicle_max_dt)
        kf = Keyframe(len(self._keyframes), float(stamp), tags)
        self._keyframes.append(kf)
        self._samples[kf.index] = sample
        self._waiting.append(kf)
        if len(self._waiting) > MAX_WAITING_KEYFRAMES:
            dropped = self._waiting.pop(0)
            self._samples.pop(dropped.index, None)
            self._dropped_waiting += 1
        self._drain()

    def _drain(self) -> None:
        while True:
            for kf in self._waiting:
                if self._integrate(kf):
                    self._waiting.remove(kf)
                    break
            else:
                return

    # -- the graph ----------------------------------------------------------------------------

    def _seed(self, kf: Keyframe) -> bool:
        """Start the map at this keyframe (its gauge and seed tags); False when it
        cannot (no anchor or prior tag in view, or an ambiguous view of the anchor
        where the vehicle priors would take the frame's up from it)."""
        if self.prior is not None and self.config.anchor is None:
            seeds = {i: self.prior[i].map_T_tag for i in kf.tags if i in self.prior}
            gauge = gauge_factors(seeds, self.prior)
        else:
            anchor = self._choose_anchor() if self.config.anchor is None else self.config.anchor
            if anchor is None or anchor not in kf.tags:
                return False
            if self.prior is not None:
                if anchor not in self.prior:
                    raise MappingError(f"anchor tag {anchor} is not in the prior map")
                seeds = {i: self.prior[i].map_T_tag for i in kf.tags if i in self.prior}
                gauge = gauge_factors(seeds, self.prior)
            else:
                seeds, gauge = self._anchor_seed(kf, anchor)
                if not seeds:
                    return False
            self._anchor = anchor
        if not seeds:
            return False
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        graph.push_back(gauge)
        for j, map_T_tag in seeds.items():
            self._builder.add_tag(graph, values, j, kf.tags[j].size, map_T_tag)
            self._tags[j] = map_T_tag
        self._update(graph, values)
        self._seeded = True
        return True

    def _choose_anchor(self) -> int | None:
        """The anchor of a map without a prior: chosen once MAPPER_VIEWS_TO_PLACE
        keyframes wait (no second tag is placed sooner), the tag with the most
        unambiguous views among them, then the one whose views pin the camera best
        (median :func:`~tagdock.mapping.initialize.pinning_sigma`). Until other
        viewpoints tie the tags together every fix inherits the anchor's error, and a
        far anchor's is tens of times a near one's; one that leaves the view at once
        would hold every keyframe back. Batch mapping, with the whole stream to hand,
        keeps the lowest id."""
        if self._anchor is None:
            first = self._waiting[:MAPPER_VIEWS_TO_PLACE]
            if len(first) < MAPPER_VIEWS_TO_PLACE:
                return None
            limit = self.config.max_ambiguity

            def rank(tag_id: int) -> tuple[int, float, int]:
                views = [kf.tags[tag_id] for kf in first if tag_id in kf.tags]
                clear = [pinning_sigma(self.camera, d) for d in views if d.ambiguity <= limit]
                return -len(clear), float(np.median(clear)) if clear else math.inf, tag_id

            self._anchor = min({i for kf in first for i in kf.tags}, key=rank)
        return self._anchor

    def _anchor_seed(
        self, kf: Keyframe, anchor: int
    ) -> tuple[dict[int, np.ndarray], gtsam.NonlinearFactorGraph]:
        """The anchor's seed pose and gauge: the identity, or gravity-aligned by the
        keyframe's attitude sample (empty when its view of the anchor is ambiguous)."""
        priors = self._priors
        if priors is not None and priors.on and not priors.aligned:
            d = kf.tags[anchor]
            if d.ambiguity > self.config.max_ambiguity:
                return {}, gtsam.NonlinearFactorGraph()  # its twin would tilt the frame
            map_T_anchor = priors.seed(self._samples.get(kf.index), invert(d.camera_T_tag))
            if map_T_anchor is not None:
                return {anchor: map_T_anchor}, anchor_gauge(
                    anchor, map_T_anchor, priors.hold_height
                )
        seeds = {anchor: np.eye(4)}
        return seeds, gauge_factors(seeds, None)

    def _integrate(self, kf: Keyframe) -> bool:
        """Add a keyframe, its new tags and its measurements; False when it must wait."""
        if not self._seeded and not self._seed(kf):
            return False
        known = [d for i, d in kf.tags.items() if i in self._tags]
        if not (len(known) >= 2 or (known and known[0].ambiguity <= self.config.max_ambiguity)):
            return False  # one ambiguous placed tag could put the camera on the wrong twin
        for i in kf.tags:  # new variables start from the estimate, not the stale first guess
            if i in self._tags:
                self._tags[i] = self._isam.calculateEstimatePose3(L(i)).matrix()
        map_T_camera = localize_camera(self.camera, kf, self._tags)
        if map_T_camera is None:
            return False
        prior_factors = []
        if self._priors is not None:
            sample = self._samples.get(kf.index)
            prior_factors = self._priors.factors(kf.index, sample, map_T_camera)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(X(kf.index), gtsam.Pose3(map_T_camera))
        self._cameras[kf.index] = map_T_camera
        self._samples.pop(kf.index, None)
        camera_T_map = invert(map_T_camera)
        new: list[Measurement] = []
        predicted = {i: camera_T_map @ self._tags[i] for i in kf.tags if i in self._tags}
        fits = dict(
            zip(
                predicted,
                reprojection_rms(
                    self.camera, list(predicted.values()), [kf.tags[i] for i in predicted]
                ),
                strict=True,
            )
        )
        for i, d in kf.tags.items():
            if i in predicted:
                if fits[i] <= LOCALIZE_INLIER_PX:
                    new.append(Measurement(kf.index, i, d, pick_twin(d, predicted[i])))
                else:  # a misread or moved tag: left out
                    self._reject(kf.index, i, d, fits[i])
            elif self.prior is not None and i in self.prior:  # surveyed: placed where it is
                map_T_tag = self.prior[i].map_T_tag
                self._tags[i] = map_T_tag
                graph.push_back(gauge_factors({i: map_T_tag}, self.prior))
                self._builder.add_tag(graph, values, i, d.size, map_T_tag)
                new.append(Measurement(kf.index, i, d, pick_twin(d, camera_T_map @ map_T_tag)))
            else:
                new.extend(self._place_tag(graph, values, kf, i, d))
        for factor in prior_factors:
            graph.add(factor)
        self._add_measurements(graph, values, new)
        for tag_id, count in list(self._rejected_since_vote.items()):
            if count >= REVOTE_VIEWS:
                self._revote(tag_id)
        return True

    def _place_tag(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        kf: Keyframe,
        tag_id: int,
        d: TagDetection,
    ) -> list[Measurement]:
        """Hold a new tag's view until its views agree on a pose; then add the tag and
        the measurements of its held views that fit (the others are misreads)."""
        held = [*self._held.get(tag_id, []), (kf.index, d)][-MAX_HELD_VIEWS:]
        for k, _ in held[:-1]:  # the held views' cameras as the estimate has them now
            self._cameras[k] = self._isam.calculateEstimatePose3(X(k)).matrix()
        views = [(self._cameras[k], det) for k, det in held]
        map_T_tag = choose_tag_pose(views, self.config.max_ambiguity, True, self._tags)
        if map_T_tag is None:
            self._held[tag_id] = held
            return []
        self._held.pop(tag_id, None)
        self._tags[tag_id] = map_T_tag
        self._builder.add_tag(graph, values, tag_id, d.size, map_T_tag)
        predicted_held = [invert(self._cameras[k]) @ map_T_tag for k, _ in held]
        fits_held = reprojection_rms(self.camera, predicted_held, [det for _, det in held])
        out = []
        for (k, det), T, fit in zip(held, predicted_held, fits_held, strict=True):
            if fit <= LOCALIZE_INLIER_PX:
                out.append(Measurement(k, tag_id, det, pick_twin(det, T)))
            else:  # outvoted: a misread
                self._reject(k, tag_id, det, fit)
        return out

    def _add_measurements(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        new: list[Measurement],
        check: bool = True,
    ) -> list[int]:
        """Update with ``graph`` and the measurements' factors (the last block of the
        graph), then (``check``) take out the new measurements the estimate shows to
        be outliers. Returns the iSAM2 indices of ``graph``'s own factors."""
        first = graph.size()
        factors = self._builder.measurement_factors(new)
        for factor in factors:
            graph.add(factor)
        result = self._update(graph, values)
        indices = list(result.getNewFactorsIndices())
        per = len(factors) // len(new) if new else 0
        for n, m in enumerate(new):
            self._slots[id(m)] = indices[first + n * per : first + (n + 1) * per]
            self._kept_per_keyframe[m.keyframe] += 1
            self._kept_per_tag[m.tag] += 1
        self._measurements.extend(new)
        if check:
            self._remove_outliers(new)
        return indices[:first]

    def _revote(self, tag_id: int) -> None:
        """A placed tag whose views keep being rejected may sit on its wrong IPPE twin:
        its first views, from one place, agreed on it, and every view since that
        disagrees is taken for an outlier. All its views vote again (the estimate's
        cameras); a pose other than the estimate that nearly all its kept views and
        most of the rejected ones fit replaces it: the rejected views that fit go in,
        and a prior at the new pose for a few updates carries the estimate there
        (iSAM2 keeps its linearization point otherwise). A moved tag's kept views do
        not fit its new place, a misread's views no pose: those stay out."""
        self._rejected_since_vote.pop(tag_id, None)
        contested = self._contested[tag_id] = self._contested[tag_id][-MAX_HELD_VIEWS:]
        if self.config.factors == "range":
            return
        kept = {m.keyframe: m.detection for m in self._measurements if m.tag == tag_id}
        rejected = {k: d for k, d in contested if k not in kept}
        views = {**kept, **rejected}
        cameras = {k: self._isam.calculateEstimatePose3(X(k)).matrix() for k in views}
        others = {i: T for i, T in self._tags.items() if i != tag_id}
        pose = choose_tag_pose(
            [(cameras[k], d) for k, d in views.items()], self.config.max_ambiguity, True, others
        )
        current = self._isam.calculateEstimatePose3(L(tag_id)).matrix()
        if pose is None or rotation_error(pose, current) < math.radians(10.0):
            return  # undecided, or the estimate: the rejected views are outliers to it
        fits = dict(
            zip(
                views,
                reprojection_rms(
                    self.camera, [invert(cameras[k]) @ pose for k in views], list(views.values())
                ),
                strict=True,
            )
        )
        limit = self.config.reject_px
        if (
            np.mean([fits[k] <= limit for k in kept]) < REVOTE_KEPT_FIT
            or np.mean([fits[k] <= limit for k in rejected]) < REVOTE_REJECTED_FIT
        ):
            return
        graph = gtsam.NonlinearFactorGraph()
        rotation, position = REVOTE_PRIOR_SIGMAS
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rotation] * 3 + [position] * 3))
        graph.add(gtsam.PriorFactorPose3(L(tag_id), gtsam.Pose3(pose), noise))
        if self.config.factors == "corners":
            size = next(iter(views.values())).size
            point_noise = gtsam.noiseModel.Isotropic.Sigma(3, position)
            for n, corner in enumerate(Tag(tag_id, size, pose).corners_map()):
                graph.add(gtsam.PriorFactorPoint3(P(4 * tag_id + n), corner, point_noise))
        new = [
            Measurement(k, tag_id, d, pick_twin(d, invert(cameras[k]) @ pose))
            for k, d in rejected.items()
            if fits[k] <= limit
        ]
        priors = self._add_measurements(graph, gtsam.Values(), new, check=False)
        for _ in range(REVOTE_SETTLE_UPDATES):
            self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), relinearize=True)
        self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), priors, relinearize=True)
        self._tags[tag_id] = self._isam.calculateEstimatePose3(L(tag_id)).matrix()
        self._contested[tag_id] = []
        self._revoted.append(
            {
                "tag": tag_id,
                "stamp": self._keyframes[max(views)].stamp,
                "turned_deg": round(math.degrees(rotation_error(pose, current)), 2),
                "views_taken_in": len(new),
            }
        )

    def _remove_outliers(self, new: list[Measurement]) -> None:
        """Take out the new measurements reprojecting worse than ``reject_px`` at the
        estimate, worst first, keeping each camera's last two and each tag's last one
        (as ``build_map``'s second pass)."""
        if not new or self.config.factors == "range":  # range: no orientation to reproject
            return
        cameras = {m.keyframe for m in new}
        tags = {m.tag for m in new}
        estimate = Poses(
            {k: self._isam.calculateEstimatePose3(X(k)).matrix() for k in cameras},
            {j: self._isam.calculateEstimatePose3(L(j)).matrix() for j in tags},
        )
        errors = measurement_rms(self.camera, new, estimate)
        removed: list[int] = []
        outliers = set()
        for n in np.argsort(-errors):
            m, error = new[n], float(errors[n])
            if error <= self.config.reject_px:
                break
            if self._kept_per_keyframe[m.keyframe] <= 2 or self._kept_per_tag[m.tag] <= 1:
                continue
            self._kept_per_keyframe[m.keyframe] -= 1
            self._kept_per_tag[m.tag] -= 1
            removed.extend(self._slots.pop(id(m)))
            outliers.add(id(m))
            self._reject(m.keyframe, m.tag, m.detection, error)
        if removed:
            self._measurements = [m for m in self._measurements if id(m) not in outliers]
            self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), removed)

    def _reject(
        self, keyframe: int, tag_id: int, detection: TagDetection, reprojection_px: float
    ) -> None:
        """A view left out of the graph; kept as contested when its tag could be on
        its wrong twin (one the Mapper placed: not the anchor, not a surveyed one)."""
        self._rejected.append(
            {
                "stamp": self._keyframes[keyframe].stamp,
                "tag": tag_id,
                "reprojection_px": finite(reprojection_px),
            }
        )
        surveyed = self.prior is not None and tag_id in self.prior
        if tag_id in self._tags and tag_id != self._anchor and not surveyed:
            self._contested.setdefault(tag_id, []).append((keyframe, detection))
            self._rejected_since_vote[tag_id] += 1

    def _update(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int] | None = None,
        relinearize: bool = False,
    ) -> gtsam.ISAM2Result:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            result = self._isam.update(graph, values, remove or [], force_relinearize=relinearize)
        except RuntimeError as exc:
            raise MappingError(f"iSAM2 update failed: {first_line(exc)}") from None
        self._update_s.append(time.perf_counter() - t0)
        self._update_cpu_s.append(time.process_time() - c0)
        return result

    # -- reading ------------------------------------------------------------------------------

    @property
    def update_times(self) -> list[float]:
        """Wall-clock seconds per iSAM2 update, in order."""
        return list(self._update_s)

    @property
    def update_cpu_times(self) -> list[float]:
        """CPU seconds of this process per iSAM2 update, in order (free of other load)."""
        return list(self._update_cpu_s)

    @property
    def placed_tags(self) -> list[int]:
        """The ids of the tags in the graph so far."""
        return sorted(self._tags)

    @property
    def anchor(self) -> int | None:
        """The tag that holds the frame (None with a prior map, which holds it)."""
        return self._anchor if self._seeded else None

    @property
    def keyframes_integrated(self) -> int:
        """Keyframes whose camera is in the graph."""
        return len(self._cameras)

    @property
    def revotes(self) -> int:
        """Tags turned to another pose by a second vote of their views so far."""
        return len(self._revoted)

    @property
    def rejections(self) -> int:
        """Detections left out of the map so far (misreads and outliers)."""
        return len(self._rejected)

    @property
    def vehicle_priors(self) -> str | None:
        """``on``, why the vehicle priors are off, or None when none are configured."""
        if self._priors is None:
            return None
        return "on" if self._priors.on else self._priors.note

    @property
    def gravity_aligned(self) -> bool:
        """Whether the map's z points up: aligned by the vehicle priors, or a
        gravity-aligned prior map."""
        if self._priors is not None and self._priors.on and self._priors.aligned:
            return True
        return self.prior is not None and self.prior.gravity_aligned

    def _estimate(self, settle: bool = True) -> Poses:
        if self._seeded and settle:
            for _ in range(ISAM2_SETTLE_UPDATES):
                self._isam.update(
                    gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True
                )
        estimate = self._isam.calculateEstimate()
        return poses_from_values(estimate, self._cameras, self._tags)

    def _assemble(self, optimum: Poses, covariances: dict[int, np.ndarray]) -> Assembly:
        return assemble(
            self.camera,
            self.config,
            self.prior,
            self._stats,
            self._keyframes,
            self._measurements,
            optimum,
            covariances,
        )

    def current_map(self, covariances: bool | None = None, settle: bool = True) -> TagMap:
        """The map as it stands (empty before the first keyframe that sees the anchor),
        with marginal covariances unless ``covariances`` (default: the config's) is
        False, and the prior map's docks. ``settle`` relinearizes first (converged,
        and slower in a long run)."""
        optimum = self._estimate(settle)
        out = {}
        if self.config.covariances if covariances is None else covariances:
            for j in optimum.tags:
                try:
                    cov = np.asarray(self._isam.marginalCovariance(L(j)))
                except RuntimeError:
                    continue
                out[j] = 0.5 * (cov + cov.T)
        tag_map = self._assemble(optimum, out).tag_map
        if self.gravity_aligned and not tag_map.gravity_aligned:
            tag_map = replace(tag_map, extra={**tag_map.extra, "gravity_aligned": True})
        if self.prior is not None and self.prior.docks:  # in the prior's frame, which is kept
            tag_map = replace(tag_map, docks=self.prior.docks)
        return tag_map

    def report(self) -> dict[str, Any]:
        """The same report as ``build_map``'s, plus iSAM2 update timings."""
        optimum = self._estimate()
        assembly = self._assemble(optimum, {})
        times = np.array(self._update_s) if self._update_s else np.zeros(1)
        priors = None if self._priors is None else self._priors.report(optimum.cameras)
        return {
            **assembly.report(),
            "anchor": self._anchor,
            "waiting_keyframes": len(self._waiting),
            "dropped_waiting_keyframes": self._dropped_waiting,
            "held_tags": sorted(self._held),
            "rejected": list(self._rejected),
            "revoted": list(self._revoted),
            "vehicle_priors": priors,
            "timings": {
                "updates": len(self._update_s),
                "update_p50_s": float(np.percentile(times, 50)),
                "update_p95_s": float(np.percentile(times, 95)),
                "update_total_s": float(np.sum(times)),
            },
        }
