"""Where a vehicle can come down: a landing point clear of the barriers' hazards."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from flightstack.control.fallback import Hazards

Array = NDArray[np.float64]

__all__ = ["clear_land_point"]

_PASSES = 4  # moving the point clear of one hazard can bring it into another: a few rounds settle it


def clear_land_point(target_enu_m: Array, vehicle_pos_enu_m: Array, hazards: Hazards, *, margin_m: float,
                     xy_min_m: Array | None = None, xy_max_m: Array | None = None) -> Array | None:
    """The point nearest ``target_enu_m`` (moved horizontally, same height) that keeps every hazard's distance.

    A hazard ``i`` at ``p_i`` needs ``|point - p_i| >= required_i + margin_m``. A point too close to it is pushed
    straight away from it in the horizontal plane (away from where the vehicle is, when the point is right above
    or below it) to the smallest horizontal distance that gives that distance at the point's height.

    Parameters
    ----------
    target_enu_m : ndarray, shape (3,)
        The landing point that was wanted (ENU, m).
    vehicle_pos_enu_m : ndarray, shape (3,)
        Where the vehicle is (ENU, m).
    hazards : Hazards
        The barriers' entities and their required distances.
    margin_m : float
        Distance kept beyond each required distance, m.
    xy_min_m, xy_max_m : ndarray, shape (2,), optional
        Horizontal bounds the point must stay in (the arena less a margin), m.

    Returns
    -------
    ndarray, shape (3,) or None
        The point, or ``None`` when no point found within the bounds keeps every distance.
    """
    point = np.array(target_enu_m, dtype=float)
    positions = np.asarray(hazards.pos_enu_m, dtype=float).reshape(-1, 3)
    needs = np.asarray(hazards.required_m, dtype=float).reshape(-1) + margin_m
    for _ in range(_PASSES):
        moved = False
        for p, need in zip(positions, needs, strict=True):
            offset = point - p
            if float(np.linalg.norm(offset)) >= need:
                continue
            away = offset[0:2]
            if float(np.linalg.norm(away)) < 1e-6:
                away = np.asarray(vehicle_pos_enu_m, dtype=float)[0:2] - p[0:2]
            if float(np.linalg.norm(away)) < 1e-6:
                away = np.array([1.0, 0.0])
            horizontal = math.sqrt(max(need * need - offset[2] * offset[2], 0.0)) + 1e-3
            point[0:2] = p[0:2] + away / float(np.linalg.norm(away)) * horizontal
            if xy_min_m is not None and xy_max_m is not None:
                point[0:2] = np.clip(point[0:2], xy_min_m, xy_max_m)
            moved = True
        if not moved:
            return point
    clear = all(float(np.linalg.norm(point - p)) >= need - 1e-9 for p, need in zip(positions, needs, strict=True))
    return point if clear else None
