"""The paper's pairwise exponential control barrier function (section IV-B).

For the ego quadrotor ``i`` and another entity ``j`` (quadrotor or obstacle):

- ``h = |p_rel|^2 - D^2`` with ``p_rel = p_j - p_i`` and ``D = d_s + r_i + r_j``;
- the conservative relative velocity ``v~ = -|v_rel| p_rel / |p_rel|`` (the other entity is assumed to head
  straight for the ego at the current relative speed);
- ``hdot = 2 p_rel . v~ = -2 |p_rel| |v_rel|``;
- ``hddot = 2 |v~|^2 - 2 p_rel . a_i`` (the other entity keeps its velocity: ``a_j = 0``);
- the constraint ``G = hddot + alpha2 hdot + alpha1 h >= 0``.

``conservative=False`` uses the true relative velocity instead (``hdot = 2 p_rel . v_rel``), the textbook ECBF of
the double integrator: the same in a head-on approach (the worst case, so the paper's detection-range bounds still
hold) but it does not treat entities that move side by side or apart as approaching. It is an option beyond the
paper (``controller.relative_velocity``), meant for dense scenes where the conservative barrier cannot be
satisfied at all by vehicles that pass each other.

The functions take the array module (``numpy`` or ``casadi``) as an argument so that the NMPC's symbolic constraint
and the NumPy safety monitor are literally the same expressions. ``eps_m`` smooths the norms at zero so the
constraint is differentiable when the relative velocity vanishes (it changes ``G`` by less than ``2 eps`` in each
norm).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: Smoothing of |p_rel| and |v_rel| (m and m/s).
NORM_EPS = 1e-3


@dataclass(frozen=True)
class BarrierTerms:
    """Barrier function and its conservative time derivatives (SI units: m^2, m^2/s, m^2/s^2)."""

    h: Any
    hdot: Any
    hddot: Any


def _norm(xp: Any, vec: Any, eps: float) -> Any:
    if xp is np:
        return np.sqrt(np.sum(vec * vec, axis=-1) + eps * eps)
    return xp.sqrt(xp.dot(vec, vec) + eps * eps)


def _dot(xp: Any, a: Any, b: Any) -> Any:
    if xp is np:
        return np.sum(a * b, axis=-1)
    return xp.dot(a, b)


def barrier_terms(xp: Any, p_rel_m: Any, v_rel_m_s: Any, acc_ego_m_s2: Any, required_distance_m: Any,
                  eps: float = NORM_EPS, conservative: bool = True) -> BarrierTerms:
    """``h``, ``hdot`` and ``hddot`` of the paper's barrier, by default with the conservative relative velocity.

    Parameters
    ----------
    xp : module
        ``numpy`` (arrays, batched over leading axes) or ``casadi`` (symbolic column vectors).
    p_rel_m : array, shape (..., 3)
        ``p_j - p_i`` in the world frame (m).
    v_rel_m_s : array, shape (..., 3)
        ``v_j - v_i`` (m/s).
    acc_ego_m_s2 : array, shape (..., 3)
        Acceleration of the ego quadrotor (m/s^2).
    required_distance_m : float or array, shape (...)
        ``D = d_s + r_i + r_j`` (m).
    eps : float
        Norm smoothing.
    conservative : bool
        The paper's ``v~`` (default) or the true relative velocity in ``hdot`` (see the module notes).

    Returns
    -------
    BarrierTerms
    """
    dist = _norm(xp, p_rel_m, eps)
    speed = _norm(xp, v_rel_m_s, eps)
    h = _dot(xp, p_rel_m, p_rel_m) - required_distance_m * required_distance_m
    hdot = -2.0 * dist * speed if conservative else 2.0 * _dot(xp, p_rel_m, v_rel_m_s)
    hddot = 2.0 * speed * speed - 2.0 * _dot(xp, p_rel_m, acc_ego_m_s2)
    return BarrierTerms(h=h, hdot=hdot, hddot=hddot)


def ecbf_constraint(xp: Any, p_rel_m: Any, v_rel_m_s: Any, acc_ego_m_s2: Any, required_distance_m: Any,
                    alpha1: float, alpha2: float, eps: float = NORM_EPS, conservative: bool = True) -> Any:
    """``G = hddot + alpha2 hdot + alpha1 h`` (m^2/s^2); the ECBF asks ``G >= 0``. See :func:`barrier_terms`."""
    t = barrier_terms(xp, p_rel_m, v_rel_m_s, acc_ego_m_s2, required_distance_m, eps, conservative)
    return t.hddot + alpha2 * t.hdot + alpha1 * t.h
