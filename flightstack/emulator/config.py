"""How one emulator is set up: :class:`EmulatorConfig` (its sockets, clock, sensors and faults) and
:func:`line_mission`, the mission of ``flightstack emulate --count N`` (vehicles on the floor on a line)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from flightstack.comms.mavlink import PORT_API_LOCAL, PORT_API_REMOTE, PORT_GCS, PORT_GCS_LOCAL, PORT_MOCAP
from flightstack.config import ArenaConfig, ConfigError, MissionConfig, VehicleConfig, VehicleEntry
from flightstack.emulator.mocap import MocapConfig
from flightstack.emulator.status import GlobalOrigin
from flightstack.emulator.telemetry import ImuNoise
from flightstack.faults.spec import FaultSpec, check_faults

__all__ = ["COUNT_SPACING_M", "EmulatorConfig", "line_mission"]

#: Spacing of the vehicles of ``flightstack emulate --count N``, m.
COUNT_SPACING_M = 1.5


@dataclass(frozen=True)
class EmulatorConfig:
    """How the emulator is wired and how real its clock and sensors are.

    Attributes
    ----------
    host : str
        Address every socket binds to and sends to (loopback by default).
    api_remote_base_port : int
        Vehicle ``k``'s API/offboard link sends to ``api_remote_base_port + k`` (PX4 SITL: 14540).
    gcs_remote_port : int
        Every vehicle's ground-station link sends here (14550).
    api_local_base_port, gcs_local_base_port : int
        Local ports of those links, ``+ k`` per vehicle (PX4 SITL: 14580, 18570); 0 lets the system choose.
    mocap_base_port : int
        Vehicle ``k``'s mocap frames go to ``mocap_base_port + k`` (14640); 0 disables the mocap streams.
    mocap : MocapConfig
        Mocap rate, latency, noise and dropouts.
    speedup : float
        World seconds per wall-clock second.
    require_vision : bool
        The mocap-lab setup: a position estimate only while fused vision arrives (``EMU_REQ_VISION``).
    legacy_actuator : bool
        Honour ``SET_ACTUATOR_CONTROL_TARGET`` like PX4 <= v1.13 (``EMU_LEGACY_ACT``).
    param_overrides : mapping of str to float
        Initial values of any emulated parameter, for every vehicle.
    seed : int
        Seed of the sensor and mocap noise.
    imu_noise : ImuNoise
        Noise of HIGHRES_IMU.
    floor_z_m : float
        Floor height (ENU z), m.
    truth_rate_hz : float
        Ground-truth recording rate, Hz.
    max_catch_up_s : float
        Largest lag behind the wall clock that is caught up; beyond it world time slips (counted, logged).
    tlogs : bool
        Write ``.tlog`` files.
    origin : GlobalOrigin
        Earth position of the local origin (HOME_POSITION).
    faults : tuple of FaultSpec
        Fault injection (``--fault``; emulator kinds of :mod:`flightstack.faults.spec`, injected by
        :mod:`flightstack.emulator.faults`); empty in normal runs.
    lockstep : bool
        The world waits for the companions every control period instead of following the wall clock.
    lockstep_timeout_s : float
        Lockstep: wall time after which a companion that does not answer a tick is taken for dead, s.
    lockstep_start_timeout_s : float
        Lockstep: wall time the world waits, before its first step, for every vehicle's companion to answer, s.
    """

    host: str = "127.0.0.1"
    api_remote_base_port: int = PORT_API_REMOTE
    gcs_remote_port: int = PORT_GCS
    api_local_base_port: int = PORT_API_LOCAL
    gcs_local_base_port: int = PORT_GCS_LOCAL
    mocap_base_port: int = PORT_MOCAP
    mocap: MocapConfig = field(default_factory=MocapConfig)
    speedup: float = 1.0
    require_vision: bool = False
    legacy_actuator: bool = False
    param_overrides: Mapping[str, float] = field(default_factory=dict)
    seed: int = 0
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    floor_z_m: float = 0.0
    truth_rate_hz: float = 100.0
    max_catch_up_s: float = 0.1
    tlogs: bool = True
    origin: GlobalOrigin = field(default_factory=GlobalOrigin)
    faults: tuple[FaultSpec, ...] = ()
    lockstep: bool = False
    lockstep_timeout_s: float = 2.0
    lockstep_start_timeout_s: float = 120.0

    def __post_init__(self) -> None:
        for key in ("api_remote_base_port", "gcs_remote_port", "api_local_base_port", "gcs_local_base_port",
                    "mocap_base_port"):
            port = getattr(self, key)
            if not isinstance(port, int) or not 0 <= port <= 65535:
                raise ConfigError("not a UDP port", key_path=key, value=port, allowed="an integer 0..65535")
        for key, low in (("speedup", 0.0), ("truth_rate_hz", 0.0), ("max_catch_up_s", 0.0),
                         ("lockstep_timeout_s", 0.0), ("lockstep_start_timeout_s", 0.0)):
            value = getattr(self, key)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= low:
                raise ConfigError("out of range", key_path=key, value=value, allowed=f"a finite number > {low:g}")
        object.__setattr__(self, "param_overrides", dict(self.param_overrides))
        object.__setattr__(self, "faults", tuple(self.faults))
        check_faults(self.faults, layer="emulator")


def line_mission(count: int, vehicle: VehicleConfig, *, spacing_m: float = COUNT_SPACING_M,
                 duration_s: float = 3600.0) -> MissionConfig:
    """A mission of ``count`` vehicles on the floor along the x axis, ``spacing_m`` apart, centred on the origin.

    Parameters
    ----------
    count : int
        Number of vehicles, >= 1.
    vehicle : VehicleConfig
        Their airframe.
    spacing_m : float
        Distance between neighbours, m.
    duration_s : float
        The mission's time limit (the emulator runs until stopped anyway).

    Returns
    -------
    MissionConfig
    """
    if not isinstance(count, int) or count < 1:
        raise ConfigError("not a vehicle count", key_path="count", value=count, allowed="an integer >= 1")
    xs = (np.arange(count) - (count - 1) / 2.0) * spacing_m
    half = max(5.0, float(np.max(np.abs(xs))) + 5.0)
    entries = tuple(VehicleEntry(id=k, start_m=(float(x), 0.0, 0.0), goal_m=(float(x), 0.0, 1.5), vehicle=vehicle)
                    for k, x in enumerate(xs))
    return MissionConfig(name=f"line{count}", duration_s=duration_s,
                         arena=ArenaConfig(min_m=(-half, -half, 0.0), max_m=(half, half, 5.0)), vehicles=entries)
