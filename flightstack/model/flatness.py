"""Differential flatness of the quadrotor: attitude and collective thrust from a desired acceleration."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack.model.quadrotor import GRAVITY_M_S2

Array = NDArray[np.float64]


def attitude_and_thrust(acc_enu_m_s2: ArrayLike, yaw_rad: float, mass_kg: float,
                        min_thrust_fraction: float = 0.05) -> tuple[Array, Array]:
    """Attitude and collective thrust that produce a world-frame acceleration.

    Parameters
    ----------
    acc_enu_m_s2 : array_like, shape (K, 3)
        Desired accelerations (ENU, m/s^2).
    yaw_rad : float
        Heading (ENU, about +z).
    mass_kg : float
        Vehicle mass.
    min_thrust_fraction : float
        The thrust vector's vertical component is kept at least this fraction of ``g`` so that free fall never asks
        for an upside-down attitude.

    Returns
    -------
    q_wxyz : ndarray, shape (K, 4)
        Attitude, ``q = q_yaw ⊗ q_tilt`` with ``w >= 0``.
    thrust_n : ndarray, shape (K,)
        Collective thrust.
    """
    acc = np.atleast_2d(np.asarray(acc_enu_m_s2, dtype=float))
    force = acc + np.array([0.0, 0.0, GRAVITY_M_S2])
    force[:, 2] = np.maximum(force[:, 2], min_thrust_fraction * GRAVITY_M_S2)
    thrust = mass_kg * np.linalg.norm(force, axis=1)
    z_world = force / np.linalg.norm(force, axis=1, keepdims=True)
    # Express the thrust direction in the yaw-rotated frame, then tilt e3 onto it with the shortest rotation.
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    zx = c * z_world[:, 0] + s * z_world[:, 1]
    zy = -s * z_world[:, 0] + c * z_world[:, 1]
    zz = z_world[:, 2]
    q_tilt = np.stack([1.0 + zz, -zy, zx, np.zeros_like(zz)], axis=1)
    q_tilt /= np.linalg.norm(q_tilt, axis=1, keepdims=True)
    cy, sy = np.cos(yaw_rad / 2.0), np.sin(yaw_rad / 2.0)
    # q_yaw ⊗ q_tilt with q_yaw = [cy, 0, 0, sy] and q_tilt = [w, x, y, 0].
    w, x, y = q_tilt[:, 0], q_tilt[:, 1], q_tilt[:, 2]
    q = np.stack([cy * w, cy * x - sy * y, cy * y + sy * x, sy * w], axis=1)
    return q, thrust
