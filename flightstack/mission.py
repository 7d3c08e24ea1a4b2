"""What each vehicle takes from its mission, the same in the simulator, the onboard process and ``fly``: the
reference it tracks, the controller that tracks it, and how long the team holds at its goals."""

from __future__ import annotations

from flightstack.config import MissionConfig, VehicleEntry
from flightstack.control.nmpc import EcbfNmpc
from flightstack.control.reference import MinimumJerkReference

__all__ = ["GOAL_HOLD_S", "make_controller", "mission_reference"]

#: Seconds the team keeps flying once every vehicle is at its goal, before the run stops.
GOAL_HOLD_S = 1.0


def mission_reference(entry: VehicleEntry, mission: MissionConfig, start_time_s: float = 0.0) -> MinimumJerkReference:
    """One vehicle's mission reference, with mission time zero at ``start_time_s`` on the caller's clock.

    Parameters
    ----------
    entry : VehicleEntry
    mission : MissionConfig
        Supplies the legs, hover, start delay, peak speed and acceleration limit.
    start_time_s : float
        When the mission starts on the caller's clock, s (the first leg begins ``reference.start_delay_s`` later).

    Returns
    -------
    MinimumJerkReference
    """
    ref = mission.reference
    return MinimumJerkReference(entry.start_m, entry.goal_m, peak_speed_m_s=mission.peak_speed_m_s,
                                a_max_m_s2=mission.controller.a_max_m_s2, legs=ref.legs, hover_s=ref.hover_s,
                                start_time_s=start_time_s + ref.start_delay_s)


def make_controller(entry: VehicleEntry, mission: MissionConfig) -> EcbfNmpc:
    """The ECBF-NMPC of one vehicle, with the mission's arena box.

    Parameters
    ----------
    entry : VehicleEntry
    mission : MissionConfig
        Supplies the controller settings and the arena.

    Returns
    -------
    EcbfNmpc
    """
    return EcbfNmpc(entry.vehicle, mission.controller, yaw_rad=entry.yaw_rad, arena_min_m=mission.arena.min_m,
                    arena_max_m=mission.arena.max_m)
