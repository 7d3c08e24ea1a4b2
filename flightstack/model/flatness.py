"""Differential flatness of the quadrotor: attitude and collective thrust from a desired acceleration.

The same expressions serve the NMPC's generated code (CasADi, one node at a time) and NumPy callers (batched):
:func:`flat_attitude` takes the array module as an argument, like :mod:`flightstack.control.ecbf`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack.model.quadrotor import GRAVITY_M_S2

Array = NDArray[np.float64]

#: The thrust vector's vertical component is kept at least this fraction of g, so that a reference in free fall
#: never asks for an upside-down attitude.
MIN_THRUST_FRACTION = 0.05


def flat_attitude(xp: Any, ax: Any, ay: Any, az: Any, cos_half_yaw: Any, sin_half_yaw: Any,
                  mass_kg: float) -> tuple[Any, Any]:
    """Attitude ``q = q_yaw ⊗ q_tilt`` and collective thrust producing the acceleration ``(ax, ay, az)``.

    Parameters
    ----------
    xp : module
        ``numpy`` (arrays of any common shape) or ``casadi`` (symbolic scalars).
    ax, ay, az : array or symbolic
        Desired acceleration, ENU (m/s^2).
    cos_half_yaw, sin_half_yaw : array or symbolic
        Cosine and sine of half the heading (ENU, about +z).
    mass_kg : float
        Vehicle mass.

    Returns
    -------
    q_wxyz : tuple of four arrays or symbols
        Attitude components ``(w, x, y, z)`` (``w >= 0`` for headings in (-pi, pi)).
    thrust_n : array or symbol
        Collective thrust.
    """
    fmax = np.maximum if xp is np else xp.fmax
    cos_yaw = cos_half_yaw * cos_half_yaw - sin_half_yaw * sin_half_yaw
    sin_yaw = 2.0 * cos_half_yaw * sin_half_yaw
    fx, fy = ax, ay
    fz = fmax(az + GRAVITY_M_S2, MIN_THRUST_FRACTION * GRAVITY_M_S2)
    norm = xp.sqrt(fx * fx + fy * fy + fz * fz)
    zx, zy, zz = fx / norm, fy / norm, fz / norm
    # Thrust direction in the yaw-rotated frame, then the shortest rotation taking e3 onto it.
    bx = cos_yaw * zx + sin_yaw * zy
    by = -sin_yaw * zx + cos_yaw * zy
    tw, tx, ty = 1.0 + zz, -by, bx
    tnorm = xp.sqrt(tw * tw + tx * tx + ty * ty)
    tw, tx, ty = tw / tnorm, tx / tnorm, ty / tnorm
    # q_yaw ⊗ q_tilt with q_yaw = [cos(yaw/2), 0, 0, sin(yaw/2)] and q_tilt = [tw, tx, ty, 0].
    c, s = cos_half_yaw, sin_half_yaw
    q = (c * tw, c * tx - s * ty, c * ty + s * tx, s * tw)
    return q, mass_kg * norm


def attitude_and_thrust(acc_enu_m_s2: ArrayLike, yaw_rad: float, mass_kg: float) -> tuple[Array, Array]:
    """Batched NumPy form of :func:`flat_attitude`.

    Parameters
    ----------
    acc_enu_m_s2 : array_like, shape (K, 3)
        Desired accelerations (ENU, m/s^2).
    yaw_rad : float
        Heading (ENU, about +z).
    mass_kg : float
        Vehicle mass.

    Returns
    -------
    q_wxyz : ndarray, shape (K, 4)
    thrust_n : ndarray, shape (K,)
    """
    acc = np.atleast_2d(np.asarray(acc_enu_m_s2, dtype=float))
    q, thrust = flat_attitude(np, acc[:, 0], acc[:, 1], acc[:, 2], np.cos(yaw_rad / 2.0), np.sin(yaw_rad / 2.0),
                              mass_kg)
    return np.stack(q, axis=1), thrust
