"""The ESC + motor + propeller thrust curve shared by the bridge (commands for PX4) and the emulator (physics).

PX4 commands each motor with a *relative thrust* ``rel`` in [0, 1] and inverts its thrust-curve model
``rel = f x^2 + (1 - f) x`` (``f = THR_MDL_FAC``) to get the normalized output ``x`` sent to the ESC. The real
propulsion turns ``x`` into thrust along its own curve, with the vehicle's true factor (the vehicle file's
``thrust_model_factor``): ``thrust = T_min + (T_max - T_min) (f_true x^2 + (1 - f_true) x)``. When
``THR_MDL_FAC`` matches the real curve the relative thrust is linear in newtons; when it does not, the mismatch
is what a mis-set parameter does on a real vehicle.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = ["output_from_rel_thrust", "rel_thrust_for_thrust", "rel_thrust_from_output", "thrust_for_rel_thrust"]


def rel_thrust_from_output(output: ArrayLike, factor: float) -> Array:
    """Relative thrust of a motor at normalized output ``x``: ``f x^2 + (1 - f) x``, shape like ``output``."""
    x = np.asarray(output, dtype=float)
    return factor * x * x + (1.0 - factor) * x


def output_from_rel_thrust(rel_thrust: ArrayLike, factor: float) -> Array:
    """Normalized output ``x in [0, 1]`` that gives ``rel_thrust`` on the curve ``f x^2 + (1 - f) x``."""
    rel = np.clip(np.asarray(rel_thrust, dtype=float), 0.0, 1.0)
    if factor < 1e-6:
        return rel
    b = 1.0 - factor
    return (-b + np.sqrt(b * b + 4.0 * factor * rel)) / (2.0 * factor)


def thrust_for_rel_thrust(rel_thrust: ArrayLike, *, param_factor: float, true_factor: float, thrust_min_n: float,
                          thrust_max_n: float) -> Array:
    """Thrust (N) a motor produces when PX4 commands ``rel_thrust``, same shape.

    Parameters
    ----------
    rel_thrust : array_like
        PX4's relative thrust commands in [0, 1] (clipped).
    param_factor : float
        ``THR_MDL_FAC`` of the autopilot (the curve PX4 inverts).
    true_factor : float
        The propulsion's real curve factor.
    thrust_min_n, thrust_max_n : float
        Thrust at output 0 and 1, N.
    """
    x = output_from_rel_thrust(rel_thrust, param_factor)
    return thrust_min_n + (thrust_max_n - thrust_min_n) * rel_thrust_from_output(x, true_factor)


def rel_thrust_for_thrust(thrust_n: ArrayLike, *, param_factor: float, true_factor: float, thrust_min_n: float,
                          thrust_max_n: float) -> Array:
    """Inverse of :func:`thrust_for_rel_thrust`: the relative thrust command that yields ``thrust_n``.

    Parameters
    ----------
    thrust_n : array_like
        Wanted motor thrusts, N (clipped to the motor's range).
    param_factor, true_factor, thrust_min_n, thrust_max_n : float
        As in :func:`thrust_for_rel_thrust`.

    Returns
    -------
    ndarray
        Relative thrust commands in [0, 1], same shape.
    """
    span = thrust_max_n - thrust_min_n
    true_rel = np.clip((np.asarray(thrust_n, dtype=float) - thrust_min_n) / span, 0.0, 1.0)
    return rel_thrust_from_output(output_from_rel_thrust(true_rel, true_factor), param_factor)
