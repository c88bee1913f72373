"""Round trips and identities of tagdock.geometry (property tests)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from tagdock.errors import GeometryError
from tagdock.geometry import (
    align_rigid,
    invert,
    make_transform,
    matrix_to_quaternion_xyzw,
    pose_to_transform,
    quaternion_xyzw_to_matrix,
    rotation_error,
    rotation_mean,
    rotation_vector,
    rvec_tvec_to_transform,
    se3_exp,
    transform_points,
    transform_to_pose,
    transform_to_rvec_tvec,
)

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
quat = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 1e-2)


@st.composite
def transforms(draw):
    q = np.array(draw(quat))
    return make_transform(Rotation.from_quat(q / np.linalg.norm(q)).as_matrix(), draw(vec3))


@given(transforms())
def test_inverse_composes_to_identity(T):
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert(invert(T)), T, atol=1e-9)


@given(transforms())
def test_pose_round_trip(T):
    p, q = transform_to_pose(T)
    assert q[3] >= 0
    np.testing.assert_allclose(pose_to_transform(p, q), T, atol=1e-9)


@given(transforms())
def test_rvec_tvec_round_trip(T):
    rvec, tvec = transform_to_rvec_tvec(T)
    np.testing.assert_allclose(rvec_tvec_to_transform(rvec, tvec), T, atol=1e-9)


@given(vec3, vec3)
def test_rotation_vectors_are_exponentials_and_se3_exp_is_the_same_map(rvec, tvec):
    T = rvec_tvec_to_transform(rvec, tvec)
    np.testing.assert_allclose(T[:3, :3], Rotation.from_rotvec(rvec).as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(T[:3, 3], tvec)
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(se3_exp(np.concatenate([rvec, tvec])), T)
    back, _ = transform_to_rvec_tvec(T)
    np.testing.assert_allclose(rvec_tvec_to_transform(back, tvec), T, atol=1e-9)


def test_quaternion_order_is_xyzw():
    # 90 degrees about z: x = [0, 0, sin45, cos45] in [x, y, z, w]
    R = quaternion_xyzw_to_matrix([0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion_xyzw(R), [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_degenerate_quaternion_raises():
    with pytest.raises(GeometryError):
        quaternion_xyzw_to_matrix([0, 0, 0, 0])
    with pytest.raises(GeometryError):
        quaternion_xyzw_to_matrix([0, 0, float("nan"), 1])


@settings(max_examples=50)
@given(transforms(), st.integers(0, 2**31 - 1))
def test_align_rigid_recovers_transform(T, seed):
    points = np.random.default_rng(seed).normal(size=(10, 3))
    moved = transform_points(T, points)
    np.testing.assert_allclose(align_rigid(points, moved), T, atol=1e-7)


def test_align_rigid_rejects_degenerate_sets():
    with pytest.raises(GeometryError):
        align_rigid(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1, 0, 0])
    with pytest.raises(GeometryError):
        align_rigid(line, line)


def test_rotation_error_of_known_angle():
    R = Rotation.from_rotvec([0, 0.3, 0]).as_matrix()
    assert rotation_error(np.eye(3), R) == pytest.approx(0.3)


unit3 = vec3.filter(lambda v: np.linalg.norm(v) > 1e-2).map(lambda v: v / np.linalg.norm(v))


@given(unit3, unit3)
def test_rotation_between_takes_a_to_b_by_the_smallest_angle(a, b):
    from tagdock.geometry import rotation_between

    R = rotation_between(a, b)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ a, b, atol=1e-9)
    assert rotation_error(np.eye(3), R) == pytest.approx(np.arccos(np.clip(a @ b, -1, 1)), abs=1e-6)


@pytest.mark.parametrize("a", [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.6, 0.0, -0.8]])
def test_rotation_between_identical_and_opposite_vectors(a):
    from tagdock.geometry import rotation_between

    a = np.array(a)
    np.testing.assert_allclose(rotation_between(a, a), np.eye(3))
    half_turn = rotation_between(a, -a)
    np.testing.assert_allclose(half_turn @ a, -a, atol=1e-12)
    assert rotation_error(np.eye(3), half_turn) == pytest.approx(np.pi)


@given(st.tuples(finite, finite, finite).filter(lambda v: np.linalg.norm(v) > 1e-6))
def test_rotation_vectors_match_scipys_up_to_a_half_turn(axis):
    """numpy's log map (the runtime imports no scipy) against scipy's, at random
    angles and within 1e-12 rad of a half turn, where the skew part vanishes."""
    axis = np.array(axis) / np.linalg.norm(axis)
    for angle in (1e-9, 0.3, 2.0, np.pi - 1e-3, np.pi - 1e-7, np.pi - 1e-12):
        R = Rotation.from_rotvec(axis * angle)
        np.testing.assert_allclose(
            rotation_vector(R.as_matrix()), R.as_rotvec(), atol=1e-11, err_msg=str(angle)
        )
    assert np.allclose(rotation_vector(np.eye(3)), 0.0)


def test_rotation_mean_is_scipys_chordal_mean():
    rng = np.random.default_rng(3)
    spread = Rotation.from_rotvec(rng.normal(0.0, 0.05, (12, 3))) * Rotation.from_rotvec(
        [1, 2, 0.5]
    )
    ours = Rotation.from_matrix(rotation_mean(spread.as_matrix()))
    assert (ours.inv() * spread.mean()).magnitude() < 1e-9
