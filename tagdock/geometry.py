"""SE(3) helpers: 4x4 homogeneous transforms, quaternion order, rigid alignment.

Conventions, stated once:

- A transform ``a_T_b`` is a 4x4 float64 matrix that maps coordinates in frame
  ``b`` to frame ``a``: ``p_a = a_T_b @ [p_b, 1]``.
- Quaternions are ``[x, y, z, w]`` (TUM's and scipy's order) everywhere in
  tagdock; the name of every quaternion variable ends in ``_xyzw``.
- OpenCV's ``rvec, tvec`` from ``solvePnP`` are ``camera_T_object``.
- GTSAM's Pose3 tangent order is (rx, ry, rz, tx, ty, tz).

A rotation vector becomes a matrix by ``cv2.Rodrigues``, in one place
(:func:`rvec_tvec_to_transform`, also behind :func:`se3_exp`): for one pose it is
about ten times faster than scipy's ``Rotation``, and the detector and the
localizer convert several per frame. The way back, :func:`rotation_vector`, is
numpy's. Nothing here imports scipy: its ``spatial.transform`` alone costs a
process about 40 MB, and the agent and its mapping process import this module.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from tagdock.errors import GeometryError

QUATERNION_NORM_TOLERANCE = 1e-3


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """A 4x4 transform from a 3x3 rotation matrix and a 3-vector."""
    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float).reshape(3)
    if rotation.shape != (3, 3):
        raise GeometryError(f"rotation must be 3x3, got {rotation.shape}")
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def invert(a_T_b: np.ndarray) -> np.ndarray:
    """``b_T_a`` from ``a_T_b`` (rigid inverse, no general matrix inverse)."""
    R = a_T_b[:3, :3]
    t = a_T_b[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(a_T_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Points (N, 3) in frame b expressed in frame a."""
    points_b = np.asarray(points_b, dtype=float).reshape(-1, 3)
    return points_b @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def quaternion_xyzw_to_matrix(quaternion_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion ``[x, y, z, w]``; rejects a zero norm."""
    q = np.asarray(quaternion_xyzw, dtype=float).reshape(-1)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise GeometryError(f"quaternion_xyzw must be 4 finite numbers, got {q.tolist()}")
    norm = float(np.linalg.norm(q))
    if norm < 1e-9:
        raise GeometryError("quaternion_xyzw has zero norm")
    x, y, z, w = (q / norm).tolist()
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Quaternion ``[x, y, z, w]`` with ``w >= 0`` of a rotation matrix.

    Shepperd's method on plain floats (scipy's ``Rotation`` costs ~0.7 ms a call,
    too much for per-frame payloads)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = np.asarray(rotation, float)[:3, :3].tolist()
    trace = m00 + m11 + m22
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    out = np.array(q) / math.sqrt(sum(v * v for v in q))
    return -out if out[3] < 0 else out


def pose_to_transform(position: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """``a_T_b`` from b's position in a and its orientation ``[x, y, z, w]``."""
    return make_transform(quaternion_xyzw_to_matrix(quaternion_xyzw), position)


def transform_to_pose(a_T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion_xyzw) of ``a_T_b``."""
    return a_T_b[:3, 3].copy(), matrix_to_quaternion_xyzw(a_T_b[:3, :3])


def rvec_tvec_to_transform(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """OpenCV's ``(rvec, tvec)`` as ``camera_T_object``: the rotation by the
    rotation vector ``rvec`` (axis times angle, radians), then ``tvec``."""
    out = np.zeros((4, 4))
    out[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    out[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    out[3, 3] = 1.0
    return out


def transform_to_rvec_tvec(camera_T_object: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's ``(rvec, tvec)``, each shape (3, 1), of ``camera_T_object``
    (:func:`rotation_vector`: exact near a half turn, where ``cv2.Rodrigues`` is off
    by 1e-7)."""
    rvec = rotation_vector(camera_T_object[:3, :3]).reshape(3, 1)
    return rvec, camera_T_object[:3, 3].reshape(3, 1).copy()


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """The rotation vector (axis times angle in [0, pi], shape (3,)) of a rotation
    matrix: from its skew part, or near a half turn (where that part vanishes) from
    its symmetric part, the sign taken from the skew part."""
    R = np.asarray(rotation, dtype=float)[:3, :3]
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    angle = rotation_angle(R)
    if angle < 1e-8:
        return v  # sin(angle) = angle to first order
    if math.pi - angle > 1e-3:
        return v * (angle / math.sin(angle))
    cos = math.cos(angle)
    B = (0.5 * (R + R.T) - cos * np.eye(3)) / (1.0 - cos)  # the axis's a a^T
    i = int(np.argmax(np.diag(B)))
    axis = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
    axis /= np.linalg.norm(axis)
    if axis @ v < 0:
        axis = -axis
    return axis * angle


def rotation_mean(rotations: np.ndarray) -> np.ndarray:
    """The chordal mean (3x3) of rotations (N, 3, 3): their average projected back
    onto the rotations (the nearest in the Frobenius norm)."""
    U, _, Vt = np.linalg.svd(np.mean(np.asarray(rotations, dtype=float), axis=0))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return U @ D @ Vt


def rotation_angle(rotation: np.ndarray) -> float:
    """Angle in radians of a rotation matrix, in [0, pi]."""
    R = np.asarray(rotation, dtype=float)[:3, :3]
    cos = (np.trace(R) - 1.0) / 2.0
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.arctan2(sin, cos))  # accurate near 0 and pi, unlike arccos alone


