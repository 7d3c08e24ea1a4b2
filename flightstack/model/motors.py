"""The ESC + motor + propeller thrust curve shared by the bridge (commands for PX4) and the emulator (physics).

PX4 commands each motor with a *relative thrust* ``rel`` in [0, 1] and inverts its thrust-curve model
``rel = f x^2 + (1 - f) x`` (``f = THR_MDL_FAC``) to get the normalized output ``x`` sent to the ESC. The real
propulsion turns ``x`` into thrust along its own curve, with the vehicle's true factor (the vehicle file's
``thrust_model_factor``): ``thrust = T_min + (T_max - T_min) (f_true x^2 + (1 - f_true) x)``. When
``THR_MDL_FAC`` matches the real curve the relative thrust is linear in newtons; when it does not, the mismatch
is what a mis-set parameter does on a real vehicle.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = ["output_from_rel_thrust", "output_on_curve", "rel_thrust_for_thrust", "rel_thrust_from_output",
           "rel_thrust_from_output_expr", "thrust_for_rel_thrust", "thrust_on_curve"]

# Keeps the root of the thrust curve finite where it is 0 / 0 (factor 1, relative thrust 0).
_ROOT_EPS = 1e-12


def rel_thrust_from_output(output: ArrayLike, factor: float) -> Array:
    """Relative thrust of a motor at normalized output ``x``: ``f x^2 + (1 - f) x``, shape like ``output``."""
    return rel_thrust_from_output_expr(np.asarray(output, dtype=float), factor)


def output_from_rel_thrust(rel_thrust: ArrayLike, factor: float) -> Array:
    """Normalized output ``x in [0, 1]`` that gives ``rel_thrust`` (clipped to [0, 1]) on the curve
    ``f x^2 + (1 - f) x``, shape like ``rel_thrust``."""
    return output_on_curve(np.clip(np.asarray(rel_thrust, dtype=float), 0.0, 1.0), factor)


def output_on_curve(rel_thrust: Any, factor: Any) -> Any:
    """The root in [0, 1] of ``f x^2 + (1 - f) x = rel`` for ``rel`` already in [0, 1].

    Written as ``2 rel / (b + sqrt(b^2 + 4 f rel))`` with ``b = 1 - f``, which holds for every ``f`` in [0, 1]
    (``f = 0`` included) without a branch, and with arithmetic only, so that NumPy arrays and CasADi expressions
    (the emulator's generated rate loop) take the same code.
    """
    b = 1.0 - factor
    return 2.0 * rel_thrust / (b + (b * b + 4.0 * factor * rel_thrust) ** 0.5 + _ROOT_EPS)


def thrust_on_curve(rel_thrust: Any, param_factor: Any, true_factor: float, thrust_min_n: float,
                    thrust_max_n: float) -> Any:
    """:func:`thrust_for_rel_thrust` for relative thrusts already in [0, 1], in arithmetic only (NumPy arrays and
    CasADi expressions alike); arguments as there."""
    x = output_on_curve(rel_thrust, param_factor)
    return thrust_min_n + (thrust_max_n - thrust_min_n) * rel_thrust_from_output_expr(x, true_factor)


def rel_thrust_from_output_expr(output: Any, factor: Any) -> Any:
    """``f x^2 + (1 - f) x`` in arithmetic only (NumPy arrays and CasADi expressions)."""
    return factor * output * output + (1.0 - factor) * output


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
    rel = np.clip(np.asarray(rel_thrust, dtype=float), 0.0, 1.0)
    return thrust_on_curve(rel, param_factor, true_factor, thrust_min_n, thrust_max_n)


def rel_thrust_for_thrust(thrust_n: ArrayLike, *, param_factor: float, true_factor: float, thrust_min_n: float,
                          thrust_max_n: float) -> Array | float:
    """Inverse of :func:`thrust_for_rel_thrust`: the relative thrust command that yields ``thrust_n``.

    Parameters
    ----------
    thrust_n : array_like
        Wanted motor thrusts, N (clipped to the motor's range).
    param_factor, true_factor, thrust_min_n, thrust_max_n : float
        As in :func:`thrust_for_rel_thrust`.

    Returns
    -------
    ndarray or float
        Relative thrust commands in [0, 1], same shape (a float for a float).
    """
    span = thrust_max_n - thrust_min_n
    if isinstance(thrust_n, float):  # one value (the collective of a setpoint): plain floats, no NumPy overhead
        rel = min(max((thrust_n - thrust_min_n) / span, 0.0), 1.0)
        return rel_thrust_from_output_expr(output_on_curve(rel, true_factor), param_factor)
    true_rel = np.clip((np.asarray(thrust_n, dtype=float) - thrust_min_n) / span, 0.0, 1.0)
    return rel_thrust_from_output(output_from_rel_thrust(true_rel, true_factor), param_factor)
