"""Decentralized deadlock resolution: a right-hand detour of the reference.

The paper's conservative barrier treats every relative motion as an approach, so two vehicles that meet head-on
(or a vehicle and a crossing obstacle) settle into a stand-off: neither the barrier nor a one-second tracking cost
rewards the sideways move that would let them pass. The paper names this deadlock as its limitation.

The rule here breaks the symmetry the way road traffic does, without communication: every vehicle shifts its own
reference to the right of the line of sight to each entity that stands in its way (ahead of it along the reference
direction and closer than ``activation_m``), by up to ``detour_m`` as the gap closes. Two vehicles meeting head-on
both keep right and pass; a vehicle meeting a crossing obstacle is steered behind it. Only the reference moves: the
barrier constraints, and with them the safety guarantees, are untouched. ``controller.deadlock = off`` restores the
paper's behaviour.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: The detour starts at this distance (m) beyond the required distance and is full at the required distance.
ACTIVATION_M = 2.0
#: Largest lateral shift of the reference (m).
DETOUR_M = 1.0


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
    heading = np.array([heading_enu[0], heading_enu[1], 0.0])
    norm = np.linalg.norm(heading)
    if norm < 1e-6 or len(others_pos_enu_m) == 0:
        return np.zeros(3)
    heading /= norm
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
