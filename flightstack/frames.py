"""The one place for frame and quaternion conventions.

Inside flightstack the world frame is ENU (x east, y north, z up), the body frame is FLU (x forward, y left, z up)
and attitudes are Hamilton unit quaternions ``q_wxyz = [w, x, y, z]`` rotating body vectors into the world frame.
PX4 and MAVLink use a NED world frame and an FRD body frame; conversions happen here and only at the MAVLink
boundary.

Every function accepts a single vector/quaternion (shape ``(3,)`` / ``(4,)``) or a batch with the components on
the last axis (shape ``(..., 3)`` / ``(..., 4)``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

#: Quaternion of the ENU -> NED axis permutation (NED <- ENU), w, x, y, z.
Q_NED_FROM_ENU: Array = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])
#: Quaternion of the FLU <-> FRD sign flip read as a rotation (FLU <- FRD, which equals FRD <- FLU), w, x, y, z.
Q_FLU_FROM_FRD: Array = np.array([0.0, 1.0, 0.0, 0.0])
#: Their conjugates (the inverse rotations) as plain floats, signed zeros included, for one quaternion at a time.
_Q_ENU_FROM_NED: tuple[float, ...] = tuple((Q_NED_FROM_ENU * [1.0, -1.0, -1.0, -1.0]).tolist())
_Q_FRD_FROM_FLU: tuple[float, ...] = tuple((Q_FLU_FROM_FRD * [1.0, -1.0, -1.0, -1.0]).tolist())


def hamilton_parts(a: Any, b: Any) -> tuple[Any, Any, Any, Any]:
    """The components ``w, x, y, z`` of the Hamilton product ``a ⊗ b`` of two quaternions given as 4 components
    each (floats, NumPy arrays or CasADi symbols: the one formula for every backend)."""
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def rotmat_rows(q_wxyz: Any) -> tuple[tuple[Any, Any, Any], ...]:
    """The rows of the rotation matrix (body -> world) of a unit quaternion given as 4 components (floats, NumPy
    arrays or CasADi symbols)."""
    w, x, y, z = q_wxyz[0], q_wxyz[1], q_wxyz[2], q_wxyz[3]
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def quat_multiply(q1_wxyz: ArrayLike, q2_wxyz: ArrayLike) -> Array:
    """Hamilton product ``q1 ⊗ q2``.

    Parameters
    ----------
    q1_wxyz, q2_wxyz : array_like, shape (..., 4)
        Quaternions ``[w, x, y, z]``.

    Returns
    -------
    ndarray, shape (..., 4)
    """
    a = np.asarray(q1_wxyz, dtype=float)
    b = np.asarray(q2_wxyz, dtype=float)
    if a.ndim == 1 and b.ndim == 1:  # the common case in the loops: plain floats avoid NumPy's overhead
        return np.array(hamilton_parts(a.tolist(), b.tolist()))
    return np.stack(hamilton_parts(np.moveaxis(a, -1, 0), np.moveaxis(b, -1, 0)), axis=-1)


def quat_conjugate(q_wxyz: ArrayLike) -> Array:
    """Conjugate (the inverse of a unit quaternion), shape (..., 4)."""
    q = np.array(q_wxyz, dtype=float)
    q[..., 1:] *= -1.0
    return q


def _unit_w_positive(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """:func:`quat_normalize` of one quaternion in plain floats."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    n = -n if w < 0.0 else n
    return w / n, x / n, y / n, z / n


