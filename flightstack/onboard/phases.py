"""The flight phases of one vehicle's mission and the reference each one flies.

``idle`` (on the ground, until the autopilot is armed in OFFBOARD) -> ``takeoff`` (a minimum-jerk climb from where
the vehicle stands to its mission start) -> ``ready`` (hovering at the start until the team starts) -> ``mission``
(the mission's reference, back and forth) -> ``descend`` (down to ``land_handover_m`` above the floor) -> ``landing``
(PX4's land mode, which lands and disarms) -> ``landed``. ``released`` means the autopilot was taken over and the
stack stopped commanding; ``failsafe`` means the stack itself handed over because its state estimate was lost.

:class:`MissionPhases` advances once per control tick from the offboard state machine's state and the estimate; it
asks the state machine to land or hold, and the controller flies :attr:`MissionPhases.reference`.
"""

from __future__ import annotations

import logging

import numpy as np
from numpy.typing import NDArray

from flightstack.bridge.offboard import OffboardState, OffboardStateMachine
from flightstack.comms.neighbour_table import NeighbourTable
from flightstack.comms.neighbour_wire import Phase
from flightstack.comms.team_start import StartListener
from flightstack.config import vehicle_name
from flightstack.control.landing import clear_land_point
from flightstack.control.nmpc import EcbfNmpc
from flightstack.control.reference import MinimumJerkReference
from flightstack.estimation.ekf import Estimate
from flightstack.mission import GOAL_HOLD_S, mission_reference
from flightstack.onboard.config import OnboardConfig

