"""The team start: the ground console's signed "start the mission at T" and each vehicle's answer.

With ``flightstack onboard --start operator`` a vehicle that has climbed to its mission start hovers there (phase
``ready``) until a team start arrives; ``flightstack fleet`` sends it (key ``s``,
:meth:`flightstack.lab.fleet.Fleet.start_mission`). The start carries the instant at which every vehicle starts
its mission reference, so the team starts together however late each copy arrives; it is repeated until every
vehicle has answered that it flies the mission. With ``--start auto`` (the default, and what ``flightstack fly``
uses) the vehicles start by themselves when the whole team is ready and refuse team starts.

Both messages travel on the signed neighbour channel (:class:`~flightstack.comms.neighbours.NeighbourChannel`: the
multicast group, or every companion's peer address), never on a PX4 link: PX4 would take a ``MISSION_START`` as
"fly your own uploaded mission".

Wire format
-----------
The start: ``COMMAND_LONG`` (#76), signed and pair-tagged by the console (system id ``console_system_id`` of the
keyrings, 250 by default; component ``MAV_COMP_ID_MISSIONPLANNER``), to the multicast group or to every vehicle's
peer address:

- ``target_system`` 0 (every vehicle) or one vehicle's id + 1, ``target_component`` 0;
- ``command`` ``MAV_CMD_MISSION_START`` (300), ``confirmation`` how often this start was sent before (0, 1, ...);
- ``param1 = param2 = 0`` (first and last mission item: the whole mission), ``param3 = param4 = 0``;
- ``param5``, ``param6``, ``param7``: the start instant, Unix time, as whole seconds // 65536, whole seconds % 65536
  and microseconds: three integers that a float32 holds exactly (one float32 would round a Unix time to minutes).

The answer: ``COMMAND_ACK`` (#77), signed by the vehicle with its neighbour-channel identity (system id id + 1,
component ``MAV_COMP_ID_ONBOARD_COMPUTER``), sent to the address the start came from:

- ``command`` 300; ``result`` (below); ``progress`` (``result_param1``) the vehicle's phase code
  (:attr:`~flightstack.comms.neighbour_wire.Phase.code`); ``result_param2`` the start the vehicle holds (scheduled or
  flown) as Unix milliseconds modulo 2**31 (:func:`start_tag`), -1 for none; ``target_system`` and
  ``target_component`` the sender's.
- ``MAV_RESULT_ACCEPTED``: in phase ``ready`` the start is scheduled (the vehicle hovers until then); in phase
  ``mission`` it flies the mission (``result_param2`` says from which start).
- ``MAV_RESULT_TEMPORARILY_REJECTED``: not ready yet (``idle``, ``takeoff``); a repetition that arrives once it
  hovers at its start, before the start is stale, is accepted.
- ``MAV_RESULT_DENIED``: the start is stale (more than :data:`STALE_AFTER_S` in the past) or too far ahead (more
  than :data:`MAX_LEAD_S`), or the vehicle is past its mission (``descend``, ``landing``, ``landed``,
  ``failsafe``, ``released``).
- ``MAV_RESULT_UNSUPPORTED``: the vehicle starts by itself (``--start auto``).

What a vehicle ignores without answering: a start for another vehicle, a malformed start (logged). The channel has
already dropped unsigned, wrongly signed, replayed and reordered packets (signing timestamps strictly increase per
stream) and starts from any member but the console, so a recorded start cannot be played back and a vehicle cannot
start the team; a copy that is merely late is judged by the instant it carries.
Every refusal is logged once per start instant and reason. Repeating a start changes nothing; a newer start
instant replaces the scheduled one until the vehicle has started, after which every start is answered and ignored.

The start instant is compared with the vehicle's wall clock: the companions and the ground PC must be NTP
synchronized (the lab's clock check), as for the neighbour states.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

from flightstack.comms.mavlink import MavlinkCodec, mav
from flightstack.comms.neighbour_wire import Phase
from flightstack.config import vehicle_name

__all__ = [
    "MAX_LEAD_S",
    "STALE_AFTER_S",
    "START_COMMAND",
    "START_MODES",
    "StartAck",
    "StartAnswer",
    "StartListener",
    "decode_ack",
    "decode_start",
    "encode_start",
    "start_tag",
]

log = logging.getLogger(__name__)

#: The command of a team start.
START_COMMAND = mav.MAV_CMD_MISSION_START
#: ``flightstack onboard --start``: who starts the mission once the vehicle hovers at its start.
START_MODES = ("auto", "operator")
#: A start instant further in the past than this is stale, s. A vehicle whose first copy arrives this late still
#: starts, at the common instant (its reference a little ahead: from rest, a few centimetres).
STALE_AFTER_S = 0.3
#: A start instant further ahead than this is refused (a clock error or a mistake), s.
MAX_LEAD_S = 30.0

_SPLIT = 65536
_TAG_MODULUS = 2 ** 31
_NOT_READY = (Phase.IDLE, Phase.TAKEOFF)


def start_tag(start_unix_s: float) -> int:
    """The short name of a start instant in an answer: Unix milliseconds modulo 2**31 (unique over 24 days)."""
    return round(start_unix_s * 1e3) % _TAG_MODULUS


def encode_start(codec: MavlinkCodec, start_unix_s: float, *, target_system: int = 0, attempt: int = 0) -> Any:
    """The ``COMMAND_LONG`` of a team start (see the module notes); sign it with the channel's codec.

    Parameters
    ----------
    codec : MavlinkCodec
        Any codec of the dialect (only its message encoder is used).
    start_unix_s : float
        When every vehicle starts its mission reference, Unix s (kept to the microsecond).
    target_system : int, optional
        0: every vehicle; else one vehicle's system id (id + 1).
    attempt : int, optional
        How often this start was sent before (``confirmation``; 255 at most).

    Returns
    -------
    MAVLink message
    """
    if not (math.isfinite(start_unix_s) and 0.0 <= start_unix_s < _SPLIT ** 3):
        raise ValueError(f"not a Unix time: {start_unix_s!r}")
    seconds, micros = divmod(round(start_unix_s * 1e6), 1_000_000)
    high, low = divmod(seconds, _SPLIT)
    return codec.mav.command_long_encode(target_system, 0, START_COMMAND, min(attempt, 255), 0.0, 0.0, 0.0, 0.0,
                                         float(high), float(low), float(micros))


def _whole(value: float, upper: int) -> int | None:
    return int(value) if math.isfinite(value) and float(value).is_integer() and 0 <= value < upper else None


def decode_start(msg: Any) -> float | None:
    """The start instant of a team-start ``COMMAND_LONG``, Unix s; ``None`` if ``msg`` is none or is malformed."""
    if msg.get_type() != "COMMAND_LONG" or msg.command != START_COMMAND:
        return None
    high, low, micros = _whole(msg.param5, _SPLIT), _whole(msg.param6, _SPLIT), _whole(msg.param7, 1_000_000)
    if high is None or low is None or micros is None:
        return None
    return (high * _SPLIT + low) + micros * 1e-6


@dataclass(frozen=True)
class StartAck:
    """A vehicle's answer to a team start, as the console reads it.

    Attributes
    ----------
    vehicle_id : int
    result : int
        ``MAV_RESULT``.
    phase : Phase
        The vehicle's phase when it answered.
    tag : int
        :func:`start_tag` of the start it holds, -1 for none.
    """

    vehicle_id: int
    result: int
    phase: Phase
    tag: int

    def holds(self, start_unix_s: float) -> bool:
        """Whether the vehicle holds (has scheduled or flies from) this start instant."""
        return self.tag == start_tag(start_unix_s)

    @property
    def started(self) -> bool:
        """Whether the vehicle answered that it flies the mission."""
        return self.result == mav.MAV_RESULT_ACCEPTED and self.phase is Phase.MISSION


def decode_ack(msg: Any) -> StartAck | None:
    """A vehicle's answer to a team start; ``None`` if ``msg`` is none."""
    if msg.get_type() != "COMMAND_ACK" or msg.command != START_COMMAND or not 1 <= msg.get_srcSystem() <= 255:
        return None
    return StartAck(vehicle_id=msg.get_srcSystem() - 1, result=int(msg.result), phase=Phase.from_code(msg.progress),
                    tag=int(msg.result_param2))