def _ned_frd_of_enu_flu(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """:func:`quat_enu_flu_to_ned_frd` of one quaternion in plain floats: the two products written out,
    ``(w, x, y, z) -> sqrt(1/2) (-(w + z), -(x + y), y - x, z - w)``, normalized."""
    return _unit_w_positive(-(w + z), -(x + y), y - x, z - w)


def quat_normalize(q_wxyz: ArrayLike) -> Array:
    """Unit quaternion with non-negative ``w`` (one representative of ``±q``), shape (..., 4)."""
    q = np.asarray(q_wxyz, dtype=float)
    if q.ndim == 1:  # the common case in the loops: plain floats avoid NumPy's overhead
        return np.array(_unit_w_positive(*q.tolist()))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_rotmat(q_wxyz: ArrayLike) -> Array:
    """Rotation matrix of a unit quaternion (body -> world), shape (..., 3, 3)."""
    q = np.asarray(q_wxyz, dtype=float)
    if q.ndim == 1:
        return np.array(rotmat_rows(q.tolist()))
    rows = rotmat_rows(np.moveaxis(q, -1, 0))
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def rotmat_to_quat(rot: ArrayLike) -> Array:
    """Unit quaternion (``w >= 0``) of a rotation matrix, shape (3, 3) -> (4,). Shepperd's method."""
    m = np.asarray(rot, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    return quat_normalize(q)


def quat_rotate_inverse(q_wxyz: ArrayLike, vec: ArrayLike) -> tuple[float, float, float]:
    """A world vector in the body frame of a unit quaternion (body -> world): ``R(q)^T vec``.

    Parameters
    ----------
    q_wxyz : array_like, shape (4,)
    vec : array_like, shape (3,)

    Returns
    -------
    tuple of 3 float
    """
    w, x, y, z = (float(c) for c in q_wxyz)
    a, b, c = (float(c) for c in vec)
    return ((1 - 2 * (y * y + z * z)) * a + 2 * (x * y + w * z) * b + 2 * (x * z - w * y) * c,
            2 * (x * y - w * z) * a + (1 - 2 * (x * x + z * z)) * b + 2 * (y * z + w * x) * c,
            2 * (x * z + w * y) * a + 2 * (y * z - w * x) * b + (1 - 2 * (x * x + y * y)) * c)


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Array:
    """Quaternion of intrinsic z-y'-x'' (yaw, pitch, roll) Euler angles, shape (4,)."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def euler_of_quat(q_wxyz: tuple[float, ...] | list[float]) -> tuple[float, float, float]:
    """:func:`quat_to_euler` of one quaternion given as 4 floats: roll, pitch, yaw (rad) as floats."""
    w, x, y, z = q_wxyz
    return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            math.asin(min(1.0, max(-1.0, 2 * (w * y - z * x)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def quat_to_euler(q_wxyz: ArrayLike) -> Array:
    """Roll, pitch, yaw (rad) of a unit quaternion, intrinsic z-y'-x'', shape (..., 4) -> (..., 3)."""
    q = np.asarray(q_wxyz, dtype=float)
    if q.ndim == 1:
        return np.array(euler_of_quat(q.tolist()))
    w, x, y, z = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_from_axis_angle(axis: ArrayLike, angle_rad: float) -> Array:
    """Quaternion of a rotation by ``angle_rad`` about ``axis`` (normalized here), shape (4,)."""
    x, y, z = np.asarray(axis, dtype=float).reshape(3).tolist()
    k = math.sin(angle_rad / 2) / math.sqrt(x * x + y * y + z * z)
    return np.array([math.cos(angle_rad / 2), k * x, k * y, k * z])


def quat_from_rotvec(rotvec_rad: ArrayLike) -> Array:
    """Unit quaternion of a rotation vector (axis times angle, rad), shape (4,); first order below 1e-12 rad."""
    v = np.asarray(rotvec_rad, dtype=float).reshape(3)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]])
    return quat_from_axis_angle(v, angle)


def quat_to_rotvec(q_wxyz: ArrayLike) -> Array:
    """Rotation vector (rad, the shorter way round) of a unit quaternion, shape (3,)."""
    q = np.asarray(q_wxyz, dtype=float).reshape(4)
    if q[0] < 0.0:
        q = -q
    n = float(np.linalg.norm(q[1:]))
    if n < 1e-12:
        return 2.0 * q[1:]
    return (2.0 * math.atan2(n, q[0]) / n) * q[1:]


def enu_to_ned(vec_enu: ArrayLike) -> Array:
    """World vector ENU -> NED: ``(x, y, z)_ned = (y, x, -z)_enu``; shape (..., 3)."""
    v = np.asarray(vec_enu, dtype=float)
    if v.ndim == 1:
        return np.array([v[1], v[0], -v[2]])
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


#: NED -> ENU is the same permutation.
ned_to_enu = enu_to_ned


#: Component signs of FLU -> FRD (and back): a body vector in FRD is ``FLU_TO_FRD_SIGNS * vec_flu``. For code that
#: cannot call :func:`flu_to_frd` (symbolic CasADi expressions).
FLU_TO_FRD_SIGNS: Array = np.array([1.0, -1.0, -1.0])