__all__ = ["MissionPhases"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

_PHASES_FLYING = frozenset({Phase.TAKEOFF, Phase.READY, Phase.MISSION, Phase.DESCEND})
_LAND_TOLERANCE_M = 0.15  # how close to its handover point a descent must come before PX4 lands the vehicle
_LAND_CLEARANCE_M = 0.2  # a moved handover point keeps this much beyond every hazard's required distance
_DESCENT_RETARGETS = 2  # moves of a blocked descent's handover point before PX4's land mode takes over


class MissionPhases:
    """One vehicle's flight phase, the reference of that phase, and when its mission started.

    Parameters
    ----------
    config : OnboardConfig
        The mission, the vehicle, and the start, descent and failsafe settings.
    offboard : OffboardStateMachine
        Whose state the phases follow, and which they ask to land or hold.
    nmpc : EcbfNmpc
        Its hazards decide where a blocked descent can go.
    table : NeighbourTable or None
        The neighbours' phases (an automatic team start waits for every vehicle to be ready).
    starts : StartListener
        The ground console's team start (``start = "operator"``).

    Attributes
    ----------
    phase : Phase
    history : list of (float, Phase)
        Every phase entered, with its time on the process's clock (s since :meth:`start`).
    reference : MinimumJerkReference or None
        What the controller flies in this phase (``None`` before the takeoff).
    mission_t0_s : float or None
        When the mission started, on the loop's clock (Unix s in real time); ``None`` before.
    land_target_m : ndarray, shape (3,), or None
        The descent's handover point (ENU, m).
    """

    def __init__(self, config: OnboardConfig, offboard: OffboardStateMachine, nmpc: EcbfNmpc,
                 table: NeighbourTable | None, starts: StartListener) -> None:
        self.config = config
        self.mission = config.mission
        self.entry = config.entry
        self.name = vehicle_name(self.entry.id)
        self.offboard = offboard
        self.nmpc = nmpc
        self.table = table
        self.starts = starts
        self.phase: Phase = Phase.IDLE
        self.history: list[tuple[float, Phase]] = []
        self.reference: MinimumJerkReference | None = None
        self.mission_t0_s: float | None = None
        self.land_target_m: Array | None = None
        self._epoch_s = 0.0
        self._ready_since_s: float | None = None
        self._descent_retargets = 0
        self._at_goal_since_s: float | None = None

    def start(self, now: float) -> None:
        """The process's clock starts at ``now`` (the phase log and the references count from it)."""
        self._epoch_s = now

    def clock(self, now: float) -> float:
        """The process's clock (the NMPC's): seconds since :meth:`start`."""
        return now - self._epoch_s

    def mission_time(self, now: float) -> float | None:
        """Seconds since the vehicle's mission started (``None`` before)."""
        return None if self.mission_t0_s is None else now - self.mission_t0_s

    def set(self, phase: Phase, now: float, why: str = "") -> None:
        """Enter ``phase`` at ``now`` (logged with ``why``; nothing if it is the phase already)."""
        if phase != self.phase:
            log.info("%s: phase %s -> %s%s", self.name, self.phase, phase, f" ({why})" if why else "")
            self.phase = phase
            self.history.append((now - self._epoch_s, phase))

    def hold_reference(self, pos_enu_m: Array) -> MinimumJerkReference:
        """The reference, or, when there is none yet (landing requested before the takeoff), one that holds
        ``pos_enu_m`` (3,)."""
        if self.reference is None:
            self.reference = MinimumJerkReference(pos_enu_m, pos_enu_m, peak_speed_m_s=1.0, a_max_m_s2=1.0)
        return self.reference

    def advance(self, now: float, est: Estimate, *, stop_requested: bool) -> None:
        """One tick of the phases at ``now`` with the estimate ``est``; ``stop_requested``: a signal asked the
        process to stop (a flying vehicle descends and lands)."""
        off = self.offboard
        t = self.clock(now)
        pos = est.state[0:3]
        if off.state is OffboardState.RELEASED:
            self.set(Phase.FAILSAFE if self.phase is Phase.FAILSAFE else Phase.RELEASED, now, off.reason)
            return
        if off.state is OffboardState.LANDED:
            if self.phase in (Phase.LANDING, Phase.DESCEND):
                self.set(Phase.LANDED, now, "disarmed on the ground")
            return
        if off.state is OffboardState.LANDING:
            if self.phase is not Phase.FAILSAFE:
                self.set(Phase.LANDING, now, off.reason)
            return
        if not off.flying:
            return
        if est.health == "lost":
            self.set(Phase.FAILSAFE, now, f"state estimate lost (mocap age {est.mocap_age_s:.2f} s)")
            if self.config.mocap_lost_action == "hold":
                off.request_hold(now)
            else:
                off.request_land(now)
            return
        if stop_requested and self.phase in _PHASES_FLYING and self.phase is not Phase.DESCEND:
            self._start_descent(now, pos, "stop requested")
            return
        if self.phase is Phase.IDLE:
            self.reference = MinimumJerkReference(pos, self.entry.start_m,
                                                  peak_speed_m_s=self.config.takeoff_speed_m_s,
                                                  a_max_m_s2=self.mission.controller.a_max_m_s2, start_time_s=t + 0.2)
            self.set(Phase.TAKEOFF, now, f"climbing to the start {np.round(self.entry.start_m, 2).tolist()}")
        elif self.phase is Phase.TAKEOFF:
            self._advance_takeoff(now, t, pos)
        elif self.phase is Phase.READY:
            self._advance_ready(now, pos)
        elif self.phase is Phase.MISSION:
            self._advance_mission(now, t, pos)
        elif self.phase is Phase.DESCEND:
            self._advance_descent(now, t, pos)

    def _advance_takeoff(self, now: float, t: float, pos: Array) -> None:
        assert self.reference is not None
        if t >= self.reference.end_time_s and np.linalg.norm(pos - self.reference.final_goal_m) \
                <= self.mission.goal_tolerance_m:
            self._ready_since_s = now
            self.set(Phase.READY, now, "at the start")

    def _advance_ready(self, now: float, pos: Array) -> None:
        start_at = self._team_start(now)
        if start_at is not None and now >= start_at:
            self.mission_t0_s = start_at
            self.reference = mission_reference(self.entry, self.mission, self.clock(start_at))
            self.set(Phase.MISSION, now, f"mission clock starts at {start_at:.3f}")
        elif self.config.start == "operator" and start_at is None \
                and now - self._ready_since_s >= self.config.start_wait_s:
            self._start_descent(now, pos, f"no team start within {self.config.start_wait_s:g} s")

    def _advance_mission(self, now: float, t: float, pos: Array) -> None:
        assert self.reference is not None and self.mission_t0_s is not None
        at_goal = np.linalg.norm(pos - self.reference.final_goal_m) <= self.mission.goal_tolerance_m
        if t < self.reference.end_time_s or not at_goal:
            self._at_goal_since_s = None
        elif self._at_goal_since_s is None:
            self._at_goal_since_s = now
        if self._at_goal_since_s is not None and now - self._at_goal_since_s >= GOAL_HOLD_S:
            self._start_descent(now, pos, "mission complete")
        elif t >= self.reference.end_time_s + self.config.goal_wait_s:
            self._start_descent(now, pos, f"not at the goal {self.config.goal_wait_s:g} s after the reference "
                                          "ended")
        elif now - self.mission_t0_s >= self.mission.duration_s:
            self._start_descent(now, pos, "mission duration limit")

    def _advance_descent(self, now: float, t: float, pos: Array) -> None:
        assert self.land_target_m is not None and self.reference is not None
        if t >= self.reference.end_time_s and np.linalg.norm(pos - self.land_target_m) <= _LAND_TOLERANCE_M:
            self.set(Phase.LANDING, now, "handing over to PX4's land mode")
            self.offboard.request_land(now)
        elif t >= self.reference.end_time_s + self.config.goal_wait_s:
            self._descent_blocked(now, pos)

    def _descent_blocked(self, now: float, pos: Array) -> None:
        """The descent has not reached its handover point ``goal_wait_s`` after its reference ended (a barrier
        holds it off): descend to the nearest point clear of every hazard instead, or, after
        ``_DESCENT_RETARGETS`` such moves or with no clear point in the arena, hand over to PX4's land mode where
        the vehicle is."""
        assert self.land_target_m is not None
        arena = self.mission.arena
        margin = np.full(2, self.entry.vehicle.radius_m + 0.1)
        point = None
        if self._descent_retargets < _DESCENT_RETARGETS:
            point = clear_land_point(self.land_target_m, pos, self.nmpc.hazards, margin_m=_LAND_CLEARANCE_M,
                                     xy_min_m=np.asarray(arena.min_m[0:2]) + margin,
                                     xy_max_m=np.asarray(arena.max_m[0:2]) - margin)
        if point is None or np.linalg.norm(point - self.land_target_m) < _LAND_TOLERANCE_M:
            log.warning("%s: descent blocked %.2f m from its handover point %s; no clear point to move it to: PX4's "
                        "land mode takes over here", self.name, float(np.linalg.norm(pos - self.land_target_m)),
                        np.round(self.land_target_m, 2).tolist())
            self.set(Phase.LANDING, now, "descent blocked: PX4's land mode where the vehicle is")
            self.offboard.request_land(now)
            return
        self._descent_retargets += 1
        log.warning("%s: descent blocked %.2f m from its handover point %s (a barrier holds it off): descending to "
                    "%s instead, clear of every hazard", self.name, float(np.linalg.norm(pos - self.land_target_m)),
                    np.round(self.land_target_m, 2).tolist(), np.round(point, 2).tolist())
        self._descend_to(now, pos, point)

    def _start_descent(self, now: float, pos: Array, why: str) -> None:
        floor = float(self.mission.arena.min_m[2])
        self._descent_retargets = 0
        self._descend_to(now, pos, np.array([pos[0], pos[1], floor + self.config.land_handover_m]))
        self.set(Phase.DESCEND, now, why)

    def _descend_to(self, now: float, pos: Array, target: Array) -> None:
        self.land_target_m = target
        self.reference = MinimumJerkReference(pos, target, peak_speed_m_s=self.config.takeoff_speed_m_s,
                                              a_max_m_s2=self.mission.controller.a_max_m_s2,
                                              start_time_s=self.clock(now))

    def _team_start(self, now: float) -> float | None:
        if self.config.start_at_unix_s is not None:
            return self.config.start_at_unix_s
        if self.config.start == "operator":
            return self.starts.scheduled_unix_s
        assert self._ready_since_s is not None
        if self.table is None:
            return now
        phases = {r.vehicle_id: r.phase for r in self.table.report(now)}
        others = [e.id for e in self.mission.vehicles if e.id != self.entry.id]
        if all(phases.get(i) in (Phase.READY, Phase.MISSION) for i in others):
            return now
        if now - self._ready_since_s >= self.config.ready_timeout_s:
            missing = [i for i in others if phases.get(i) not in (Phase.READY, Phase.MISSION)]
            log.warning("%s: starting without vehicles %s after %.0f s", self.name, missing,
                        self.config.ready_timeout_s)
            return now
        return None
