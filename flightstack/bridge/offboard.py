"""The PX4 offboard state machine of one companion: from the autopilot's first heartbeat to disarmed on the ground.

::

    wait_autopilot -> preflight -> streaming -> offboard -> arming -> flying -> landing -> landed
                          (any state after preflight)          \\-> released (someone else took over)
                                                                \\-> link_lost, aborted

- ``wait_autopilot``: until the autopilot's heartbeat arrives.
- ``preflight``: until the caller says it is ready (state estimate healthy, parameters read).
- ``streaming``: setpoints (idle: zero rates, zero thrust) are streamed for ``stream_before_offboard_s`` before
  OFFBOARD is requested, as PX4 requires (it refuses OFFBOARD without a fresh setpoint stream).
- ``offboard``: ``DO_SET_MODE(OFFBOARD)`` until the heartbeat shows it; a refusal is retried every
  ``retry_interval_s``, at most ``attempts`` times, then ``aborted``.
- ``arming``: ``COMPONENT_ARM_DISARM(1)``, never forced, same retry rule.
- ``flying``: the caller's controller owns the vehicle and streams its setpoints. If the autopilot leaves OFFBOARD
  (a pilot or ground station changed the mode, or a failsafe did) or disarms, the machine goes to ``released``
  and the stack stops commanding for good: it never takes the vehicle back.
- ``landing``: after :meth:`request_land`, ``DO_SET_MODE(AUTO.LAND)``; PX4 lands and auto-disarms
  (``COM_DISARM_LAND``); if it is still armed ``disarm_after_landed_s`` after reporting on-ground, a normal
  (not forced) disarm is sent.
- ``landed``: disarmed after having flown (or never armed at all): the end.
- ``link_lost``: nothing from the autopilot (heartbeats or telemetry) for ``heartbeat_timeout_s``; if it comes
  back within ``link_lost_exit_s`` the machine returns to where a vehicle in that mode belongs (``released`` when
  it had been flying), else it is final.

The machine only decides; :class:`~flightstack.bridge.px4.Px4Link` sends. Times are the caller's clock, s.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from flightstack.bridge.px4 import CommandResult, Px4Link
from flightstack.comms.mavlink import PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, mav
from flightstack.config import ConfigError, require_positive
from flightstack.enums import TextEnum

__all__ = ["FINAL_STATES", "OffboardConfig", "OffboardState", "OffboardStateMachine"]

log = logging.getLogger(__name__)


class OffboardState(TextEnum):
    """The states of :class:`OffboardStateMachine` (see the module notes)."""

    WAIT_AUTOPILOT = "wait_autopilot"
    PREFLIGHT = "preflight"
    STREAMING = "streaming"
    OFFBOARD = "offboard"
    ARMING = "arming"
    FLYING = "flying"
    LANDING = "landing"
    LANDED = "landed"
    RELEASED = "released"
    LINK_LOST = "link_lost"
    LINK_LOST_FINAL = "link_lost_final"
    ABORTED = "aborted"


FINAL_STATES = frozenset({OffboardState.LANDED, OffboardState.ABORTED, OffboardState.LINK_LOST_FINAL})
#: States in which setpoints are streamed (and, in ``landing``, while the autopilot is still in OFFBOARD).
_STREAMING_STATES = frozenset({OffboardState.STREAMING, OffboardState.OFFBOARD, OffboardState.ARMING,
                               OffboardState.FLYING})
#: States whose entry is logged as a warning.
_WARNING_STATES = frozenset({OffboardState.RELEASED, OffboardState.ABORTED, OffboardState.LINK_LOST,
                             OffboardState.LINK_LOST_FINAL})
#: States from which a vehicle whose link comes back armed is ``released`` (it had been flying).
_AIRBORNE_STATES = frozenset({OffboardState.FLYING, OffboardState.LANDING, OffboardState.RELEASED})


@dataclass(frozen=True)
class OffboardConfig:
    """Timing of the offboard sequence.

    Attributes
    ----------
    stream_before_offboard_s : float
        Setpoint streaming before OFFBOARD is requested, s (PX4 wants a live stream; 1 s is safe).
    retry_interval_s : float
        Wait after a refused mode change or arming before trying again, s.
    attempts : int
        Attempts at entering OFFBOARD and at arming before giving up.
    heartbeat_timeout_s : float
        Nothing from the autopilot for this long (no heartbeat and no telemetry) means the link is lost, s.
    link_lost_exit_s : float
        A lost link that stays lost this long is final, s.
    disarm_after_landed_s : float
        Send a normal disarm if the autopilot is still armed this long after reporting on-ground, s.
    """

    stream_before_offboard_s: float = 1.0
    retry_interval_s: float = 1.0
    attempts: int = 10
    heartbeat_timeout_s: float = 3.0
    link_lost_exit_s: float = 10.0
    disarm_after_landed_s: float = 4.0

    def __post_init__(self) -> None:
        require_positive(self, ("stream_before_offboard_s", "retry_interval_s", "heartbeat_timeout_s",
                                "link_lost_exit_s", "disarm_after_landed_s"), prefix="offboard.")
        if not isinstance(self.attempts, int) or self.attempts < 1:
            raise ConfigError("out of range", key_path="offboard.attempts", value=self.attempts,
                              allowed="an integer >= 1")


class OffboardStateMachine:
    """Decides what to ask of the autopilot; see the module docstring for the states.

    Parameters
    ----------
    px4 : Px4Link
    config : OffboardConfig
    """

    def __init__(self, px4: Px4Link, config: OffboardConfig | None = None) -> None:
        self.px4 = px4
        self.config = config or OffboardConfig()
        self.state: OffboardState = OffboardState.WAIT_AUTOPILOT
        self.reason = ""
        self.transitions: list[tuple[float, OffboardState, OffboardState]] = []
        self._since_s = -math.inf
        self._next_try_s = -math.inf
        self._tries = 0
        self._flown = False
        self._land_requested = False
        self._on_ground_since_s: float | None = None
        self._state_before_loss: OffboardState | None = None

    # ------------------------------------------------------------------ queries
    @property
    def streaming(self) -> bool:
        """Whether setpoints must be sent now: idle ones before ``flying``, the controller's during it and while a
        requested landing has not yet taken the autopilot out of OFFBOARD."""
        if self.state == OffboardState.LANDING:
            return self.px4.in_mode(PX4_MAIN_OFFBOARD)
        return self.state in _STREAMING_STATES

    @property
    def flying(self) -> bool:
        """Whether the caller's controller owns the vehicle."""
        return self.state == OffboardState.FLYING

    @property
    def final(self) -> bool:
        """Whether nothing more will happen."""
        return self.state in FINAL_STATES

    @property
    def has_flown(self) -> bool:
        """Whether the vehicle was armed under this machine at some point."""
        return self._flown

    def _go(self, state: OffboardState, now_s: float, reason: str = "") -> None:
        if state == self.state:
            return
        log.log(logging.WARNING if state in _WARNING_STATES else logging.INFO, "offboard: %s -> %s%s", self.state,
                state, f" ({reason})" if reason else "")
        self.transitions.append((now_s, self.state, state))
        self.state = state
        self.reason = reason
        self._since_s = now_s
        self._tries = 0
        self._next_try_s = -math.inf

    # ------------------------------------------------------------------ requests from the controller side
    def request_land(self, now_s: float) -> None:
        """Hand the vehicle to PX4's land mode (end of mission, or a fault such as a lost state estimate)."""
        if self.state in (OffboardState.FLYING, OffboardState.STREAMING, OffboardState.OFFBOARD, OffboardState.ARMING):
            self._land_requested = True
            self._go(OffboardState.LANDING, now_s, "land requested")

    def request_hold(self, now_s: float) -> None:
        """Hand the vehicle to PX4's hold mode and stop commanding (``released``)."""
        if self.state == OffboardState.FLYING:
            self.px4.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER, now_s)
            self._go(OffboardState.RELEASED, now_s, "hold requested")

    # ------------------------------------------------------------------ the step
    def update(self, now_s: float, *, ready: bool) -> None:
        """Advance the machine.

        Parameters
        ----------
        now_s : float
            Now, s.
        ready : bool
            Whether the caller can fly (healthy estimate, parameters read); only used before arming.
        """
        st = self.px4.status
        cfg = self.config
        connected = st.connected(now_s, cfg.heartbeat_timeout_s)
        if st.armed:
            self._flown = True
        if self.state == OffboardState.LINK_LOST:
            if connected:
                if self._state_before_loss in _AIRBORNE_STATES and st.armed:
                    back = OffboardState.RELEASED
                else:
                    back = OffboardState.LANDED if self._flown and not st.armed else OffboardState.PREFLIGHT
                self._go(back, now_s, "the autopilot is heard again")
            elif now_s - self._since_s >= cfg.link_lost_exit_s:
                self._go(OffboardState.LINK_LOST_FINAL, now_s,
                         f"nothing from the autopilot for {now_s - st.last_message_s:.1f} s")
            return
        if self.final:
            return
        if self.state == OffboardState.WAIT_AUTOPILOT:
            if connected:
                self._go(OffboardState.PREFLIGHT, now_s, f"autopilot system {st.system_id}")
            return
        if not connected:
            self._state_before_loss = self.state
            self._go(OffboardState.LINK_LOST, now_s, f"nothing from the autopilot for {cfg.heartbeat_timeout_s:g} s")
            return
        handler = getattr(self, f"_update_{self.state}")
        handler(now_s, ready)

    def _update_preflight(self, now_s: float, ready: bool) -> None:
        if self.px4.status.armed:
            self._go(OffboardState.RELEASED, now_s, "the vehicle was armed by someone else")
        elif ready:
            self._go(OffboardState.STREAMING, now_s, "ready")

    def _update_streaming(self, now_s: float, ready: bool) -> None:
        if not ready:
            self._go(OffboardState.PREFLIGHT, now_s, "no longer ready")
        elif now_s - self._since_s >= self.config.stream_before_offboard_s:
            self._go(OffboardState.OFFBOARD, now_s)

    def _retry(self, now_s: float, what: OffboardState, send) -> None:
        if now_s < self._next_try_s or self.px4.pending(self._command_of(what)):
            return
        if self._tries >= self.config.attempts:
            self._go(OffboardState.ABORTED, now_s, f"{what} refused {self._tries} times")
            return
        self._tries += 1
        self._next_try_s = now_s + self.config.retry_interval_s
        send(now_s, self._result_logger(what))

    @staticmethod
    def _command_of(what: OffboardState) -> int:
        return mav.MAV_CMD_COMPONENT_ARM_DISARM if what == OffboardState.ARMING else mav.MAV_CMD_DO_SET_MODE

    @staticmethod
    def _result_logger(what: OffboardState):
        def on_result(result: CommandResult) -> None:
            if not result.accepted:
                log.warning("%s: %s (attempt %d)", what, "no acknowledgement" if result.result is None
                            else f"refused, result {result.result}", result.attempts)
        return on_result

    def _update_offboard(self, now_s: float, ready: bool) -> None:
        if self.px4.in_mode(PX4_MAIN_OFFBOARD):
            self._go(OffboardState.FLYING if self.px4.status.armed else OffboardState.ARMING, now_s)
            return
        if not ready:
            self._go(OffboardState.PREFLIGHT, now_s, "no longer ready")
            return
        self._retry(now_s, "OFFBOARD", lambda t, cb: self.px4.set_mode(PX4_MAIN_OFFBOARD, 0, t, cb))

    def _update_arming(self, now_s: float, ready: bool) -> None:
        st = self.px4.status
        if not self.px4.in_mode(PX4_MAIN_OFFBOARD):
            self._go(OffboardState.OFFBOARD, now_s,
                     f"autopilot left OFFBOARD before arming (mode {st.main_mode}.{st.sub_mode})")
            return
        if st.armed:
            self._go(OffboardState.FLYING, now_s)
            return
        if not ready:
            if self._tries == 0 and not self.px4.pending(mav.MAV_CMD_COMPONENT_ARM_DISARM):
                self._go(OffboardState.PREFLIGHT, now_s, "no longer ready")
            return  # an arm command is out: PX4 arms (then we fly) or refuses (then we retry when ready)
        self._retry(now_s, OffboardState.ARMING, self.px4.arm)

    def _update_flying(self, now_s: float, ready: bool) -> None:
        st = self.px4.status
        if not st.armed:
            self._go(OffboardState.RELEASED, now_s, "the autopilot disarmed")
        elif not self.px4.in_mode(PX4_MAIN_OFFBOARD):
            self._go(OffboardState.RELEASED, now_s,
                     f"the autopilot left OFFBOARD (now mode {st.main_mode}.{st.sub_mode}): "
                     "a pilot, the ground station or a failsafe took over; not commanding")

    def _update_landing(self, now_s: float, ready: bool) -> None:
        st = self.px4.status
        if not st.armed:
            self._go(OffboardState.LANDED, now_s, "disarmed")
            return
        if not self.px4.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND):
            if self.px4.status.mode != (PX4_MAIN_OFFBOARD, 0) and now_s - self._since_s > 2.0 and self._tries > 0:
                self._go(OffboardState.RELEASED, now_s,
                         f"the autopilot is in mode {st.main_mode}.{st.sub_mode}, not landing")
                return
            self._retry(now_s, OffboardState.LANDING,
                        lambda t, cb: self.px4.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND, t, cb))
            return
        self._disarm_when_down(now_s)

    def _update_released(self, now_s: float, ready: bool) -> None:
        if not self.px4.status.armed:
            self._go(OffboardState.LANDED, now_s, "disarmed")

    def _disarm_when_down(self, now_s: float) -> None:
        if self.px4.status.landed_state != mav.MAV_LANDED_STATE_ON_GROUND:
            self._on_ground_since_s = None
            return
        if self._on_ground_since_s is None:
            self._on_ground_since_s = now_s
        elif now_s - self._on_ground_since_s >= self.config.disarm_after_landed_s \
                and not self.px4.pending(mav.MAV_CMD_COMPONENT_ARM_DISARM):
            self.px4.disarm(now_s)
