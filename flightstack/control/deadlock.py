"""Decentralized deadlock resolution: a right-hand detour of the reference, always or only when stuck.

The paper's conservative barrier treats every relative motion as an approach, so two vehicles that meet head-on
(or a vehicle and a crossing obstacle) settle into a stand-off: neither the barrier nor a one-second tracking cost
rewards the sideways move that would let them pass. The paper names this deadlock as its limitation.

The rule here breaks the symmetry the way road traffic does, without communication: a vehicle shifts its own
reference to the right of the line of sight to each entity that stands in its way (ahead of it along the reference
direction and closer than ``activation_m``), by up to ``detour_m`` as the gap closes. Two vehicles meeting head-on
both keep right and pass; a vehicle meeting a crossing obstacle is steered behind it. Only the reference moves: the
barrier constraints, and with them the safety guarantees, are untouched.

``controller.deadlock`` chooses when the rule acts:

- ``off``: never (the paper's behaviour);
- ``right_hand``: at every step near entities in the way;
- ``detect``: a vehicle that :class:`StuckDetector` finds stuck (slow, behind its reference, a barrier close, for
  ``dwell_s``) flies to a temporary side-step goal ``SIDE_STEP_M`` to the right of its heading
  (:func:`side_step_goal`) for ``hold_s``, then back on its reference; stuck again, it steps right again from where
  it is, so it walks along an obstacle wider than the shift of ``right_hand``. Traffic that flows is left alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: The detour starts at this distance (m) beyond the required distance and is full at the required distance.
ACTIVATION_M = 2.0
#: Largest lateral shift of the reference (m).
DETOUR_M = 1.0
#: Stuck means: slower than this (m/s), ...
STUCK_SPEED_M_S = 0.15
#: ... farther than this from where the reference is now (m), ...
STUCK_LAG_M = 0.5
#: ... with a barrier entity closer than this beyond its required distance (m), ...
STUCK_GAP_M = 0.5
#: ... for this long without a break (s).
STUCK_DWELL_S = 1.0
#: Once stuck, the detour stays on this long after the last stuck instant (s): time to reach the side step.
DETOUR_HOLD_S = 4.0
#: Length of a side step to the right of the heading (m).
SIDE_STEP_M = 2.0


def _horizontal_unit(vec_enu: Array) -> Array | None:
    """The horizontal direction of ``vec_enu`` (3,) as a unit vector with z = 0; ``None`` if it has none."""
    flat = np.array([vec_enu[0], vec_enu[1], 0.0])
    norm = np.linalg.norm(flat)
    return flat / norm if norm >= 1e-6 else None


def right_hand_offset(pos_enu_m: Array, heading_enu: Array, others_pos_enu_m: Array, required_m: Array,
                      activation_m: float = ACTIVATION_M, detour_m: float = DETOUR_M) -> Array:
    """Horizontal reference shift (ENU, m), shape (3,), for the entities in the way.

    Parameters
    ----------
    pos_enu_m : ndarray, shape (3,)
        The ego's position.
    heading_enu : ndarray, shape (3,)
        Direction the reference moves in (need not be normalized; zero: no detour).
    others_pos_enu_m : ndarray, shape (M, 3)
        Positions of the entities in the barrier constraints.
    required_m : ndarray, shape (M,)
        Their required distances ``d_s + r_i + r_j``.
    activation_m, detour_m : float
        See the module constants.

    Returns
    -------
    ndarray, shape (3,)
        Sum of the per-entity shifts, capped at ``detour_m``.
    """
    heading = _horizontal_unit(heading_enu)
    if heading is None or len(others_pos_enu_m) == 0:
        return np.zeros(3)
    rel = np.asarray(others_pos_enu_m, dtype=float) - pos_enu_m
    rel[:, 2] = 0.0
    dist = np.linalg.norm(rel, axis=1)
    valid = dist > 1e-6
    if not np.any(valid):
        return np.zeros(3)
    rel, dist, required = rel[valid], dist[valid], np.asarray(required_m, dtype=float)[valid]
    line = rel / dist[:, None]
    ahead = np.clip(line @ heading, 0.0, 1.0)
    closeness = np.clip((required + activation_m - dist) / activation_m, 0.0, 1.0)
    right = np.stack([line[:, 1], -line[:, 0], np.zeros(len(line))], axis=1)  # line x z-up
    shift = (detour_m * ahead * closeness)[:, None] * right
    total = shift.sum(axis=0)
    length = np.linalg.norm(total)
    if length > detour_m:
        total *= detour_m / length
    return total


def side_step_goal(pos_enu_m: Array, heading_enu: Array, step_m: float = SIDE_STEP_M) -> Array:
    """The temporary goal of a stuck vehicle: ``step_m`` to the right of its horizontal heading, same height.

    Parameters
    ----------
    pos_enu_m : ndarray, shape (3,)
        The vehicle's position.
    heading_enu : ndarray, shape (3,)
        Where its reference leads (need not be normalized; without a horizontal part: +x).
    step_m : float
        Length of the step, m.

    Returns
    -------
    ndarray, shape (3,)
        ENU, m.
    """
    heading = _horizontal_unit(heading_enu)
    if heading is None:
        heading = np.array([1.0, 0.0, 0.0])
    return np.asarray(pos_enu_m, dtype=float) + step_m * np.array([heading[1], -heading[0], 0.0])


@dataclass
class StuckDetector:
    """Detects that a vehicle is stuck in a stand-off; one per vehicle, fed at every control step.

    Parameters
    ----------
    speed_m_s, lag_m, gap_m, dwell_s, hold_s : float
        Thresholds, see :data:`STUCK_SPEED_M_S`, :data:`STUCK_LAG_M`, :data:`STUCK_GAP_M`, :data:`STUCK_DWELL_S`
        and :data:`DETOUR_HOLD_S`.

    Attributes
    ----------
    detections : int
        How many times the vehicle was found stuck: once per ``dwell_s`` of being blocked without a break.
    """

    speed_m_s: float = STUCK_SPEED_M_S
    lag_m: float = STUCK_LAG_M
    gap_m: float = STUCK_GAP_M
    dwell_s: float = STUCK_DWELL_S
    hold_s: float = DETOUR_HOLD_S
    detections: int = 0
    _blocked_since_s: float | None = field(default=None, repr=False)
    _detour_until_s: float = field(default=-math.inf, repr=False)

    def update(self, t_s: float, speed_m_s: float, lag_m: float, gap_m: float) -> bool:
        """Feed one control step; whether the detour is on.

        Parameters
        ----------
        t_s : float
            Time of the step, s (non-decreasing).
        speed_m_s : float
            The vehicle's speed, m/s.
        lag_m : float
            Distance from the vehicle to its reference position at ``t_s``, m.
        gap_m : float
            Smallest ``distance - required distance`` over the entities in its barrier constraints, m (``inf``:
            none in range).

        Returns
        -------
        bool
            True while the vehicle is stuck or within ``hold_s`` of having been.
        """
        blocked = speed_m_s < self.speed_m_s and lag_m > self.lag_m and gap_m < self.gap_m
        if not blocked:
            self._blocked_since_s = None
        else:
            if self._blocked_since_s is None:
                self._blocked_since_s = t_s
            if t_s - self._blocked_since_s >= self.dwell_s:
                self.detections += 1
                self._blocked_since_s = t_s  # still blocked one dwell later: another detection
                self._detour_until_s = t_s + self.hold_s
        return t_s <= self._detour_until_s
