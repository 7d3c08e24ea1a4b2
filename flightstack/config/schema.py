"""The configuration sections: vehicle, reference, arena, obstacles and the mission (with its controller section
from :mod:`flightstack.config.controller`), frozen and validated when built."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack.config.controller import (
    DETECTION_RANGE_KEYS,
    ControllerConfig,
    auto_detection_ranges,
)
from flightstack.config.rules import (
    _FINITE,
    _NON_NEGATIVE,
    _POINT,
    _POSITIVE,
    _RATIO_TOLERANCE,
    _TEXT,
    ConfigError,
    _Items,
    _Number,
    _OptionalPath,
    _rule,
    _Section,
    _Text,
    _Validated,
    _Vector,
    _Waypoints,
)

#: Allowed ``obstacles[i].motion.kind`` values.
MOTION_KINDS = ("static", "constant_velocity", "waypoints")
#: Allowed ``reference.kind`` values.
REFERENCE_KINDS = ("minimum_jerk",)

_GRAVITY_M_S2 = 9.81  # the same value as flightstack.model.quadrotor (which imports this module)


# --------------------------------------------------------------------------------------------------------------------
# The configuration dataclasses








@dataclass(frozen=True)
class ReferenceConfig(_Validated):
    """The reference trajectory every vehicle tracks.

    Attributes
    ----------
    kind : str
        ``'minimum_jerk'`` (straight minimum-jerk legs, the only kind for now).
    legs : int
        Number of one-way traversals, >= 1: 1 is start -> goal, 2 is start -> goal -> start, 10 is five back-and-forth
        motions.
    hover_s : float
        Hover at each end before the next leg, s.
    start_delay_s : float
        Hold the start position this long before the first leg, s.
    peak_speed_m_s : float or None
        Peak speed of each leg, m/s; ``None`` means the controller's ``v_max_m_s`` (see
        :attr:`MissionConfig.peak_speed_m_s`).
    """

    kind: str = field(default='minimum_jerk', metadata=_rule(_Text(REFERENCE_KINDS)))
    legs: int = field(default=1, metadata=_rule(_Number(integer=True, ge=1)))
    hover_s: float = field(default=2.0, metadata=_rule(_NON_NEGATIVE))
    start_delay_s: float = field(default=0.0, metadata=_rule(_NON_NEGATIVE))
    peak_speed_m_s: float | None = field(default=None, metadata=_rule(_Number(gt=0.0, none_ok=True)))


@dataclass(frozen=True)
class ArenaConfig(_Validated):
    """Axis-aligned box (ENU, m) that every start and goal must lie in.

    Attributes
    ----------
    min_m, max_m : tuple of 3 float
        Lower and upper corners; ``min_m < max_m`` on every axis.
    """

    min_m: tuple[float, float, float] = field(metadata=_rule(_POINT))
    max_m: tuple[float, float, float] = field(metadata=_rule(_POINT))

    def _check(self) -> None:
        for axis, (low, high) in enumerate(zip(self.min_m, self.max_m, strict=True)):
            if high <= low:
                raise ConfigError(f"max_m[{axis}] is not above min_m[{axis}]", key_path="max_m", value=self.max_m,
                                  allowed=f"max_m > min_m = {self.min_m} on every axis")

    def contains(self, point_m: Sequence[float]) -> bool:
        """Whether ``point_m`` (ENU, m) lies in the box, boundary included."""
        return all(low <= p <= high for low, p, high in zip(self.min_m, point_m, self.max_m, strict=True))


@dataclass(frozen=True)
class ObstacleMotion(_Validated):
    """How an obstacle moves (it does not react to the vehicles).

    Attributes
    ----------
    kind : str
        ``'static'``, ``'constant_velocity'`` or ``'waypoints'``.
    velocity_m_s : tuple of 3 float
        Velocity (ENU, m/s) of a ``constant_velocity`` obstacle; zero for the other kinds.
    waypoints : tuple of (float, tuple of 3 float)
        ``(t_s, position_m)`` pairs of a ``waypoints`` obstacle, ``t_s`` strictly increasing, at least one; empty
        for the other kinds. The obstacle moves linearly between them and holds the first and the last.
    """

    kind: str = field(default='static', metadata=_rule(_Text(MOTION_KINDS)))
    velocity_m_s: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata=_rule(_POINT))
    waypoints: tuple[tuple[float, tuple[float, float, float]], ...] = field(default=(), metadata=_rule(_Waypoints()))

    def _check(self) -> None:
        if self.kind != "constant_velocity" and any(self.velocity_m_s):
            raise ConfigError(f"velocity_m_s is not used by motion kind {self.kind!r}", key_path="velocity_m_s",
                              value=self.velocity_m_s, allowed="leave it out, or set kind: constant_velocity")
        if self.kind != "waypoints" and self.waypoints:
            raise ConfigError(f"waypoints are not used by motion kind {self.kind!r}", key_path="waypoints",
                              value=self.waypoints, allowed="leave them out, or set kind: waypoints")
        if self.kind == "waypoints" and not self.waypoints:
            raise ConfigError("motion kind 'waypoints' needs at least one waypoint", key_path="waypoints",
                              value=self.waypoints, allowed=_Waypoints().describe())


@dataclass(frozen=True)
class ObstacleConfig(_Validated):
    """A spherical obstacle.

    Attributes
    ----------
    name : str
        Unique within the mission.
    position_m : tuple of 3 float
        Position at ``t = 0`` (ENU, m). A ``waypoints`` obstacle may leave it out (pass ``None``): it is then its
        first waypoint's position, and if given it must be that position.
    radius_m : float
        Radius, m, > 0.
    motion : ObstacleMotion
        How it moves; static by default.
    """

    name: str = field(metadata=_rule(_TEXT))
    position_m: tuple[float, float, float] = field(metadata=_rule(_Vector(3, none_ok=True), omittable=True))
    radius_m: float = field(metadata=_rule(_POSITIVE))
    motion: ObstacleMotion = field(default_factory=ObstacleMotion, metadata=_rule(_Section(ObstacleMotion)))

    def _check(self) -> None:
        waypoints = self.motion.waypoints
        if self.position_m is None:
            if not waypoints:
                raise ConfigError("missing required key", key_path="position_m",
                                  allowed="add position_m: [x, y, z] in m (only obstacles with motion kind "
                                          "'waypoints' may leave it out)")
            object.__setattr__(self, "position_m", waypoints[0][1])
        elif waypoints and max(abs(a - b) for a, b in zip(self.position_m, waypoints[0][1], strict=True)) > 1e-9:
            raise ConfigError("position_m differs from the first waypoint's position", key_path="position_m",
                              value=self.position_m,
                              allowed=f"{waypoints[0][1]} (the obstacle holds its first waypoint until its time), "
                                      "or leave position_m out")

    @cached_property
    def _waypoint_arrays(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        times = np.array([t for t, _ in self.motion.waypoints], dtype=float)
        points = np.array([p for _, p in self.motion.waypoints], dtype=float).reshape(-1, 3)
        return times, points

    def position_at(self, t_s: float) -> NDArray[np.float64]:
        """Position (ENU, m) at mission time ``t_s`` (s).

        Static: ``position_m``; constant velocity: ``position_m + velocity_m_s t_s``; waypoints: linear
        interpolation, holding the first waypoint before its time and the last one after.

        Returns
        -------
        ndarray, shape (3,)
            A new array.
        """
        if self.motion.kind == "constant_velocity":
            return np.asarray(self.position_m, dtype=float) + np.asarray(self.motion.velocity_m_s) * float(t_s)
        if self.motion.kind == "waypoints":
            times, points = self._waypoint_arrays
            return np.array([np.interp(t_s, times, points[:, axis]) for axis in range(3)])
        return np.array(self.position_m, dtype=float)

    def velocity_at(self, t_s: float) -> NDArray[np.float64]:
        """Velocity (ENU, m/s) at mission time ``t_s`` (s), the derivative of :meth:`position_at`.

        Zero for a static obstacle and outside the waypoints' time span; at a waypoint's time, the velocity of the
        segment that starts there.
        """
        if self.motion.kind == "constant_velocity":
            return np.array(self.motion.velocity_m_s, dtype=float)
        if self.motion.kind == "waypoints":
            times, points = self._waypoint_arrays
            k = int(np.searchsorted(times, t_s, side="right")) - 1
            if 0 <= k < len(times) - 1:
                return (points[k + 1] - points[k]) / (times[k + 1] - times[k])
        return np.zeros(3)


@dataclass(frozen=True)
class VehicleConfig(_Validated):
    """Physical parameters of one quadrotor (X configuration, FLU body frame, SI units).

    Attributes
    ----------
    name : str
        Name of the airframe.
    mass_kg : float
        Take-off mass, kg.
    inertia_kg_m2 : tuple of 3 float
        Diagonal of the inertia matrix about the FLU body axes, kg m^2.
    arm_length_m : float
        Centre to motor axis, m.
    motor_thrust_min_n, motor_thrust_max_n : float
        Thrust limits of each motor, N (``0 <= min < max``); four motors at full thrust must lift the vehicle.
    yaw_torque_coefficient_m : float
        Yaw reaction torque per newton of thrust, m.
    motor_time_constant_s : float
        First-order motor lag, s (0: instantaneous).
    radius_m : float
        Radius of the sphere that contains the vehicle (the ``r_q`` of the barrier), m.
    max_body_rate_rad_s : float
        Body rate limit, rad/s.
    thrust_model_factor : float
        PX4 ``THR_MDL_FAC`` of the ESC/propeller thrust curve, in [0, 1].
    max_tilt_rad : float
        Tilt limit, rad, in (0, pi/2).
    source : Path or None
        The file it was loaded from.
    """

    name: str = field(metadata=_rule(_TEXT))
    mass_kg: float = field(metadata=_rule(_POSITIVE))
    inertia_kg_m2: tuple[float, float, float] = field(metadata=_rule(_Vector(3, _POSITIVE)))
    arm_length_m: float = field(metadata=_rule(_POSITIVE))
    motor_thrust_min_n: float = field(metadata=_rule(_NON_NEGATIVE))
    motor_thrust_max_n: float = field(metadata=_rule(_POSITIVE))
    yaw_torque_coefficient_m: float = field(metadata=_rule(_POSITIVE))
    motor_time_constant_s: float = field(metadata=_rule(_NON_NEGATIVE))
    radius_m: float = field(metadata=_rule(_POSITIVE))
    max_body_rate_rad_s: float = field(metadata=_rule(_POSITIVE))
    thrust_model_factor: float = field(metadata=_rule(_Number(ge=0.0, le=1.0)))
    max_tilt_rad: float = field(default=0.7, metadata=_rule(_Number(gt=0.0, lt=math.pi / 2.0)))
    source: Path | None = field(default=None, metadata=_rule(_OptionalPath(), yaml_key=False))

    def _check(self) -> None:
        if self.motor_thrust_max_n <= self.motor_thrust_min_n:
            raise ConfigError("motor_thrust_max_n is not above motor_thrust_min_n", key_path="motor_thrust_max_n",
                              value=self.motor_thrust_max_n,
                              allowed=f"a thrust > motor_thrust_min_n = {self.motor_thrust_min_n:g} N")
        weight_n = self.mass_kg * _GRAVITY_M_S2
        if 4.0 * self.motor_thrust_max_n <= weight_n:
            raise ConfigError(
                f"the vehicle cannot hover: four motors give at most {4.0 * self.motor_thrust_max_n:g} N, its weight "
                f"is {self.mass_kg:g} kg x {_GRAVITY_M_S2} m/s^2 = {weight_n:g} N", key_path="motor_thrust_max_n",
                value=self.motor_thrust_max_n,
                allowed=f"motor_thrust_max_n > mass_kg g / 4 = {weight_n / 4.0:.4g} N (or a smaller mass_kg)")


def vehicle_name(vehicle_id: int) -> str:
    """Name of a mission's vehicle in pair names, logs, events and ``Other.ident``: ``'v<id>'``."""
    return f"v{vehicle_id}"


