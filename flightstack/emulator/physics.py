"""The emulator's physics: the batch simulator's :class:`~flightstack.sim.world.World` plus a floor.

The world integrates every vehicle's rigid body and motors (the same plant as ``flightstack sim``) and keeps the
pair distances for the safety monitor. It has no ground, so the emulator adds a simple contact model after each
step: a vehicle at or below the floor height rests on it (height clamped, velocity, tilt and body rates removed,
heading kept) until its thrust lifts it off. Touch-downs faster than :data:`HARD_LANDING_M_S` are recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.sim.world import World

Array = NDArray[np.float64]

#: Touch-down speed above which an impact is recorded as a hard landing, m/s.
HARD_LANDING_M_S = 1.0


@dataclass(frozen=True)
class GroundImpact:
    """A touch-down.

    Attributes
    ----------
    t_s : float
        World time, s.
    vehicle : str
        Vehicle name.
    speed_m_s : float
        Descent speed at contact, m/s.
    tilt_rad : float
        Tilt at contact, rad.
    """

    t_s: float
    vehicle: str
    speed_m_s: float
    tilt_rad: float


def level_keep_yaw(q_wxyz: Array) -> Array:
    """The level attitude with the same heading as ``q_wxyz`` (FLU -> ENU), shape (4,)."""
    yaw = float(frames.quat_to_euler(q_wxyz)[2])
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def ground_states(world_mission_starts_m: Array, yaws_rad: Array, floor_z_m: float) -> Array:
    """At-rest states on the floor below each start position, shape (n, 13)."""
    n = len(world_mission_starts_m)
    states = np.zeros((n, 13))
    states[:, 0:2] = np.asarray(world_mission_starts_m, dtype=float)[:, 0:2]
    states[:, 2] = floor_z_m
    states[:, 6] = np.cos(np.asarray(yaws_rad) / 2.0)
    states[:, 9] = np.sin(np.asarray(yaws_rad) / 2.0)
    return states


class GroundedWorld:
    """A :class:`World` with a floor at ``floor_z_m``.

    Parameters
    ----------
    world : World
        The physics world (its vehicles should start on the floor).
    floor_z_m : float
        Floor height (ENU z), m.
    """

    def __init__(self, world: World, floor_z_m: float = 0.0) -> None:
        self.world = world
        self.floor_z_m = float(floor_z_m)
        self.states = world.vehicle_states()
        self.on_ground = self.states[:, 2] <= self.floor_z_m + 1e-9
        self.acc_enu_m_s2 = np.zeros((world.n_vehicles, 3))
        self.impacts: list[GroundImpact] = []

    def step(self) -> None:
        """One physics step of the world, then the floor contact; updates :attr:`states` and :attr:`on_ground`."""
        world = self.world
        previous_vel = self.states[:, 3:6]
        world.step()
        states = world.vehicle_states()
        below = states[:, 2] <= self.floor_z_m
        if np.any(below):
            for i in np.flatnonzero(below):
                if not self.on_ground[i]:
                    speed = -float(states[i, 5])
                    tilt = math.acos(float(np.clip(frames.quat_to_rotmat(states[i, 6:10])[2, 2], -1.0, 1.0)))
                    if speed > HARD_LANDING_M_S:
                        self.impacts.append(GroundImpact(world.time_s, world.vehicle_names[i], speed, tilt))
                states[i, 2] = self.floor_z_m
                states[i, 3:6] = 0.0
                states[i, 6:10] = level_keep_yaw(states[i, 6:10])
                states[i, 10:13] = 0.0
            world.set_vehicle_states(states, below)
        self.acc_enu_m_s2 = (states[:, 3:6] - previous_vel) / world.plant_dt_s
        self.states = states
        self.on_ground = below
