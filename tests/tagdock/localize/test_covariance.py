"""The fix's covariance covers its error: NEES near 6 over noisy trials, through
lens distortion too, and equal to GTSAM's marginal for the same corners."""

from __future__ import annotations

import numpy as np
import pytest

from tagdock.camera import CameraModel
from tagdock.localize import Localizer, LocalizerConfig
from tests.tagdock.localize.scenes import (
    DISTORTED,
    FISHEYE,
    PINHOLE,
    POSES,
    corner_map,
    detections,
    tangent_error,
)


def test_covariance_is_consistent_nees_near_six():
    """Normalized estimation error squared over many noisy trials averages to 6."""
    rng = np.random.default_rng(3)
    tag_map = corner_map()
    plain = Localizer(PINHOLE, LocalizerConfig(sigma_px=0.2, inflate_covariance=False))
    inflated = Localizer(PINHOLE, LocalizerConfig(sigma_px=0.2))
    nees_plain, nees_inflated = [], []
    for trial in range(200):
        map_T_camera = POSES[trial % len(POSES)]
        tags = detections(PINHOLE, tag_map, map_T_camera, 0.2, rng)
        result = plain.localize(tags, tag_map)
        xi = tangent_error(map_T_camera, result.map_T_camera)
        nees_plain.append(float(xi @ np.linalg.solve(result.covariance, xi)))
        if trial < 60:
            result = inflated.localize(tags, tag_map)
            nees_inflated.append(float(xi @ np.linalg.solve(result.covariance, xi)))
    # chi2(6): mean 6, std of a 200-trial mean 0.17.
    assert 5.3 < np.mean(nees_plain) < 6.7
    # Inflating by the residual (max(1, chi2/dof)) only makes it a little smaller.
    assert 4.0 < np.mean(nees_inflated) <= np.mean(nees_plain[:60])
    # Too small a sigma shows up as inconsistency unless inflated by the residual.
    rng = np.random.default_rng(4)
    tags = detections(PINHOLE, tag_map, POSES[0], 0.6, rng)
    small = Localizer(PINHOLE, LocalizerConfig(sigma_px=0.2)).localize(tags, tag_map)
    fixed = Localizer(PINHOLE, LocalizerConfig(sigma_px=0.2, inflate_covariance=False)).localize(
        tags, tag_map
    )
    assert np.trace(small.covariance) > 4.0 * np.trace(fixed.covariance)


@pytest.mark.parametrize("camera", [DISTORTED, FISHEYE], ids=["radtan", "fisheye"])
def test_covariance_is_consistent_through_lens_distortion(camera):
    """The Jacobian through OpenCV's distortion models: NEES still averages 6."""
    rng = np.random.default_rng(31)
    tag_map = corner_map()
    localizer = Localizer(camera, LocalizerConfig(sigma_px=0.2, inflate_covariance=False))
    nees = []
    for trial in range(80):
        map_T_camera = POSES[trial % len(POSES)]
        result = localizer.localize(detections(camera, tag_map, map_T_camera, 0.2, rng), tag_map)
        xi = tangent_error(map_T_camera, result.map_T_camera)
        nees.append(float(xi @ np.linalg.solve(result.covariance, xi)))
    assert 4.7 < np.mean(nees) < 7.3  # std of an 80-trial chi2(6) mean: 0.39


RADTAN4 = CameraModel(640, 480, 480.0, 482.0, 322.0, 236.0, distortion=(-0.2, 0.05, 0.001, -0.0005))


