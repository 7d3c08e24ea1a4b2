"""Where a blocked descent comes down: flightstack.control.landing."""

from __future__ import annotations

import numpy as np

from flightstack.control.fallback import Hazards
from flightstack.control.landing import clear_land_point


def _hazards(*entries):
    pos = np.array([e[0] for e in entries], dtype=float).reshape(-1, 3)
    return Hazards(pos, np.zeros_like(pos), np.array([e[1] for e in entries], dtype=float))


def test_a_clear_target_is_kept():
    target = np.array([1.0, 2.0, 0.3])
    point = clear_land_point(target, target + np.array([0.0, 0.0, 1.0]), _hazards(([4.0, 2.0, 0.3], 1.0)), margin_m=0.2)
    np.testing.assert_allclose(point, target)


def test_a_target_inside_a_hazard_moves_straight_away_to_its_distance():
    hazards = _hazards(([0.0, 0.0, 1.0], 1.85))  # a landed neighbour's last state, grown
    target = np.array([1.0, 0.0, 0.3])
    point = clear_land_point(target, np.array([1.0, 0.0, 1.2]), hazards, margin_m=0.2)
    assert point is not None
    assert point[2] == target[2] and abs(point[1]) < 1e-12 and point[0] > 1.0  # same height, pushed along +x
    assert np.linalg.norm(point - hazards.pos_enu_m[0]) >= 1.85 + 0.2
    assert np.linalg.norm(point - hazards.pos_enu_m[0]) < 1.85 + 0.2 + 0.01  # no further than it must


def test_a_target_right_below_a_hazard_moves_away_from_the_vehicle_side_and_stays_in_bounds():
    hazards = _hazards(([0.0, 0.0, 0.3], 1.0))
    point = clear_land_point(np.array([0.0, 0.0, 0.3]), np.array([-0.5, 0.0, 1.0]), hazards, margin_m=0.1,
                             xy_min_m=np.array([-3.0, -3.0]), xy_max_m=np.array([3.0, 3.0]))
    assert point is not None and point[0] < -1.09 and np.linalg.norm(point - hazards.pos_enu_m[0]) >= 1.1


def test_no_clear_point_in_bounds_is_none():
    hazards = _hazards(([0.0, 0.0, 0.3], 2.0))
    point = clear_land_point(np.array([0.5, 0.0, 0.3]), np.array([0.5, 0.0, 1.0]), hazards, margin_m=0.2,
                             xy_min_m=np.array([-1.0, -1.0]), xy_max_m=np.array([1.0, 1.0]))
    assert point is None