def flu_to_frd(vec_flu: ArrayLike) -> Array:
    """Body vector FLU -> FRD: ``(x, -y, -z)``; also body rates ``(p, -q, -r)``. Shape (..., 3)."""
    v = np.asarray(vec_flu, dtype=float)
    if v.ndim == 1:
        return v * FLU_TO_FRD_SIGNS
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def quat_enu_flu_to_ned_frd(q_enu_flu_wxyz: ArrayLike) -> Array:
    """Attitude FLU->ENU into attitude FRD->NED: ``q_ned_frd = q_ned_enu ⊗ q_enu_flu ⊗ q_flu_frd``; shape (..., 4)."""
    q = np.asarray(q_enu_flu_wxyz, dtype=float)
    if q.ndim == 1:
        return np.array(_ned_frd_of_enu_flu(*q.tolist()))
    return quat_normalize(quat_multiply(Q_NED_FROM_ENU, quat_multiply(q, Q_FLU_FROM_FRD)))


def state_enu_flu_to_ned_frd(state: ArrayLike) -> tuple[tuple[float, ...], ...]:
    """A rigid-body state ``[p, v, q, omega]`` (ENU/FLU, shape (13,)) in NED/FRD, as plain floats.

    The same conversions as :func:`enu_to_ned`, :func:`quat_enu_flu_to_ned_frd` and :func:`flu_to_frd`, written
    out for the loops that convert one state at a time.

    Returns
    -------
    pos_ned, vel_ned : tuple of 3 float
    q_ned_frd : tuple of 4 float
        Unit quaternion FRD -> NED, ``w >= 0``.
    rates_frd : tuple of 3 float
    """
    px, py, pz, vx, vy, vz, w, x, y, z, p, q, r = (float(c) for c in state)
    return (py, px, -pz), (vy, vx, -vz), _ned_frd_of_enu_flu(w, x, y, z), (p, -q, -r)


def quat_ned_frd_to_enu_flu(q_ned_frd_wxyz: ArrayLike) -> Array:
    """Inverse of :func:`quat_enu_flu_to_ned_frd`: ``q_enu_flu = q_ned_enu* ⊗ q_ned_frd ⊗ q_flu_frd*``; shape
    (..., 4)."""
    q = np.asarray(q_ned_frd_wxyz, dtype=float)
    if q.ndim == 1:  # the common case in the loops: the same products in plain floats
        inner = hamilton_parts(q.tolist(), _Q_FRD_FROM_FLU)
        return np.array(_unit_w_positive(*hamilton_parts(_Q_ENU_FROM_NED, inner)))
    return quat_normalize(quat_multiply(quat_conjugate(Q_NED_FROM_ENU),
                                        quat_multiply(q, quat_conjugate(Q_FLU_FROM_FRD))))


def yaw_enu_to_ned(yaw_enu_rad: ArrayLike) -> Array:
    """Heading ENU (counter-clockwise from east) -> NED (clockwise from north), wrapped to (-pi, pi]."""
    yaw = np.pi / 2 - np.asarray(yaw_enu_rad, dtype=float)
    return np.arctan2(np.sin(yaw), np.cos(yaw))


def mocap_y_up_to_enu(pos_m: ArrayLike, q_wxyz: ArrayLike) -> tuple[Array, Array]:
    """Pose in a Y-up motion-capture world (x, y up, z) into the Z-up world: ``(x, y, z)_enu = (x, -z, y)_mocap``.

    The permutation is the rotation ``P`` by +90 degrees about x (``P = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]``). A
    rigid body's own axes are taken to be the mocap world's axes when the vehicle sits level facing mocap +x (how
    rigid bodies are usually defined), i.e. its y axis is up and its z axis points right, so the same permutation maps
    them to FLU: ``R_enu_flu = P R_mocap P^T``, ``q_enu_flu = q_P ⊗ q_mocap ⊗ q_P*``.

    Parameters
    ----------
    pos_m : array_like, shape (..., 3)
        Position in the Y-up world, m.
    q_wxyz : array_like, shape (..., 4)
        Unit quaternion, body (mocap axes) to the Y-up world.

    Returns
    -------
    pos_enu_m : ndarray, shape (..., 3)
    q_enu_flu_wxyz : ndarray, shape (..., 4)
    """
    p = np.asarray(pos_m, dtype=float)
    q_p = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])
    pos_enu = np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)
    return pos_enu, quat_normalize(quat_multiply(q_p, quat_multiply(q_wxyz, quat_conjugate(q_p))))