@pytest.mark.parametrize("camera", [PINHOLE, RADTAN4], ids=["pinhole", "radtan"])
def test_covariance_matches_gtsam_marginals(camera):
    """The same corners as GTSAM projection factors on a Pose3 with known landmarks:
    the same optimum, and GTSAM's marginal equals our covariance (so the order and
    the frame of the tangent are GTSAM's)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    pixel_noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.2)
    known_point = gtsam.noiseModel.Isotropic.Sigma(3, 1e-7)
    rng = np.random.default_rng(21)
    tag_map = corner_map()
    tags = detections(camera, tag_map, POSES[1], 0.2, rng)
    config = LocalizerConfig(sigma_px=0.2, inflate_covariance=False)
    result = Localizer(camera, config).localize(tags, tag_map)

    if camera.is_distorted:
        k1, k2, p1, p2 = camera.distortion
        K = gtsam.Cal3DS2(camera.fx, camera.fy, 0.0, camera.cx, camera.cy, k1, k2, p1, p2)
        factor = gtsam.GenericProjectionFactorCal3DS2
    else:
        K = gtsam.Cal3_S2(camera.fx, camera.fy, 0.0, camera.cx, camera.cy)
        factor = gtsam.GenericProjectionFactorCal3_S2
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    j = 0
    for tag in tags:
        for corner_map_xyz, pixel in zip(tag_map[tag.id].corners_map(), tag.corners, strict=True):
            graph.add(factor(pixel, pixel_noise, X(0), L(j), K))
            graph.add(gtsam.PriorFactorPoint3(L(j), corner_map_xyz, known_point))
            initial.insert(L(j), corner_map_xyz)
            j += 1
    initial.insert(X(0), gtsam.Pose3(POSES[1]))
    optimized = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    map_T_camera = optimized.atPose3(X(0)).matrix()
    assert np.allclose(map_T_camera, result.map_T_camera, atol=1e-7)
    covariance = gtsam.Marginals(graph, optimized).marginalCovariance(X(0))
    scale = np.sqrt(np.outer(np.diag(covariance), np.diag(covariance)))
    assert np.allclose(result.covariance / scale, covariance / scale, atol=2e-3)


def test_position_covariance_in_the_map_frame():
    rng = np.random.default_rng(5)
    tag_map = corner_map()
    result = Localizer(PINHOLE).localize(detections(PINHOLE, tag_map, POSES[0], 0.15, rng), tag_map)
    R = result.map_T_camera[:3, :3]
    assert np.allclose(result.position_covariance_map, R @ result.covariance[3:, 3:] @ R.T)
    assert np.all(np.linalg.eigvalsh(result.covariance) > 0)


def test_a_live_maps_shared_tag_error_is_in_its_fixes_covariance():
    """A young live map's tags carry one shared error (the anchor's, through every
    tag it placed): the whole constellation off by one random rigid motion, each tag's
    covariance its marginal of that motion. Taken as independent, the tags' errors
    average out and the fix claims a fraction of its error; a live map's fix takes
    them as one, and its covariance covers the error."""
    from dataclasses import replace

    from tagdock.geometry import adjoint, invert, se3_exp

    truth = corner_map()
    sigma = np.diag([np.radians(0.5)] * 3 + [0.005] * 3) ** 2  # the shared motion's
    young = {
        j: replace(
            t, covariance=adjoint(invert(t.map_T_tag)) @ sigma @ adjoint(invert(t.map_T_tag)).T
        )
        for j, t in truth.tags.items()
    }
    rng = np.random.default_rng(8)
    localizer = Localizer(PINHOLE, LocalizerConfig(sigma_px=0.2))
    inside = {"live": [], "independent": []}
    for trial in range(60):
        motion = se3_exp(rng.multivariate_normal(np.zeros(6), sigma))
        off = {j: replace(t, map_T_tag=motion @ t.map_T_tag) for j, t in young.items()}
        map_T_camera = POSES[trial % len(POSES)]
        tags = detections(PINHOLE, truth, map_T_camera, 0.2, rng)
        for name, extra in (("live", {"live_map": {"start": "none"}}), ("independent", {})):
            tag_map = replace(truth.with_tags(off), extra=extra)
            result = localizer.localize(tags, tag_map)
            assert result.ok, result.reason
            R = result.map_T_camera[:3, :3]
            error = result.map_T_camera[:3, 3] - map_T_camera[:3, 3]
            cov = R @ result.covariance[3:, 3:] @ R.T
            inside[name].append(float(error @ np.linalg.solve(cov, error)) < 14.16)  # 3 sigma
    # measured: 100 % and 53 %
    assert np.mean(inside["live"]) >= 0.95
    assert np.mean(inside["independent"]) < 0.8