def rotation_error(a_R: np.ndarray, b_R: np.ndarray) -> float:
    """Angle in radians between two rotations (or the rotation parts of transforms)."""
    return rotation_angle(np.asarray(a_R)[:3, :3].T @ np.asarray(b_R)[:3, :3])


def align_rigid(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rigid ``target_T_source`` (no scale) minimizing ``|T @ source - target|``.

    Kabsch/Umeyama on (N, 3) point sets, N >= 3 not collinear.
    """
    source = np.asarray(source, dtype=float).reshape(-1, 3)
    target = np.asarray(target, dtype=float).reshape(-1, 3)
    if source.shape != target.shape:
        raise GeometryError(f"point sets differ in shape: {source.shape} vs {target.shape}")
    if len(source) < 3:
        raise GeometryError(f"rigid alignment needs at least 3 points, got {len(source)}")
    mu_s = source.mean(axis=0)
    mu_t = target.mean(axis=0)
    H = (source - mu_s).T @ (target - mu_t)
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-12 * max(S[0], 1e-300):
        raise GeometryError("rigid alignment of collinear points is not unique")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_transform(R, mu_t - R @ mu_s)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Transform of a tangent vector (rx, ry, rz, tx, ty, tz), GTSAM's Pose3 retract
    to first order: rotation by ``exp(r)`` and translation ``t`` (the localizer's
    Levenberg-Marquardt steps ``map_T_camera @ se3_exp(step)``)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    return rvec_tvec_to_transform(xi[:3], xi[3:])


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix of a 3-vector (3, 3), or of each of (..., 3) vectors
    (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    if v.shape[-1:] != (3,):
        v = v.reshape(3)  # a column (3, 1)
    out = np.zeros((*v.shape, 3))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -z, y, -x
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = z, -y, x
    return out


def adjoint(a_T_b: np.ndarray) -> np.ndarray:
    """6x6 adjoint in (rotation, translation) tangent order: ``xi_a = Ad @ xi_b``."""
    R, p = a_T_b[:3, :3], a_T_b[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, :3] = skew(p) @ R
    out[3:, 3:] = R
    return out


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3x3) taking unit vector ``a`` to unit vector ``b``:
    about ``a x b``, or half a turn about an axis normal to ``a`` when they are
    opposite."""
    a = np.asarray(a, dtype=float).reshape(3)
    b = np.asarray(b, dtype=float).reshape(3)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.clip(a @ b, -1.0, 1.0))
    angle = math.atan2(s, c)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        s, angle = float(np.linalg.norm(axis)), math.pi
    return rvec_tvec_to_transform(axis / s * angle, np.zeros(3))[:3, :3]


_UP = np.array([0.0, 0.0, 1.0])


def look_at(
    position: np.ndarray, target: np.ndarray, roll: float = 0.0, pitch: float = 0.0
) -> np.ndarray:
    """``map_T_camera`` of an OpenCV camera at ``position`` whose optical axis points
    at ``target`` in a z-up map, image x horizontal, then rolled about its z and pitched about its x
    (radians)."""
    position = np.asarray(position, dtype=float)
    z = np.asarray(target, dtype=float) - position
    norm = np.linalg.norm(z)
    if norm < 1e-9:
        raise GeometryError("look_at: the target coincides with the camera position")
    z /= norm
    x = np.cross(z, _UP)
    if np.linalg.norm(x) < 1e-6:  # looking straight up or down: pick x along map x
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    map_R_camera = np.column_stack([x, y, z])
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    roll_R = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    pitch_R = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    return make_transform(map_R_camera @ roll_R @ pitch_R, position)
