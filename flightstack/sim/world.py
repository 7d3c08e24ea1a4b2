"""One physics world for every vehicle and obstacle of a mission, on simulated time.

The world knows nothing of controllers: it holds the motor commands it was last given (zero-order hold), integrates
the plants at ``mission.plant_dt_s``, moves the obstacles along their scripted motion and keeps the ground truth
that the safety metrics need, the distance of every vehicle-vehicle and vehicle-obstacle pair after every physics
step. The batch simulation (:mod:`flightstack.sim.run`) steps it as fast as the CPU allows; the emulator hosts it
behind MAVLink endpoints and steps it in real time.

Vehicles that share a :class:`~flightstack.config.VehicleConfig` are integrated by one batched
:class:`~flightstack.model.quadrotor.QuadrotorPlant`; every array the world returns is in mission order
(``mission.vehicles``).

Names: vehicle ``k`` of the mission is ``"v<id>"``, an obstacle is its mission name, and a pair is
``"<first>-<second>"`` (``"v0-v1"``, ``"v0-o1"``). Times are mission times in seconds, ``t = 0`` at the start.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack.config import vehicle_name
from flightstack.control.nmpc import Other
from flightstack.model.quadrotor import INPUT_SIZE, STATE_SIZE, QuadrotorPlant, hover_state, hover_thrust_n

if TYPE_CHECKING:
    from flightstack.config import MissionConfig, VehicleConfig

__all__ = ["PAIR_KIND_OBSTACLE", "PAIR_KIND_QUAD", "PairSet", "StepListener", "World"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: ``PairSet.kinds`` of a vehicle-vehicle pair.
PAIR_KIND_QUAD = "quad"
#: ``PairSet.kinds`` of a vehicle-obstacle pair.
PAIR_KIND_OBSTACLE = "obstacle"

#: Called after every physics step with the world time (s) and the pair distances (m), shape (P,).
StepListener = Callable[[float, Array], None]

_STEP_TOLERANCE = 1e-6  # how close a duration must be to a whole number of plant steps (in steps)


@dataclass(frozen=True)
class PairSet:
    """Every vehicle-vehicle and vehicle-obstacle pair of a mission, with its required and contact distances.

    Quadrotor pairs come first (``i < j`` in mission order), then vehicle-obstacle pairs (vehicle-major).

    Attributes
    ----------
    names : tuple of str, length P
        ``"v0-v1"``, ``"v0-o1"``, ...
    kinds : tuple of str, length P
        :data:`PAIR_KIND_QUAD` or :data:`PAIR_KIND_OBSTACLE`.
    first : ndarray of int, shape (P,)
        Index of the vehicle (mission order).
    second : ndarray of int, shape (P,)
        Index of the other vehicle (quad pairs) or of the obstacle (obstacle pairs).
    required_m : ndarray, shape (P,)
        Barrier distance ``d_s + r_i + r_j`` (centre to centre, m): ``safety_distance_quad_m`` between vehicles,
        ``safety_distance_obstacle_m`` to obstacles.
    contact_m : ndarray, shape (P,)
        Contact distance ``r_i + r_j`` (m): the bodies touch below it.
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    first: IntArray
    second: IntArray
    required_m: Array
    contact_m: Array

    def __len__(self) -> int:
        return len(self.names)

    @functools.cached_property
    def quad_mask(self) -> NDArray[np.bool_]:
        """Which pairs are vehicle-vehicle pairs, shape (P,) (do not modify)."""
        return np.array([kind == PAIR_KIND_QUAD for kind in self.kinds], dtype=bool)

    @classmethod
    def for_mission(cls, mission: MissionConfig) -> PairSet:
        """The pairs of a mission.

        Parameters
        ----------
        mission : MissionConfig

        Returns
        -------
        PairSet
        """
        ctrl = mission.controller
        names: list[str] = []
        kinds: list[str] = []
        first: list[int] = []
        second: list[int] = []
        required: list[float] = []
        contact: list[float] = []
        vehicles = mission.vehicles
        for i, a in enumerate(vehicles):
            for j in range(i + 1, len(vehicles)):
                b = vehicles[j]
                radii = a.vehicle.radius_m + b.vehicle.radius_m
                names.append(f"{vehicle_name(a.id)}-{vehicle_name(b.id)}")
                kinds.append(PAIR_KIND_QUAD)
                first.append(i)
                second.append(j)
                required.append(ctrl.safety_distance_quad_m + radii)
                contact.append(radii)
        for i, a in enumerate(vehicles):
            for k, obstacle in enumerate(mission.obstacles):
                radii = a.vehicle.radius_m + obstacle.radius_m
                names.append(f"{vehicle_name(a.id)}-{obstacle.name}")
                kinds.append(PAIR_KIND_OBSTACLE)
                first.append(i)
                second.append(k)
                required.append(ctrl.safety_distance_obstacle_m + radii)
                contact.append(radii)
        return cls(
            names=tuple(names),
            kinds=tuple(kinds),
            first=np.array(first, dtype=np.intp),
            second=np.array(second, dtype=np.intp),
            required_m=np.array(required, dtype=float),
            contact_m=np.array(contact, dtype=float),
        )

    def distances(self, vehicle_pos_enu_m: Array, obstacle_pos_enu_m: Array) -> Array:
        """Centre-to-centre distance of every pair, at one time or at several.

        Parameters
        ----------
        vehicle_pos_enu_m : ndarray, shape (..., n, 3)
            Vehicle positions (ENU, m), mission order.
        obstacle_pos_enu_m : ndarray, shape (..., m, 3)
            Obstacle positions (ENU, m), mission order (leading axes broadcast against the vehicles').

        Returns
        -------
        ndarray, shape (..., P)
            Distances, m.
        """
        vehicles = np.asarray(vehicle_pos_enu_m, dtype=float)
        obstacles = np.asarray(obstacle_pos_enu_m, dtype=float)
        quad_first, quad_second, obstacle_first, obstacle_second, order = self._pair_rows
        diff = vehicles[..., quad_first, :] - vehicles[..., quad_second, :]
        if len(obstacle_first):
            to_obstacles = vehicles[..., obstacle_first, :] - obstacles[..., obstacle_second, :]
            if diff.ndim != to_obstacles.ndim:  # moving obstacles (K, m, 3) against one time's vehicles (n, 3)
                diff = np.broadcast_to(diff, (*to_obstacles.shape[:-2], *diff.shape[-2:]))
            diff = np.concatenate([diff, to_obstacles], axis=-2)
        if order is not None:
            diff = diff[..., order, :]
        return np.sqrt(np.einsum("...i,...i->...", diff, diff))

    @functools.cached_property
    def _pair_rows(self) -> tuple[IntArray, IntArray, IntArray, IntArray, IntArray | None]:
        """The rows each distance subtracts: the vehicle pairs' first and second vehicles, the obstacle pairs'
        vehicles and obstacles, and the permutation from that order (vehicle pairs, then obstacle pairs) to the
        pairs' own (``None`` when they are already in it, as :meth:`for_mission` lists them)."""
        quads = np.flatnonzero(self.quad_mask)
        obstacles = np.flatnonzero(~self.quad_mask)
        grouped = np.concatenate([quads, obstacles])
        order = None if np.array_equal(grouped, np.arange(len(grouped))) else np.argsort(grouped)
        return (self.first[quads], self.second[quads], self.first[obstacles], self.second[obstacles], order)


