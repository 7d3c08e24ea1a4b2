"""The neighbour channel's wire format: one vehicle's state as signed standard MAVLink messages, and its sender's
pair tags.

One UDP datagram per broadcast holding three standard MAVLink 2 messages of the ``common`` dialect, all **signed**
with the team's MAVLink signing key (:attr:`flightstack.comms.keys.Keyring.link_key`), source system id =
vehicle id + 1, source component ``MAV_COMP_ID_ONBOARD_COMPUTER`` (191):

``ODOMETRY`` (#331), the state
    ``time_usec`` the estimate's time (Unix microseconds); ``frame_id = child_frame_id = MAV_FRAME_LOCAL_NED``
    (position and velocity in the lab's world frame, NED); ``x, y, z`` and ``vx, vy, vz`` NED (converted from the
    ENU inside with :mod:`flightstack.frames`); ``q`` the FRD->NED attitude, ``[NaN, 0, 0, 0]`` when unknown;
    angular rates NaN; ``pose_covariance`` NaN first when unknown, else the position variance on the x, y, z
    diagonal entries (NaN on the angle ones); ``velocity_covariance`` likewise with the velocity variance;
    ``estimator_type = MAV_ESTIMATOR_TYPE_VISION``; ``quality`` the estimator's health (100 good, -1 failed, e.g.
    motion capture lost).
``DEBUG_VECT`` (#250) named ``"FS_NBR"``, the same ``time_usec``
    ``x`` the vehicle's radius (m), ``y`` the code of its :class:`Phase`, ``z`` reserved (0).

Why these messages: ``ODOMETRY`` has no field for the vehicle's size (nor for what it is doing), and a message of our
own would need a custom dialect that standard tools cannot decode. With two standard messages QGroundControl,
MAVProxy or ``mavlogdump`` read the state from a capture or a ``.tlog``. A datagram whose ``ODOMETRY`` has no
companion is still used, with the channel's ``default_radius_m`` (counted ``no_companion``).

``TUNNEL`` (#385), the pair tags, after the messages it tags
    ``payload_type`` :data:`PAIR_TAGS_PAYLOAD_TYPE` (in the private range, above 32767), ``target_system`` and
    ``target_component`` 0; ``payload`` one record of 9 bytes per receiver: its system id (1 byte) and the
    :func:`~flightstack.comms.keys.pair_tag` (8 bytes) the sender's pair key with it gives over the bytes of the
    datagram's other packets (whole, signature blocks included, in order). At most 14 records fit in one
    ``TUNNEL``; a larger team's datagram carries several. Without its tag a receiver drops the datagram: the
    team's signing key says "a member sent this", the tag says which one (:mod:`flightstack.comms.keys`).

The channel (:class:`flightstack.comms.neighbours.NeighbourChannel`) also carries the ground console's signed
team start (``COMMAND_LONG``) and the vehicles' answers (``COMMAND_ACK``, sent back to the start's sender); it
verifies them like the states and keeps them for its ``take_commands``. Their meaning is
:mod:`flightstack.comms.team_start`'s.

Keep neighbour traffic away from the autopilot: PX4 fuses every VISION ``ODOMETRY`` it receives as the vehicle's own
pose without looking at the sender's system id, so the neighbour channel has its own port and never shares a PX4
link.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack import frames
from flightstack.comms.keys import TAG_LEN, Keyring
from flightstack.comms.mavlink import mav
from flightstack.comms.signing import SigningCodec
from flightstack.enums import TextEnum

__all__ = [
    "COMPANION_NAME",
    "COMPONENT_ID",
    "MAX_VEHICLE_ID",
    "PAIR_TAGS_PAYLOAD_TYPE",
    "NeighbourState",
    "Phase",
    "decode_states",
    "encode_state",
    "is_tag_packet",
    "seal",
    "tag_for",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Source component of neighbour packets: ``MAV_COMP_ID_ONBOARD_COMPUTER``.
COMPONENT_ID = mav.MAV_COMP_ID_ONBOARD_COMPUTER
#: ``DEBUG_VECT.name`` of the companion message.
COMPANION_NAME = "FS_NBR"
#: Largest vehicle id (its system id, id + 1, must fit in a byte).
MAX_VEHICLE_ID = 254

#: ``TUNNEL.payload_type`` of the pair tags (``MAV_TUNNEL_PAYLOAD_TYPE`` leaves 32768..65535 to private use).
PAIR_TAGS_PAYLOAD_TYPE = 50771
_TUNNEL_ID = mav.MAVLINK_MSG_ID_TUNNEL
_TUNNEL_PAYLOAD_LEN = 128
_TAG_RECORD_LEN = 1 + TAG_LEN
_TAGS_PER_TUNNEL = _TUNNEL_PAYLOAD_LEN // _TAG_RECORD_LEN

_UNKNOWN_QUATERNION = (math.nan, 0.0, 0.0, 0.0)
_COVARIANCE_LEN = 21
_LINEAR_DIAGONAL = (0, 6, 11)  # x, y, z variances in a row-major 6x6 upper triangle
_ANGULAR_DIAGONAL = (15, 18, 20)



# --------------------------------------------------------------------------------------------------------------------
# What a vehicle says about itself


class Phase(TextEnum):
    """What a vehicle is doing; the onboard process's phases (this is their single definition).

    The wire carries :attr:`code` in ``DEBUG_VECT.y``.
    """

    IDLE = "idle"
    TAKEOFF = "takeoff"
    MISSION = "mission"
    HOLD = "hold"
    LANDING = "landing"
    LANDED = "landed"
    FAILSAFE = "failsafe"
    #: Hovering at the mission start, waiting for the team.
    READY = "ready"
    #: Flying down to where PX4's land mode takes over.
    DESCEND = "descend"
    #: The autopilot was taken over (pilot, ground station, PX4 failsafe): the stack no longer commands it.
    RELEASED = "released"
    #: A code this version does not know (sent as 255).
    UNKNOWN = "unknown"

    @property
    def code(self) -> int:
        """The phase's wire code."""
        return _PHASE_CODES[self]

    @classmethod
    def from_code(cls, code: float) -> Phase:
        """The phase of a wire code; :attr:`UNKNOWN` for a code that is not one."""
        if not (math.isfinite(code) and float(code).is_integer()):
            return cls.UNKNOWN
        return _PHASES_BY_CODE.get(int(code), cls.UNKNOWN)


