"""What one onboard process is given: :class:`OnboardConfig` (the mission, the vehicle, its links and the
settings of the loop), with the default links of a vehicle and the default neighbour channel."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from flightstack.bridge.offboard import OffboardConfig
from flightstack.bridge.setpoints import SETPOINT_MODES
from flightstack.comms.mavlink import PORT_API_REMOTE, PORT_MOCAP, PORT_NEIGHBOURS
from flightstack.comms.team_start import START_MODES
from flightstack.config import ConfigError, MissionConfig, VehicleEntry, require_positive
from flightstack.errors import FlightstackError
from flightstack.estimation.config import EstimatorConfig

__all__ = ["NEIGHBOUR_MCAST", "OnboardConfig", "OnboardError", "default_links"]

#: The default neighbour channel.
NEIGHBOUR_MCAST = f"mcast:239.255.145.51:{PORT_NEIGHBOURS}"


class OnboardError(FlightstackError):
    """The onboard process cannot start (a link cannot be opened, the run folder cannot be written)."""


def default_links(index: int) -> tuple[str, str]:
    """Default PX4 connection and mocap source of the vehicle at mission index ``index``."""
    return f"udpin:0.0.0.0:{PORT_API_REMOTE + index}", f"udp:0.0.0.0:{PORT_MOCAP + index}"


@dataclass(frozen=True)
class OnboardConfig:
    """Everything one onboard process needs.

    Attributes
    ----------
    mission : MissionConfig
    vehicle_id : int
        The vehicle's id in the mission (its MAVLink system id is ``id + 1``).
    px4 : str
        pymavlink connection string of the autopilot link.
    mocap : str
        Mocap source (see :func:`flightstack.estimation.mocap.open_mocap_source`).
    mocap_body : str
        Rigid-body name of this vehicle in the mocap system.
    neighbours : str or None
        Neighbour channel (``mcast:GROUP:PORT`` or ``peers:...``); ``None`` for a one-vehicle mission.
    key_file : Path or None
        This vehicle's keyring (:func:`flightstack.comms.keys.load_keyring`; required with ``neighbours``).
    out_dir : Path
        Run folder.
    setpoint_mode : str
        ``"rate"`` (attitude rate + collective thrust) or ``"actuator"`` (per-motor commands).
    start_at_unix_s : float or None
        When the mission starts (Unix time); ``None``: as ``start`` says.
    start : str
        ``"auto"``: the mission starts when the whole team is ready; ``"operator"``: a ready vehicle hovers until
        the ground console's team start (it needs the neighbour channel, and excludes ``start_at_unix_s``).
    start_wait_s : float
        With ``start="operator"``: how long a ready vehicle waits for the team start before it descends and lands,
        s; the default time limit grows by as much.
    ready_timeout_s : float
        Start anyway this long after being ready if some vehicles never are, s.
    mocap_lost_action : str
        ``"land"`` or ``"hold"``: what PX4 is asked to do when the state estimate is lost in flight.
    land_handover_m : float
        Height above the floor at which PX4's land mode takes over, m.
    takeoff_speed_m_s : float
        Peak speed of the takeoff and descent references, m/s.
    goal_wait_s : float
        After the reference has ended, how long the vehicle may take to reach its final goal (it descends once it
        has held the goal for a second, or when this time is up), s.
    rate_lookahead_s : float
        Body-rate setpoint taken this far ahead on the NMPC's plan, s. PX4's rate loop lags the plan, and the
        measurement is 10-20 ms old: taken at the plan's start (0 s) the setpoint never tilts the vehicle, at
        10 ms the loop oscillates, from 30 ms on it tracks within 2 cm even with 20 ms of state delay (measured
        in ``tests/bridge/test_bridge.py::test_rate_setpoints_fly_the_nmpc_plan_through_the_emulated_rate_loop``).
    vision_rate_hz : float
        Largest rate at which mocap poses are forwarded to PX4, Hz.
    imu_rate_hz : float
        HIGHRES_IMU rate asked of the autopilot, Hz (50, PX4's own rate on an onboard link: the estimator takes the
        IMU as piecewise linear between samples, and every IMU sample costs a covariance step).
    neighbour_rate_hz : float
        Rate of the own-state broadcasts, Hz.
    time_limit_s : float or None
        Wall-clock limit of the whole process, s (default: the mission's duration + 60 s).
    estimator : EstimatorConfig
    offboard : OffboardConfig
    """

    mission: MissionConfig
    vehicle_id: int
    px4: str
    mocap: str
    out_dir: Path
    mocap_body: str = ""
    neighbours: str | None = None
    key_file: Path | None = None
    setpoint_mode: str = "rate"
    start_at_unix_s: float | None = None
    start: str = "auto"
    start_wait_s: float = 120.0
    ready_timeout_s: float = 30.0
    mocap_lost_action: str = "land"
    land_handover_m: float = 0.3
    takeoff_speed_m_s: float = 0.8
    goal_wait_s: float = 10.0
    rate_lookahead_s: float = 0.05
    vision_rate_hz: float = 50.0
    imu_rate_hz: float = 50.0
    neighbour_rate_hz: float = 50.0
    time_limit_s: float | None = None
    lockstep: bool = False
    lockstep_timeout_s: float = 10.0
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    offboard: OffboardConfig = field(default_factory=OffboardConfig)

    def __post_init__(self) -> None:
        try:
            self.mission.vehicle_by_id(self.vehicle_id)
        except KeyError as exc:
            raise ConfigError("unknown vehicle", key_path="vehicle", value=self.vehicle_id,
                              allowed=f"an id of mission {self.mission.name!r}: "
                                      f"{[e.id for e in self.mission.vehicles]}") from exc
        if self.setpoint_mode not in SETPOINT_MODES:
            raise ConfigError("unknown setpoint mode", key_path="setpoint_mode", value=self.setpoint_mode,
                              allowed=" or ".join(SETPOINT_MODES))
        if self.mocap_lost_action not in ("land", "hold"):
            raise ConfigError("unknown action", key_path="mocap_lost_action", value=self.mocap_lost_action,
                              allowed="land or hold")
        if self.neighbours is not None and self.key_file is None:
            raise ConfigError("the neighbour channel is signed: the vehicle's keyring is needed", key_path="key_file",
                              allowed="the vehicle's file of `flightstack keys make`")
        if self.start not in START_MODES:
            raise ConfigError("unknown start mode", key_path="start", value=self.start,
                              allowed=" or ".join(START_MODES))
        if self.start == "operator" and (self.neighbours is None or self.start_at_unix_s is not None):
            raise ConfigError("an operator start comes over the neighbour channel and sets the start time",
                              key_path="start", value=self.start,
                              allowed="--neighbours without --start-at, or --start auto")
        if self.mission.n_vehicles > 1 and self.neighbours is None:
            raise ConfigError("a team mission needs the neighbour channel", key_path="neighbours",
                              allowed=f"e.g. {NEIGHBOUR_MCAST}")
        require_positive(self, ("ready_timeout_s", "start_wait_s", "land_handover_m", "takeoff_speed_m_s",
                                "goal_wait_s", "vision_rate_hz", "imu_rate_hz", "neighbour_rate_hz",
                                "lockstep_timeout_s"))
        if self.lockstep and (self.start == "operator" or self.start_at_unix_s is not None):
            raise ConfigError("in lockstep the emulator's clock is not the wall clock: no wall-clock start",
                              key_path="start", value=self.start, allowed="--start auto without --start-at")
        if not 0.0 <= self.rate_lookahead_s <= self.mission.controller.dt_s:
            raise ConfigError("out of range", key_path="rate_lookahead_s", value=self.rate_lookahead_s,
                              allowed=f"0 .. the NMPC step {self.mission.controller.dt_s:g} s")

    @property
    def entry(self) -> VehicleEntry:
        """The vehicle's mission entry."""
        return self.mission.vehicle_by_id(self.vehicle_id)

    @property
    def index(self) -> int:
        """The vehicle's position in the mission's list."""
        return [e.id for e in self.mission.vehicles].index(self.vehicle_id)