@dataclass(frozen=True, kw_only=True)
class VehicleEntry(_Validated):
    """One vehicle of a mission.

    Attributes
    ----------
    id : int
        Vehicle id, >= 0, unique within the mission.
    start_m, goal_m : tuple of 3 float
        Start and goal positions (ENU, m).
    yaw_rad : float
        Heading (ENU, about +z), rad.
    vehicle : VehicleConfig
        Its physical parameters.
    """

    id: int = field(metadata=_rule(_Number(integer=True, ge=0)))
    start_m: tuple[float, float, float] = field(metadata=_rule(_POINT))
    goal_m: tuple[float, float, float] = field(metadata=_rule(_POINT))
    yaw_rad: float = field(default=0.0, metadata=_rule(_FINITE))
    vehicle: VehicleConfig = field(metadata=_rule(_Section(VehicleConfig), yaml_key=False))


_TEAM = _Items(VehicleEntry, min_items=1, extra_keys=("vehicle_file",))


@dataclass(frozen=True, kw_only=True)
class MissionConfig(_Validated):
    """A mission: the team, its goals, the obstacles and the controller settings.

    Attributes
    ----------
    name : str
        Mission name.
    source : Path or None
        The file it was loaded from.
    duration_s : float
        Time limit, s.
    goal_tolerance_m : float
        Distance to the goal that counts as reached, m.
    plant_dt_s : float
        Step of the simulated plant, s; at most the controller's ``dt_s`` and dividing the control period
        ``1 / rate_hz`` into a whole number of steps (:attr:`plant_steps_per_control`).
    arena : ArenaConfig
        Box that every start and goal lies in.
    controller : ControllerConfig
        NMPC settings; ``auto`` detection ranges are resolved for this mission's vehicles and obstacles.
    reference : ReferenceConfig
        Reference trajectory settings.
    vehicles : tuple of VehicleEntry
        At least one.
    obstacles : tuple of ObstacleConfig
        Possibly none.
    """

    name: str = field(metadata=_rule(_TEXT))
    source: Path | None = field(default=None, metadata=_rule(_OptionalPath(), yaml_key=False))
    duration_s: float = field(metadata=_rule(_POSITIVE))
    goal_tolerance_m: float = field(default=0.3, metadata=_rule(_POSITIVE))
    plant_dt_s: float = field(default=0.001, metadata=_rule(_POSITIVE))
    arena: ArenaConfig = field(metadata=_rule(_Section(ArenaConfig)))
    controller: ControllerConfig = field(default_factory=ControllerConfig, metadata=_rule(_Section(ControllerConfig)))
    reference: ReferenceConfig = field(default_factory=ReferenceConfig, metadata=_rule(_Section(ReferenceConfig)))
    vehicles: tuple[VehicleEntry, ...] = field(metadata=_rule(_TEAM))
    obstacles: tuple[ObstacleConfig, ...] = field(default=(), metadata=_rule(_Items(ObstacleConfig)))

    @property
    def n_vehicles(self) -> int:
        """Number of vehicles."""
        return len(self.vehicles)

    def vehicle_by_id(self, id: int) -> VehicleEntry:
        """The vehicle entry with this id.

        Parameters
        ----------
        id : int
            Vehicle id.

        Returns
        -------
        VehicleEntry

        Raises
        ------
        KeyError
            If no vehicle has this id.
        """
        for entry in self.vehicles:
            if entry.id == id:
                return entry
        raise KeyError(f"mission {self.name!r} has no vehicle with id {id!r}; ids: {[e.id for e in self.vehicles]}")

    @property
    def peak_speed_m_s(self) -> float:
        """Peak speed of the reference legs: ``reference.peak_speed_m_s``, or ``controller.v_max_m_s`` if unset."""
        peak = self.reference.peak_speed_m_s
        return self.controller.v_max_m_s if peak is None else peak

    @property
    def plant_steps_per_control(self) -> int:
        """Plant steps per control period, ``1 / (controller.rate_hz * plant_dt_s)``."""
        return round(1.0 / (self.controller.rate_hz * self.plant_dt_s))

    @property
    def max_vehicle_radius_m(self) -> float:
        """Largest vehicle radius, m."""
        return max(entry.vehicle.radius_m for entry in self.vehicles)

    @property
    def max_obstacle_radius_m(self) -> float:
        """Largest obstacle radius, m (0 without obstacles)."""
        return max((obstacle.radius_m for obstacle in self.obstacles), default=0.0)

    @property
    def max_obstacle_speed_m_s(self) -> float:
        """Largest speed any scripted obstacle reaches, m/s (0 when all are static)."""
        speeds = [0.0]
        for obstacle in self.obstacles:
            motion = obstacle.motion
            if motion.kind == "constant_velocity":
                speeds.append(float(np.linalg.norm(motion.velocity_m_s)))
            for (t0, p0), (t1, p1) in zip(motion.waypoints, motion.waypoints[1:], strict=False):
                speeds.append(float(np.linalg.norm(np.subtract(p1, p0))) / (t1 - t0))
        return max(speeds)

    def _check(self) -> None:
        self._check_timing()
        self._check_names()
        for i, entry in enumerate(self.vehicles):
            for key in ("start_m", "goal_m"):
                self._check_point(f"vehicles[{i}].{key}", getattr(entry, key), entry.vehicle.radius_m)
        d_s = self.controller.safety_distance_quad_m
        for key in ("start_m", "goal_m"):
            for j, b in enumerate(self.vehicles):
                for i, a in enumerate(self.vehicles[:j]):
                    need = d_s + a.vehicle.radius_m + b.vehicle.radius_m
                    gap = math.dist(getattr(a, key), getattr(b, key))
                    if gap < need:
                        raise ConfigError(
                            f"{gap:.3g} m from vehicles[{i}].{key} (id {a.id})", key_path=f"vehicles[{j}].{key}",
                            value=getattr(b, key),
                            allowed=f"at least {need:.3g} m = controller.safety_distance_quad_m {d_s:g} + radii "
                                    f"{a.vehicle.radius_m:g} + {b.vehicle.radius_m:g}")

    def _check_timing(self) -> None:
        controller = self.controller
        if self.plant_dt_s > controller.dt_s:
            raise ConfigError("plant step longer than the controller's step", key_path="plant_dt_s",
                              value=self.plant_dt_s, allowed=f"plant_dt_s <= controller.dt_s = {controller.dt_s:g} s")
        ratio = 1.0 / (controller.rate_hz * self.plant_dt_s)
        if round(ratio) < 1 or abs(ratio - round(ratio)) > _RATIO_TOLERANCE:
            raise ConfigError("the control period is not a whole number of plant steps", key_path="plant_dt_s",
                              value=self.plant_dt_s,
                              allowed=f"a step that divides 1 / controller.rate_hz = {1.0 / controller.rate_hz:g} s "
                                      f"(the ratio is {ratio:.9g})")
        peak = self.reference.peak_speed_m_s
        if peak is not None and peak > controller.v_max_m_s:
            raise ConfigError("reference faster than the controller's speed limit",
                              key_path="reference.peak_speed_m_s", value=peak,
                              allowed=f"at most controller.v_max_m_s = {controller.v_max_m_s:g} m/s, or null for "
                                      "v_max_m_s")

    def _check_names(self) -> None:
        for what, items, key in (("vehicles", self.vehicles, "id"), ("obstacles", self.obstacles, "name")):
            first: dict[Any, int] = {}
            for i, item in enumerate(items):
                value = getattr(item, key)
                if value in first:
                    raise ConfigError(f"duplicate {key} (also {what}[{first[value]}])", key_path=f"{what}[{i}].{key}",
                                      value=value, allowed=f"each {key} at most once in the mission")
                first[value] = i

    def _check_point(self, path: str, point_m: tuple[float, float, float], radius_m: float) -> None:
        if not self.arena.contains(point_m):
            raise ConfigError("outside the arena", key_path=path, value=point_m,
                              allowed=f"a point between arena.min_m {self.arena.min_m} and arena.max_m "
                                      f"{self.arena.max_m}")
        d_so = self.controller.safety_distance_obstacle_m
        for k, obstacle in enumerate(self.obstacles):
            need = obstacle.radius_m + radius_m + d_so
            gap = math.dist(point_m, obstacle.position_m)
            if gap < need:
                raise ConfigError(
                    f"inside obstacle {obstacle.name!r} (obstacles[{k}]): {gap:.3g} m from its centre", key_path=path,
                    value=point_m, allowed=f"at least {need:.3g} m = radius {obstacle.radius_m:g} + vehicle radius "
                                           f"{radius_m:g} + controller.safety_distance_obstacle_m {d_so:g}")


# --------------------------------------------------------------------------------------------------------------------
# Detection ranges






def _resolve_auto(mission: MissionConfig) -> MissionConfig:
    controller = mission.controller
    specs = {key: getattr(controller, key.removesuffix("_m") + "_spec") for key in DETECTION_RANGE_KEYS}
    if "auto" not in specs.values():
        return mission
    ranges = auto_detection_ranges(controller, max_vehicle_radius_m=mission.max_vehicle_radius_m,
                                   max_obstacle_radius_m=mission.max_obstacle_radius_m,
                                   max_obstacle_speed_m_s=mission.max_obstacle_speed_m_s)
    changes = {key: range_m for (key, spec), range_m in zip(specs.items(), ranges, strict=True) if spec == "auto"}
    return dataclasses.replace(mission, controller=dataclasses.replace(controller, **changes))