_PHASE_CODES = {Phase.IDLE: 0, Phase.TAKEOFF: 1, Phase.MISSION: 2, Phase.HOLD: 3, Phase.LANDING: 4, Phase.LANDED: 5,
                Phase.FAILSAFE: 6, Phase.READY: 7, Phase.DESCEND: 8, Phase.RELEASED: 9, Phase.UNKNOWN: 255}
_PHASES_BY_CODE = {code: phase for phase, code in _PHASE_CODES.items()}


def _vector(value: ArrayLike, size: int, name: str) -> Array:
    vec = np.array(value, dtype=float)
    if vec.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {vec.shape}")
    vec.flags.writeable = False
    return vec


def _optional_std(value: float | None, name: str) -> float | None:
    if value is None:
        return None
    std = float(value)
    if not (math.isfinite(std) and std >= 0.0):
        raise ValueError(f"{name} must be a finite standard deviation >= 0, got {value!r}")
    return std


@dataclass(frozen=True)
class NeighbourState:
    """One vehicle's estimated state, as broadcast.

    Attributes
    ----------
    vehicle_id : int
        Mission vehicle id, 0..254 (system id - 1).
    t_s : float
        Time of the estimate, Unix s.
    pos_enu_m : ndarray, shape (3,)
        Position, ENU world, m (may be non-finite when the estimate has failed).
    vel_enu_m_s : ndarray, shape (3,)
        Velocity, ENU world, m/s.
    radius_m : float
        The vehicle's radius, m.
    quality : int
        Estimator health, -1 (failed) .. 100 (best); 0 means unknown (MAVLink ``ODOMETRY.quality``).
    phase : Phase or str
        What the vehicle is doing (a :class:`Phase` or its value, e.g. ``"mission"``; stored as :class:`Phase`).
    q_enu_flu_wxyz : ndarray, shape (4,), optional
        Attitude FLU -> ENU, if known.
    pos_std_m, vel_std_m_s : float, optional
        Standard deviation of each position / velocity component, if known.

    Raises
    ------
    ValueError
        On an impossible value (id, shape, quality, radius, phase).
    """

    vehicle_id: int
    t_s: float
    pos_enu_m: Array
    vel_enu_m_s: Array
    radius_m: float
    quality: int = 100
    phase: Phase = Phase.MISSION
    q_enu_flu_wxyz: Array | None = None
    pos_std_m: float | None = None
    vel_std_m_s: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.vehicle_id, (int, np.integer)) and 0 <= self.vehicle_id <= MAX_VEHICLE_ID):
            raise ValueError(f"vehicle_id must be an integer 0..{MAX_VEHICLE_ID}, got {self.vehicle_id!r}")
        if not (math.isfinite(self.t_s) and self.t_s >= 0.0):
            raise ValueError(f"t_s must be a finite Unix time, got {self.t_s!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m >= 0.0):
            raise ValueError(f"radius_m must be finite and >= 0, got {self.radius_m!r}")
        if not -1 <= int(self.quality) <= 100:
            raise ValueError(f"quality must be -1..100, got {self.quality!r}")
        set_ = object.__setattr__
        set_(self, "vehicle_id", int(self.vehicle_id))
        set_(self, "t_s", float(self.t_s))
        set_(self, "radius_m", float(self.radius_m))
        set_(self, "quality", int(self.quality))
        set_(self, "phase", Phase(self.phase))
        set_(self, "pos_enu_m", _vector(self.pos_enu_m, 3, "pos_enu_m"))
        set_(self, "vel_enu_m_s", _vector(self.vel_enu_m_s, 3, "vel_enu_m_s"))
        if self.q_enu_flu_wxyz is not None:
            set_(self, "q_enu_flu_wxyz", _vector(self.q_enu_flu_wxyz, 4, "q_enu_flu_wxyz"))
        set_(self, "pos_std_m", _optional_std(self.pos_std_m, "pos_std_m"))
        set_(self, "vel_std_m_s", _optional_std(self.vel_std_m_s, "vel_std_m_s"))


def _covariance(std: float | None) -> list[float]:
    if std is None:
        return [math.nan] + [0.0] * (_COVARIANCE_LEN - 1)
    cov = [0.0] * _COVARIANCE_LEN
    for i in _LINEAR_DIAGONAL:
        cov[i] = std * std
    for i in _ANGULAR_DIAGONAL:
        cov[i] = math.nan
    return cov


def _std_from_covariance(cov: Sequence[float]) -> float | None:
    variances = [float(cov[i]) for i in _LINEAR_DIAGONAL]
    if not all(math.isfinite(v) and v >= 0.0 for v in variances):
        return None
    return math.sqrt(max(variances))


def encode_state(codec: SigningCodec, state: NeighbourState, now_s: float | None = None) -> bytes:
    """One neighbour datagram: the signed ``ODOMETRY`` and ``DEBUG_VECT`` of ``state`` (see the module notes).

    Parameters
    ----------
    codec : SigningCodec
        The sender's codec; its system id must be ``state.vehicle_id + 1``.
    state : NeighbourState
        What to send.
    now_s : float, optional
        Wall clock for the signing timestamp, Unix s; default now.

    Returns
    -------
    bytes
        The datagram.
    """
    if codec.system_id != state.vehicle_id + 1:
        raise ValueError(f"vehicle {state.vehicle_id} is sent with system id {state.vehicle_id + 1}, "
                         f"the codec has {codec.system_id}")
    time_usec = round(state.t_s * 1e6)
    pos_ned = frames.enu_to_ned(state.pos_enu_m)
    vel_ned = frames.enu_to_ned(state.vel_enu_m_s)
    q = _UNKNOWN_QUATERNION if state.q_enu_flu_wxyz is None else frames.quat_enu_flu_to_ned_frd(state.q_enu_flu_wxyz)
    odometry = codec.mav.odometry_encode(
        time_usec, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_NED,
        float(pos_ned[0]), float(pos_ned[1]), float(pos_ned[2]), [float(c) for c in q],
        float(vel_ned[0]), float(vel_ned[1]), float(vel_ned[2]), math.nan, math.nan, math.nan,
        _covariance(state.pos_std_m), _covariance(state.vel_std_m_s), 0, mav.MAV_ESTIMATOR_TYPE_VISION,
        state.quality)
    companion = codec.mav.debug_vect_encode(COMPANION_NAME.encode(), time_usec, state.radius_m,
                                            float(state.phase.code), 0.0)
    return codec.encode(odometry, now_s) + codec.encode(companion, now_s)


def _name_text(name: Any) -> str:
    if isinstance(name, (bytes, bytearray)):
        return bytes(name).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(name)


def decode_states(messages: Iterable[Any], *, default_radius_m: float, counters: Counter[str] | None = None
                  ) -> list[NeighbourState]:
    """The neighbour states in decoded (already verified) messages.

    Parameters
    ----------
    messages : iterable of MAVLink messages
        Typically one datagram's.
    default_radius_m : float
        Radius of a state whose ``ODOMETRY`` has no companion ``DEBUG_VECT`` (same sender, same ``time_usec``).
    counters : Counter, optional
        Incremented: ``states``, ``no_companion``, ``bad_state`` (wrong frame, impossible value),
        ``unknown_phase``, ``ignored`` (other messages, other components).

    Returns
    -------
    list of NeighbourState
    """
    counts: Counter[str] = Counter() if counters is None else counters
    messages = list(messages)
    companions: dict[tuple[int, int, int], Any] = {}
    for msg in messages:
        if msg.get_type() == "DEBUG_VECT" and _name_text(msg.name) == COMPANION_NAME:
            companions[(msg.get_srcSystem(), msg.get_srcComponent(), msg.time_usec)] = msg
    states: list[NeighbourState] = []
    for msg in messages:
        kind = msg.get_type()
        if kind == "DEBUG_VECT" and (msg.get_srcSystem(), msg.get_srcComponent(), msg.time_usec) in companions:
            continue
        if kind != "ODOMETRY" or msg.get_srcComponent() != COMPONENT_ID:
            counts["ignored"] += 1
            continue
        if msg.frame_id != mav.MAV_FRAME_LOCAL_NED or msg.child_frame_id != mav.MAV_FRAME_LOCAL_NED:
            counts["bad_state"] += 1
            continue
        companion = companions.get((msg.get_srcSystem(), msg.get_srcComponent(), msg.time_usec))
        radius_m, phase = default_radius_m, Phase.UNKNOWN
        if companion is None:
            counts["no_companion"] += 1
        else:
            radius_m, phase = float(companion.x), Phase.from_code(float(companion.y))
            if phase is Phase.UNKNOWN and companion.y != Phase.UNKNOWN.code:
                counts["unknown_phase"] += 1
        q = np.array(msg.q, dtype=float)
        norm = float(np.linalg.norm(q)) if np.isfinite(q).all() else 0.0
        try:
            state = NeighbourState(
                vehicle_id=msg.get_srcSystem() - 1, t_s=msg.time_usec * 1e-6,
                pos_enu_m=frames.ned_to_enu([msg.x, msg.y, msg.z]),
                vel_enu_m_s=frames.ned_to_enu([msg.vx, msg.vy, msg.vz]),
                radius_m=radius_m, quality=msg.quality, phase=phase,
                q_enu_flu_wxyz=frames.quat_ned_frd_to_enu_flu(q / norm) if abs(norm - 1.0) < 1e-3 else None,
                pos_std_m=_std_from_covariance(msg.pose_covariance),
                vel_std_m_s=_std_from_covariance(msg.velocity_covariance))
        except ValueError as exc:
            log.debug("neighbour state dropped: %s", exc)
            counts["bad_state"] += 1
            continue
        counts["states"] += 1
        states.append(state)
    return states


# --------------------------------------------------------------------------------------------------------------------
# Who sent it: the pair tags


def seal(codec: SigningCodec, keyring: Keyring, data: bytes, now_s: float | None = None) -> bytes:
    """``data`` followed by the signed ``TUNNEL`` packets that carry its pair tags, one per other team member.

    Parameters
    ----------
    codec : SigningCodec
        The sender's codec; its system id must be the keyring's.
    keyring : Keyring
        The sender's keys.
    data : bytes
        The packets to tag (e.g. :func:`encode_state`'s datagram).
    now_s : float, optional
        Wall clock for the signing timestamp, Unix s; default now.

    Returns
    -------
    bytes
        The datagram.
    """
    if codec.system_id != keyring.system_id:
        raise ValueError(f"the keyring of system {keyring.system_id} cannot tag packets of system {codec.system_id}")
    records = [bytes((peer,)) + tag for peer, tag in keyring.tags(data)]
    tunnels = []
    for first in range(0, len(records), _TAGS_PER_TUNNEL):
        payload = b"".join(records[first:first + _TAGS_PER_TUNNEL])
        msg = codec.mav.tunnel_encode(0, 0, PAIR_TAGS_PAYLOAD_TYPE, len(payload),
                                      list(payload.ljust(_TUNNEL_PAYLOAD_LEN, b"\x00")))
        tunnels.append(codec.encode(msg, now_s))
    return data + b"".join(tunnels)


def is_tag_packet(packet: bytes) -> bool:
    """Whether one MAVLink packet (already framed) is a ``TUNNEL``: the pair tags of a datagram are (read by
    :func:`tag_for`), the other packets are what they tag."""
    return len(packet) > 9 and packet[0] == mav.PROTOCOL_MARKER_V2 \
        and int.from_bytes(packet[7:10], "little") == _TUNNEL_ID


def tag_for(messages: Iterable[Any], receiver_system_id: int) -> bytes | None:
    """The pair tag for ``receiver`` in a datagram's decoded ``TUNNEL`` messages, or ``None`` if it has none."""
    for msg in messages:
        if msg.get_type() != "TUNNEL" or msg.payload_type != PAIR_TAGS_PAYLOAD_TYPE:
            continue
        payload = bytes(msg.payload[:min(int(msg.payload_length), _TUNNEL_PAYLOAD_LEN)])
        for start in range(0, len(payload) - _TAG_RECORD_LEN + 1, _TAG_RECORD_LEN):
            if payload[start] == receiver_system_id:
                return payload[start + 1:start + _TAG_RECORD_LEN]
    return None
