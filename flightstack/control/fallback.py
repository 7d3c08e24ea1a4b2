"""Braking fallback: a geometric attitude controller that stops the vehicle when the NMPC cannot be trusted.

It needs nothing but the state estimate and the vehicle parameters, so it also covers a failed or non-finite
solve. It commands a deceleration ``a = -k_v v`` plus a push away from nearby hazards (horizontal part limited to
``BRAKING_FRACTION_G`` of g, vertical part to the same, so that stopping a fall always has priority over stopping
sideways) while holding heading, turns that into an attitude and collective thrust by differential flatness, and
tracks the attitude with the SO(3) controller of Lee et al. (2010), mixed into motor thrusts by the inverse
allocation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.model.flatness import attitude_and_thrust
from flightstack.model.quadrotor import GRAVITY_M_S2, allocation_matrix

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, VehicleConfig

Array = NDArray[np.float64]

#: Largest braking deceleration, horizontal and vertical separately, as a fraction of g.
BRAKING_FRACTION_G = 0.5
#: Hazards closer than this beyond their required distance push the braking vehicle away (m).
HAZARD_BUFFER_M = 0.5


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
        The controller settings (kept for the interface; the braking limit is ``BRAKING_FRACTION_G``).
    k_vel_1_s, k_att_1_s2, k_rate_1_s : float
        Velocity gain (1/s) and attitude/rate gains (normalized by inertia).
    """

    def __init__(self, vehicle: VehicleConfig, controller: ControllerConfig, *, k_vel_1_s: float = 1.5,
                 k_att_1_s2: float = 150.0, k_rate_1_s: float = 25.0) -> None:
        self.vehicle = vehicle
        self.a_max = BRAKING_FRACTION_G * GRAVITY_M_S2
        self.k_vel = k_vel_1_s
        self.k_att = k_att_1_s2
        self.k_rate = k_rate_1_s
        self._inertia = np.asarray(vehicle.inertia_kg_m2, dtype=float)
        self._alloc_inv = np.linalg.inv(allocation_matrix(vehicle))

    def thrusts(self, state: Array, floor_z_m: float | None = None,
                hazards: tuple[Array, Array] | None = None) -> Array:
        """Motor thrusts (N), shape (4,), that brake the vehicle in state ``state`` (13,); see :meth:`command`."""
        return self.command(state, floor_z_m, hazards).thrusts_n

    def command(self, state: Array, floor_z_m: float | None = None,
                hazards: tuple[Array, Array] | None = None) -> BrakingCommand:
        """The braking command for the vehicle in state ``state`` (13,).

        Below ``floor_z_m`` (ENU z, m) it also climbs back to it. ``hazards`` (positions (M, 3) ENU m, required
        distances (M,) m) are the entities in the barrier constraints: closer than ``HAZARD_BUFFER_M`` beyond their
        required distance, each pushes the vehicle straight away from it.
        """
        x = np.nan_to_num(np.asarray(state, dtype=float))
        v = x[3:6]
        q = x[6:10]
        q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-6 else np.array([1.0, 0, 0, 0])
        omega = x[10:13]
        acc = -self.k_vel * v
        if floor_z_m is not None and x[2] < floor_z_m:
            acc[2] += self.k_vel * self.k_vel * (floor_z_m - x[2])
        if hazards is not None and len(hazards[0]):
            away = x[0:3] - np.asarray(hazards[0], dtype=float)
            dist = np.maximum(np.linalg.norm(away, axis=1), 1e-6)
            push = np.clip(np.asarray(hazards[1]) + HAZARD_BUFFER_M - dist, 0.0, None) / HAZARD_BUFFER_M
            acc += self.a_max * (push[:, None] * away / dist[:, None]).sum(axis=0)
        horizontal = np.linalg.norm(acc[0:2])
        if horizontal > self.a_max:
            acc[0:2] *= self.a_max / horizontal
        acc[2] = np.clip(acc[2], -self.a_max, self.a_max)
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
