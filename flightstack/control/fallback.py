"""Braking fallback: a geometric attitude controller that stops the vehicle when the NMPC cannot be trusted.

It needs nothing but the state estimate and the vehicle parameters, so it also covers a failed or non-finite
solve. Its nominal command is a deceleration ``a = -k_v v`` (and a climb back above the floor), horizontal part
limited to ``BRAKING_FRACTION_G`` of g, vertical part to the same, so that stopping a fall always has priority over
stopping sideways. With hazards (the entities of the barrier constraints, at constant velocity), the acceleration
is then filtered through the same pairwise ECBFs as the NMPC's, on the point-mass model (``G_j(a) = G_j(0) - 2
p_rel,j . a``): the acceleration closest to the nominal one, within the same limits, that keeps every ``G_j >= 0``;
when no such acceleration exists, one shared slack with an exact (L1) penalty makes it the one that maximizes the
worst ``G_j``, i.e. brakes along the direction of least barrier decrease. A small dense QP (DAQP); should it fail,
the nominal command stands.

The acceleration becomes an attitude and collective thrust by differential flatness (holding heading), tracked with
the SO(3) controller of Lee et al. (2010) and mixed into motor thrusts by the inverse allocation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import daqp
import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.control import ecbf
from flightstack.model.flatness import attitude_and_thrust
from flightstack.model.quadrotor import GRAVITY_M_S2, allocation_matrix

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

Array = NDArray[np.float64]

#: Largest braking deceleration, horizontal and vertical separately, as a fraction of g.
BRAKING_FRACTION_G = 0.5
#: Exact penalty of the barrier filter's slack (per m^2/s^2 of the worst ECBF violation), and the slack's small
#: quadratic weight (keeps the QP strictly convex).
FILTER_PENALTY = 1e4
FILTER_SLACK_QUADRATIC = 1e-3


@dataclass(frozen=True)
class Hazards:
    """The entities the braking vehicle must keep clear of (those of the NMPC's barrier constraints).

    Attributes
    ----------
    pos_enu_m, vel_enu_m_s : ndarray, shape (M, 3)
        Positions and (constant) velocities, ENU.
    required_m : ndarray, shape (M,)
        Required distances ``d_s + r_i + r_j``, m.
    """

    pos_enu_m: Array
    vel_enu_m_s: Array
    required_m: Array


@dataclass(frozen=True)
class BrakingCommand:
    """What the braking controller asks for.

    Attributes
    ----------
    thrusts_n : ndarray, shape (4,)
        Motor thrusts of its own attitude controller, N.
    q_target_wxyz : ndarray, shape (4,)
        The attitude it steers to (FLU -> ENU), for autopilots that take attitude setpoints.
    collective_n : float
        The total thrust that goes with it, N.
    """

    thrusts_n: Array
    q_target_wxyz: Array
    collective_n: float


class BrakingController:
    """Stop and hover.

    Parameters
    ----------
    vehicle : VehicleConfig
    controller : ControllerConfig
        The controller settings: the ECBF gains and form of the barrier filter (the braking limit is
        ``BRAKING_FRACTION_G``).
    k_vel_1_s, k_att_1_s2, k_rate_1_s : float
        Velocity gain (1/s) and attitude/rate gains (normalized by inertia).
    """

    def __init__(self, vehicle: VehicleConfig, controller: ControllerConfig, *, k_vel_1_s: float = 1.5,
                 k_att_1_s2: float = 150.0, k_rate_1_s: float = 25.0) -> None:
        self.vehicle = vehicle
        self.config = controller
        self.a_max = BRAKING_FRACTION_G * GRAVITY_M_S2
        self.k_vel = k_vel_1_s
        self.k_att = k_att_1_s2
        self.k_rate = k_rate_1_s
        self._inertia = np.asarray(vehicle.inertia_kg_m2, dtype=float)
        self._alloc_inv = np.linalg.inv(allocation_matrix(vehicle))

    def thrusts(self, state: Array, floor_z_m: float | None = None, hazards: Hazards | None = None) -> Array:
        """Motor thrusts (N), shape (4,), that brake the vehicle in state ``state`` (13,); see :meth:`command`."""
        return self.command(state, floor_z_m, hazards).thrusts_n

    def acceleration(self, state: Array, floor_z_m: float | None = None, hazards: Hazards | None = None) -> Array:
        """The braking acceleration (ENU, m/s^2), shape (3,), before it becomes an attitude; see :meth:`command`."""
        x = np.nan_to_num(np.asarray(state, dtype=float))
        acc = -self.k_vel * x[3:6]
        if floor_z_m is not None and x[2] < floor_z_m:
            acc[2] += self.k_vel * self.k_vel * (floor_z_m - x[2])
        horizontal = np.linalg.norm(acc[0:2])
        if horizontal > self.a_max:
            acc[0:2] *= self.a_max / horizontal
        acc[2] = np.clip(acc[2], -self.a_max, self.a_max)
        if hazards is not None and len(hazards.pos_enu_m):
            acc = self._barrier_filter(x, acc, hazards)
        return acc

    def _barrier_filter(self, x: Array, nominal: Array, hazards: Hazards) -> Array:
        """``min |a - nominal|^2 + P s`` s.t. ``G_j(0) - 2 p_rel,j . a + s >= 0``, ``|a_i| <= a_max``, ``s >= 0``."""
        cfg = self.config
        p_rel = np.asarray(hazards.pos_enu_m, dtype=float) - x[0:3]
        v_rel = np.asarray(hazards.vel_enu_m_s, dtype=float) - x[3:6]
        g0 = ecbf.ecbf_constraint(np, p_rel, v_rel, np.zeros_like(p_rel), np.asarray(hazards.required_m, dtype=float),
                                  cfg.alpha1, cfg.alpha2, conservative=cfg.relative_velocity == "conservative")
        if not np.isfinite(g0).all() or not np.isfinite(p_rel).all():
            return nominal
        m = len(g0)
        H = np.diag([1.0, 1.0, 1.0, FILTER_SLACK_QUADRATIC])
        f = np.array([-nominal[0], -nominal[1], -nominal[2], FILTER_PENALTY])
        A = np.hstack([-2.0 * p_rel, np.ones((m, 1))])
        upper = np.concatenate([np.full(3, self.a_max), [1e30], np.full(m, 1e30)])
        lower = np.concatenate([np.full(3, -self.a_max), [0.0], -g0])
        z, _, exitflag, _ = daqp.solve(H, f, A, upper, lower, np.zeros(4 + m, dtype=np.int32))
        if exitflag < 1 or not np.isfinite(z).all():
            return nominal
        return np.asarray(z[:3], dtype=float)

    def command(self, state: Array, floor_z_m: float | None = None, hazards: Hazards | None = None) -> BrakingCommand:
        """The braking command for the vehicle in state ``state`` (13,).

        Below ``floor_z_m`` (ENU z, m) it also climbs back to it. ``hazards`` are the entities in the barrier
        constraints; the braking acceleration keeps their ECBFs where it can (see the module notes).
        """
        x = np.nan_to_num(np.asarray(state, dtype=float))
        q = x[6:10]
        q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-6 else np.array([1.0, 0, 0, 0])
        omega = x[10:13]
        acc = self.acceleration(x, floor_z_m, hazards)
        yaw = float(frames.quat_to_euler(q)[2])
        q_des, thrust = attitude_and_thrust(acc[None, :], yaw, self.vehicle.mass_kg)
        rot = frames.quat_to_rotmat(q)
        rot_des = frames.quat_to_rotmat(q_des[0])
        err = rot_des.T @ rot - rot.T @ rot_des
        e_r = 0.5 * np.array([err[2, 1], err[0, 2], err[1, 0]])
        torque = self._inertia * (-self.k_att * e_r - self.k_rate * omega)
        # Project the desired thrust on the current body z axis: no thrust spent while still tilting away.
        collective = float(thrust[0]) * max(0.2, float(rot[:, 2] @ rot_des[:, 2]))
        u = self._alloc_inv @ np.concatenate([[collective], torque])
        return BrakingCommand(np.clip(u, self.vehicle.motor_thrust_min_n, self.vehicle.motor_thrust_max_n),
                              np.asarray(q_des[0], dtype=float), float(thrust[0]))