@dataclass(frozen=True)
class StartAnswer:
    """What a vehicle answers to one team start.

    Attributes
    ----------
    result : int
        ``MAV_RESULT``.
    phase : Phase
        The vehicle's phase.
    start_unix_s : float or None
        The start it holds (scheduled or flown), Unix s.
    reason : str
        Why, for the log.
    """

    result: int
    phase: Phase
    start_unix_s: float | None
    reason: str

    def message(self, codec: MavlinkCodec, request: Any) -> Any:
        """The ``COMMAND_ACK`` answering ``request`` (see the module notes); sign it with the channel's codec."""
        tag = -1 if self.start_unix_s is None else start_tag(self.start_unix_s)
        return codec.mav.command_ack_encode(START_COMMAND, self.result, self.phase.code, tag,
                                            request.get_srcSystem(), request.get_srcComponent())


class StartListener:
    """A vehicle's side of the team start: judges each start (module notes) and keeps the scheduled instant.

    Parameters
    ----------
    vehicle_id : int
        The vehicle's mission id (it answers starts for system id 0 and ``vehicle_id + 1``).
    mode : str
        One of :data:`START_MODES`; ``"auto"`` refuses every start.

    Attributes
    ----------
    scheduled_unix_s : float or None
        The accepted start instant, Unix s (``None`` before the first).
    counters : Counter
        ``starts`` (for this vehicle), ``other_target``, ``malformed``, and one count per answer: ``accepted``,
        ``not_ready``, ``refused`` (denied or unsupported).
    """

    def __init__(self, vehicle_id: int, *, mode: str = "operator") -> None:
        if mode not in START_MODES:
            raise ValueError(f"unknown start mode {mode!r}: {' or '.join(START_MODES)}")
        self.vehicle_id = int(vehicle_id)
        self.name = vehicle_name(self.vehicle_id)
        self.mode = mode
        self.scheduled_unix_s: float | None = None
        self.counters: Counter[str] = Counter()
        self._logged: tuple[float, str] | None = None

    def handle(self, msg: Any, now_s: float, phase: Phase, mission_t0_unix_s: float | None = None
               ) -> StartAnswer | None:
        """Judge a received (verified) message.

        Parameters
        ----------
        msg : MAVLink message
            From the neighbour channel.
        now_s : float
            The local wall clock, Unix s.
        phase : Phase
            The vehicle's phase.
        mission_t0_unix_s : float, optional
            When its mission started, if it has.

        Returns
        -------
        StartAnswer or None
            ``None`` when ``msg`` is no team start for this vehicle (nothing is answered).
        """
        if msg.get_type() != "COMMAND_LONG" or msg.command != START_COMMAND:
            return None
        if msg.target_system not in (0, self.vehicle_id + 1):
            self.counters["other_target"] += 1
            return None
        start = decode_start(msg)
        if start is None:
            self.counters["malformed"] += 1
            log.warning("%s: malformed team start from system %d ignored (params %s)", self.name, msg.get_srcSystem(),
                        [msg.param5, msg.param6, msg.param7])
            return None
        self.counters["starts"] += 1
        answer = self._judge(start, now_s, Phase(phase), mission_t0_unix_s)
        self.counters[{mav.MAV_RESULT_ACCEPTED: "accepted", mav.MAV_RESULT_TEMPORARILY_REJECTED: "not_ready"}.get(
            answer.result, "refused")] += 1
        if self._logged != (start, answer.reason):
            self._logged = (start, answer.reason)
            level = logging.INFO if answer.result == mav.MAV_RESULT_ACCEPTED else logging.WARNING
            log.log(level, "%s: team start at %.3f (in %+.3f s) from system %d: %s", self.name, start, start - now_s,
                    msg.get_srcSystem(), answer.reason)
        return answer

    def _judge(self, start: float, now_s: float, phase: Phase, mission_t0: float | None) -> StartAnswer:
        accepted, denied = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
        if self.mode == "auto":
            return StartAnswer(mav.MAV_RESULT_UNSUPPORTED, phase, mission_t0,
                               "ignored: this vehicle starts by itself (--start auto)")
        if phase is Phase.MISSION:
            return StartAnswer(accepted, phase, mission_t0, "already flying the mission")
        if phase in _NOT_READY:
            return StartAnswer(mav.MAV_RESULT_TEMPORARILY_REJECTED, phase, self.scheduled_unix_s,
                               f"ignored: not ready (phase {phase.value})")
        if phase is not Phase.READY:
            return StartAnswer(denied, phase, mission_t0, f"ignored: past the start (phase {phase.value})")
        if start < now_s - STALE_AFTER_S:
            return StartAnswer(denied, phase, self.scheduled_unix_s,
                               f"ignored: stale, {now_s - start:.2f} s in the past (at most {STALE_AFTER_S:g} s)")
        if start > now_s + MAX_LEAD_S:
            return StartAnswer(denied, phase, self.scheduled_unix_s,
                               f"ignored: {start - now_s:.0f} s ahead (at most {MAX_LEAD_S:g} s; check the clocks)")
        self.scheduled_unix_s = start
        return StartAnswer(accepted, phase, start, "scheduled")