class World:
    """Every vehicle of a mission in one physics world on simulated time.

    Parameters
    ----------
    mission : MissionConfig
        Vehicles (start, yaw, parameters), obstacles, ``plant_dt_s`` and the safety distances of the pairs.
    initial_states : array_like, shape (n, 13), optional
        Initial rigid-body states in mission order; default at rest at each start with its yaw.
    start_time_s : float
        World time of the initial states, s.

    Notes
    -----
    Until :meth:`set_commands` is called, every motor is commanded (and starts at) its vehicle's hover thrust.
    Commands are clipped to the motor range by the plant.
    """

    def __init__(self, mission: MissionConfig, *, initial_states: ArrayLike | None = None,
                 start_time_s: float = 0.0) -> None:
        self.mission = mission
        self.plant_dt_s = float(mission.plant_dt_s)
        self.n_vehicles = mission.n_vehicles
        self.n_obstacles = len(mission.obstacles)
        self.vehicle_names: tuple[str, ...] = tuple(vehicle_name(e.id) for e in mission.vehicles)
        self.obstacle_names: tuple[str, ...] = tuple(o.name for o in mission.obstacles)
        self.vehicle_radii_m = np.array([e.vehicle.radius_m for e in mission.vehicles], dtype=float)
        self.obstacle_radii_m = np.array([o.radius_m for o in mission.obstacles], dtype=float).reshape(-1)
        self.pairs = PairSet.for_mission(mission)
        self._start_time_s = float(start_time_s)
        self._steps = 0

        if initial_states is None:
            states = np.array([hover_state(e.start_m, e.yaw_rad) for e in mission.vehicles], dtype=float)
        else:
            states = np.array(initial_states, dtype=float)
            if states.shape != (self.n_vehicles, STATE_SIZE):
                raise ValueError(f"initial_states must have shape ({self.n_vehicles}, {STATE_SIZE}), "
                                 f"got {states.shape}")
            if not np.isfinite(states).all():
                raise ValueError("initial_states must be finite")

        # One batched plant per distinct vehicle configuration.
        groups: dict[VehicleConfig, list[int]] = {}
        for index, entry in enumerate(mission.vehicles):
            groups.setdefault(entry.vehicle, []).append(index)
        self._plants: list[tuple[QuadrotorPlant, IntArray]] = [
            (QuadrotorPlant(vehicle, states[indices]), np.array(indices, dtype=np.intp))
            for vehicle, indices in groups.items()
        ]
        self._commands_n = np.array([[hover_thrust_n(e.vehicle)] * INPUT_SIZE for e in mission.vehicles],
                                    dtype=float)

        # Static obstacles never move: their positions are computed once.
        self._moving = np.array([o.motion.kind != "static" for o in mission.obstacles], dtype=bool)
        self._static_pos_m = np.array([o.position_at(0.0) for o in mission.obstacles], dtype=float).reshape(-1, 3)
        self._listeners: list[StepListener] = []
        self._distances_m = self.pairs.distances(self.vehicle_states()[:, 0:3], self.obstacle_positions())

    # ------------------------------------------------------------------ time
    @property
    def time_s(self) -> float:
        """Current world time, s (counted in whole plant steps, so it does not drift)."""
        return self._start_time_s + self._steps * self.plant_dt_s

    @property
    def step_count(self) -> int:
        """Physics steps taken so far."""
        return self._steps

    # ------------------------------------------------------------------ vehicles
    def vehicle_states(self) -> Array:
        """Rigid-body states ``[p, v, q, omega]`` of every vehicle (ENU/FLU, SI), shape (n, 13), a copy."""
        out = np.empty((self.n_vehicles, STATE_SIZE))
        for plant, indices in self._plants:
            out[indices] = plant.state
        return out

    def set_vehicle_states(self, states: ArrayLike, which: ArrayLike | None = None) -> None:
        """Overwrite rigid-body states, e.g. for the emulator's ground contact.

        Parameters
        ----------
        states : array_like, shape (n, 13)
            New states in mission order (rows not selected by ``which`` are ignored).
        which : array_like of bool, shape (n,), optional
            Vehicles to overwrite (default all).
        """
        new = np.asarray(states, dtype=float).reshape(self.n_vehicles, STATE_SIZE)
        mask = np.ones(self.n_vehicles, dtype=bool) if which is None else np.asarray(which, dtype=bool)
        for plant, indices in self._plants:
            sel = mask[indices]
            if np.any(sel):
                plant.state[sel] = new[indices[sel]]

    def motor_thrusts(self) -> Array:
        """Thrusts the motors produce now (after the motor lag), N, shape (n, 4)."""
        out = np.empty((self.n_vehicles, INPUT_SIZE))
        for plant, indices in self._plants:
            out[indices] = plant.thrusts_n
        return out

    def vehicle_accelerations(self) -> Array:
        """Linear accelerations of every vehicle (ENU, m/s^2), shape (n, 3)."""
        out = np.empty((self.n_vehicles, 3))
        for plant, indices in self._plants:
            out[indices] = plant.acceleration_enu_m_s2()
        return out

    def commands(self) -> Array:
        """The motor commands currently held, N, shape (n, 4), a copy."""
        return self._commands_n.copy()

    def set_commands(self, thrusts_n: ArrayLike) -> None:
        """Set the motor thrust commands, held until the next call (zero-order hold).

        Parameters
        ----------
        thrusts_n : array_like, shape (n, 4)
            Commanded thrust of each motor (PX4 quad-X order), N, mission order. Out-of-range values are clipped
            by the plant; non-finite ones become the minimum thrust.
        """
        cmd = np.array(thrusts_n, dtype=float)
        if cmd.shape != (self.n_vehicles, INPUT_SIZE):
            raise ValueError(f"thrusts_n must have shape ({self.n_vehicles}, {INPUT_SIZE}), got {cmd.shape}")
        self._commands_n = cmd

    def set_vehicle_command(self, vehicle_index: int, thrusts_n: ArrayLike) -> None:
        """Set one vehicle's motor commands (the emulator receives them one vehicle at a time).

        Parameters
        ----------
        vehicle_index : int
            Index in mission order.
        thrusts_n : array_like, shape (4,)
            Commanded thrusts, N.
        """
        cmd = np.array(thrusts_n, dtype=float).reshape(INPUT_SIZE)
        self._commands_n[vehicle_index] = cmd

    # ------------------------------------------------------------------ obstacles
    def obstacle_positions(self, t_s: float | None = None) -> Array:
        """Obstacle positions (ENU, m), shape (m, 3), at ``t_s`` (default: now)."""
        t = self.time_s if t_s is None else float(t_s)
        pos = self._static_pos_m.copy()
        for k in np.flatnonzero(self._moving):
            pos[k] = self.mission.obstacles[k].position_at(t)
        return pos

    def obstacle_states(self, t_s: float | None = None) -> tuple[Array, Array, Array]:
        """Obstacle positions, velocities and radii at ``t_s`` (default: now).

        Parameters
        ----------
        t_s : float, optional
            World time, s.

        Returns
        -------
        pos_enu_m : ndarray, shape (m, 3)
        vel_enu_m_s : ndarray, shape (m, 3)
        radii_m : ndarray, shape (m,)
        """
        t = self.time_s if t_s is None else float(t_s)
        vel = np.zeros((self.n_obstacles, 3))
        for k in np.flatnonzero(self._moving):
            vel[k] = self.mission.obstacles[k].velocity_at(t)
        return self.obstacle_positions(t), vel, self.obstacle_radii_m.copy()

    # ------------------------------------------------------------------ ground truth
    def pair_distances(self) -> Array:
        """Distance of every pair of :attr:`pairs` now, m, shape (P,), a copy."""
        return self._distances_m.copy()

    def add_step_listener(self, listener: StepListener) -> None:
        """Call ``listener(t_s, distances_m)`` after every physics step (e.g. a safety monitor's ``update``).

        Parameters
        ----------
        listener : callable
            Receives the world time (s) and the pair distances (m), shape (P,) (do not keep the array: copy it).
        """
        self._listeners.append(listener)

    def remove_step_listener(self, listener: StepListener) -> None:
        """Stop calling ``listener``."""
        self._listeners.remove(listener)

    def others_for(self, vehicle_index: int) -> list[Other]:
        """Every other vehicle and every obstacle, true states now, as the controller of one vehicle sees them.

        Parameters
        ----------
        vehicle_index : int
            The ego vehicle (mission order).

        Returns
        -------
        list of Other
            Other vehicles first (mission order, ``is_quadrotor=True``), then obstacles; ``ident`` is the vehicle's
            or obstacle's name. The controller applies its detection ranges itself.
        """
        states = self.vehicle_states()
        others = [
            Other(pos_enu_m=states[j, 0:3].copy(), vel_enu_m_s=states[j, 3:6].copy(),
                  radius_m=float(self.vehicle_radii_m[j]), is_quadrotor=True, ident=self.vehicle_names[j])
            for j in range(self.n_vehicles) if j != vehicle_index
        ]
        pos, vel, radii = self.obstacle_states()
        others.extend(
            Other(pos_enu_m=pos[k], vel_enu_m_s=vel[k], radius_m=float(radii[k]), is_quadrotor=False,
                  ident=self.obstacle_names[k])
            for k in range(self.n_obstacles)
        )
        return others

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        """Advance by one plant step ``plant_dt_s`` under the held commands, then notify the listeners."""
        for plant, indices in self._plants:
            plant.step(self._commands_n[indices], self.plant_dt_s)
        self._steps += 1
        self._distances_m = self.pairs.distances(self.vehicle_states()[:, 0:3], self.obstacle_positions())
        if self._listeners:
            t = self.time_s
            for listener in self._listeners:
                listener(t, self._distances_m)

    def steps_for(self, duration_s: float) -> int:
        """Number of plant steps in ``duration_s``, which must be a whole number of them.

        Raises
        ------
        ValueError
            If ``duration_s`` is negative, not finite or not a whole number of plant steps.
        """
        ratio = float(duration_s) / self.plant_dt_s
        if not math.isfinite(ratio) or ratio < -_STEP_TOLERANCE or abs(ratio - round(ratio)) > _STEP_TOLERANCE:
            raise ValueError(f"duration_s = {duration_s!r} is not a whole number of plant steps of "
                             f"{self.plant_dt_s:g} s")
        return max(0, round(ratio))

    def advance(self, duration_s: float) -> None:
        """Advance by ``duration_s`` (a whole number of plant steps) under the held commands.

        Parameters
        ----------
        duration_s : float
            Simulated time, s.
        """
        for _ in range(self.steps_for(duration_s)):
            self.step()

    def advance_to(self, t_s: float) -> int:
        """Advance to the last plant step at or before ``t_s`` (for a real-time host); returns the steps taken.

        Parameters
        ----------
        t_s : float
            Target world time, s.

        Returns
        -------
        int
            Number of physics steps taken (0 if ``t_s`` is not ahead of :attr:`time_s` by a step).
        """
        target = math.floor((float(t_s) - self._start_time_s) / self.plant_dt_s + _STEP_TOLERANCE)
        n = max(0, target - self._steps)
        for _ in range(n):
            self.step()
        return n

