"""Neighbour state sharing: every vehicle broadcasts its estimated state, signed, and keeps a table of the others.

Each vehicle's onboard process sends its state at the control rate through a :class:`NeighbourChannel`, reads the
other vehicles' states from it (never blocking) and keeps them in a :class:`NeighbourTable`, which hands the NMPC
the neighbours extrapolated to the control step's time (:meth:`NeighbourTable.others`). Times are Unix seconds on
the vehicles' wall clocks, which must be NTP-synchronized (a few milliseconds apart at most).

Wire format
-----------
One UDP datagram per broadcast holding two standard MAVLink 2 messages of the ``common`` dialect, both **signed**
with the team's shared 32-byte key (:func:`load_signing_key`), source system id = vehicle id + 1, source component
``MAV_COMP_ID_ONBOARD_COMPUTER`` (191):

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

Why two messages: ``ODOMETRY`` has no field for the vehicle's size (nor for what it is doing), and a message of our
own would need a custom dialect that standard tools cannot decode. With two standard messages QGroundControl,
MAVProxy or ``mavlogdump`` read the state from a capture or a ``.tlog``. A datagram whose ``ODOMETRY`` has no
companion is still used, with the channel's ``default_radius_m`` (counted ``no_companion``).

The channel also carries the ground console's signed team start (``COMMAND_LONG``) and the vehicles' answers
(``COMMAND_ACK``, sent back to the start's sender with :meth:`NeighbourChannel.send_message`); the channel verifies
them like the states and keeps them for :meth:`NeighbourChannel.take_commands`. Their meaning is
:mod:`flightstack.comms.team_start`'s.

Keep neighbour traffic away from the autopilot: PX4 fuses every VISION ``ODOMETRY`` it receives as the vehicle's own
pose without looking at the sender's system id, so the neighbour channel has its own port and never shares a PX4
link.

Transports
----------
``mcast:GROUP:PORT[,iface=ADDR]``
    IPv4 multicast: every vehicle binds ``GROUP:PORT`` (``SO_REUSEADDR``/``SO_REUSEPORT``, so several processes of
    one host share it), joins the group on the interface with address ``ADDR`` (default ``0.0.0.0``: the one the
    routing table picks; ``127.0.0.1`` keeps the traffic on the host) and sends to the group with TTL 1 (the lab's
    subnet only) and loopback on (processes of the same host hear each other).
``peers:HOST:PORT,HOST:PORT,...[,bind=HOST:PORT]``
    Unicast to a list of peers, where multicast is not available (some Wi-Fi access points drop or rate-limit it).
    Without ``bind`` the list is the team's, indexed by vehicle id: a vehicle binds the entry of its own id and
    sends to every other entry, so every vehicle can be given the same string. With ``bind`` the vehicle binds that
    address (port 0: any free port) and sends to every listed address.

Security
--------
The channel runs over Wi-Fi, so a packet counts only when :class:`~flightstack.comms.mavlink.SignatureVerifier`
accepts it: signed, signature correct (checked before any state changes), timestamp newer than the last one of its
stream (no replay, no reordering), not more than ``max_stream_age_s`` behind (new stream) nor ``future_tolerance_s``
ahead of the local clock; a state must carry the time it was signed at (within ``state_sign_skew_s``), so that a key
holder cannot stamp one ahead of its packet and shadow the sender's genuine updates. Everything else is dropped and
counted in :attr:`NeighbourChannel.counters`; nothing a datagram contains makes :meth:`NeighbourChannel.poll` raise. The
stream table and the neighbour table are bounded. Make a key with
``python -c "import secrets; print(secrets.token_hex(32))" > team.key`` and keep the file private (mode 600).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import logging
import math
import os
import socket
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack import frames
from flightstack.comms.mavlink import (
    SIGNING_KEY_LEN,
    MavlinkError,
    SignatureVerifier,
    SigningCodec,
    TlogWriter,
    UdpEndpoint,
    Verdict,
    mav,
    packet_signing_time_s,
    split_packets,
)
from flightstack.config import ConfigError, vehicle_name
from flightstack.control.nmpc import Other
from flightstack.enums import TextEnum

__all__ = [
    "COMPANION_NAME",
    "COMPONENT_ID",
    "MAX_VEHICLE_ID",
    "NeighbourChannel",
    "NeighbourChannelConfig",
    "NeighbourReport",
    "NeighbourState",
    "NeighbourStatus",
    "NeighbourTable",
    "Phase",
    "decode_states",
    "encode_state",
    "load_signing_key",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Source component of neighbour packets: ``MAV_COMP_ID_ONBOARD_COMPUTER``.
COMPONENT_ID = mav.MAV_COMP_ID_ONBOARD_COMPUTER
#: ``DEBUG_VECT.name`` of the companion message.
COMPANION_NAME = "FS_NBR"
#: Largest vehicle id (its system id, id + 1, must fit in a byte).
MAX_VEHICLE_ID = 254

# One signed ODOMETRY (at most 258 bytes) plus one signed DEBUG_VECT (at most 55 bytes) fit in 320 bytes.
_MIN_DATAGRAM_BYTES = 320
_UNKNOWN_QUATERNION = (math.nan, 0.0, 0.0, 0.0)
_COVARIANCE_LEN = 21
_LINEAR_DIAGONAL = (0, 6, 11)  # x, y, z variances in a row-major 6x6 upper triangle
_ANGULAR_DIAGONAL = (15, 18, 20)
#: Verified messages the channel keeps for :meth:`NeighbourChannel.take_commands` (at most ``_MAX_COMMANDS``).
_COMMAND_TYPES = frozenset({"COMMAND_LONG", "COMMAND_ACK"})
_STATE_TYPES = frozenset({"ODOMETRY", "DEBUG_VECT"})  # the two messages of a state, both stamped with its time
_MAX_COMMANDS = 64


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
        norm = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else 0.0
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
# Key and channel configuration


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """Read the team's 32-byte MAVLink signing key.

    Parameters
    ----------
    path : str or Path
        A file holding 64 hexadecimal digits (surrounding whitespace allowed) or exactly 32 raw bytes.

    Returns
    -------
    bytes
        The key.

    Raises
    ------
    ConfigError
        If the file cannot be read or does not hold a usable key (wrong length, not hex, all zeros).

    Notes
    -----
    A key file that others can read is accepted with a warning.
    """
    path = Path(path)
    allowed = f"64 hexadecimal digits or {SIGNING_KEY_LEN} raw bytes"
    try:
        blob = path.read_bytes()
        mode = path.stat().st_mode
    except OSError as exc:
        raise ConfigError(f"cannot read the signing key: {exc.strerror or exc}", file=path) from None
    text = blob.strip()
    hex_digits = b"0123456789abcdefABCDEF"
    if len(text) == 2 * SIGNING_KEY_LEN and all(c in hex_digits for c in text):
        key = bytes.fromhex(text.decode("ascii"))
    elif len(blob) == SIGNING_KEY_LEN and not all(c in hex_digits for c in blob):
        key = blob
    else:
        what = f"{len(text)} hexadecimal digits" if text and all(c in hex_digits for c in text) else \
            f"{len(blob)} bytes"
        raise ConfigError(f"not a MAVLink signing key ({what})", file=path, allowed=allowed)
    if not any(key):
        raise ConfigError("an all-zero key disables MAVLink signing", file=path, allowed="a random key")
    if mode & 0o077:
        log.warning("signing key %s can be read by other users (mode %03o); chmod 600 it", path, mode & 0o777)
    return key


def _parse_host_port(text: str, key_path: str) -> tuple[str, int]:
    host, sep, port_text = text.rpartition(":")
    if not sep or not host or not port_text.isdigit():
        raise ConfigError("not an address", key_path=key_path, value=text, allowed="HOST:PORT")
    return host, int(port_text)


def _check_port(port: int, key_path: str, *, allow_zero: bool = False) -> None:
    low = 0 if allow_zero else 1
    if not low <= port <= 65535:
        raise ConfigError("port out of range", key_path=key_path, value=port, allowed=f"{low}..65535")


def _check_ipv4(text: str, key_path: str, *, multicast: bool = False) -> None:
    try:
        address = ipaddress.IPv4Address(text)
    except ValueError:
        raise ConfigError("not an IPv4 address", key_path=key_path, value=text) from None
    if multicast and not address.is_multicast:
        raise ConfigError("not an IPv4 multicast group", key_path=key_path, value=text,
                          allowed="224.0.0.0 .. 239.255.255.255 (e.g. 239.255.145.51)")


def _check_numbers(checks: Iterable[tuple[str, Any, Callable[[Any], bool], str]], *, integer: Sequence[str] = ()
                   ) -> None:
    """Raise a ConfigError for the first ``(key, value, ok, allowed)`` whose value is not a finite number (an integer
    if ``key`` is in ``integer``) or for which ``ok(value)`` is false."""
    for key, value, ok, allowed in checks:
        kinds = (int, np.integer) if key in integer else (int, float, np.integer, np.floating)
        if isinstance(value, bool) or not isinstance(value, kinds) or not math.isfinite(value) or not ok(value):
            raise ConfigError("out of range", key_path=key, value=value, allowed=allowed)


_SPEC_HELP = "mcast:GROUP:PORT[,iface=ADDR] or peers:HOST:PORT,HOST:PORT,...[,bind=HOST:PORT]"


@dataclass(frozen=True)
class NeighbourChannelConfig:
    """Where and how the neighbour datagrams travel (see the module notes for the transports).

    Attributes
    ----------
    transport : str
        ``"mcast"`` or ``"peers"``.
    group : str
        Multicast group (``mcast``).
    port : int
        Multicast port (``mcast``).
    iface : str
        Address of the interface that joins the group and sends to it (``mcast``); ``"0.0.0.0"``: the default one.
    bind : tuple of (str, int) or None
        Local address (``peers``); port 0 picks a free one.
    peers : tuple of (str, int)
        Destinations (``peers``), host names or IPv4 addresses.
    link_id : int
        MAVLink signing link id of this vehicle's stream.
    default_radius_m : float
        Radius of a neighbour whose datagram has no companion ``DEBUG_VECT``, m.
    future_tolerance_s : float
        How far ahead of the local clock a signing timestamp or a state's time may be, s: the bound on the
        companions' clock offsets (``flightstack preflight`` reports signed packets outside it).
    max_stream_age_s : float
        How far behind the local clock the first packet of a stream may be signed, s (older ones are ``too_old``).
    state_sign_skew_s : float
        How far a state's own time may be from the signing time of its packet, s (else ``state_time_mismatch``):
        a sender stamps a state when it signs it, so a state cannot claim another time than its packet's.
    max_streams : int
        Size of the signing stream table.
    max_datagram_bytes : int
        Longer datagrams are dropped unread (counted ``oversized``); at least 320 (one neighbour datagram).
    max_datagrams_per_poll : int
        At most this many datagrams are read by one :meth:`NeighbourChannel.poll`.

    Raises
    ------
    ConfigError
        On an invalid value.
    """

    transport: str
    group: str = ""
    port: int = 0
    iface: str = "0.0.0.0"
    bind: tuple[str, int] | None = None
    peers: tuple[tuple[str, int], ...] = ()
    link_id: int = 0
    default_radius_m: float = 0.2
    future_tolerance_s: float = 0.1
    max_stream_age_s: float = 1.0
    state_sign_skew_s: float = 0.1
    max_streams: int = 256
    max_datagram_bytes: int = 1500
    max_datagrams_per_poll: int = 256

    def __post_init__(self) -> None:
        if self.transport == "mcast":
            _check_ipv4(self.group, "group", multicast=True)
            _check_port(self.port, "port")
            _check_ipv4(self.iface, "iface")
        elif self.transport == "peers":
            if self.bind is None:
                raise ConfigError("the peers transport needs a local address", key_path="bind",
                                  allowed="HOST:PORT")
            _check_port(self.bind[1], "bind", allow_zero=True)
            for i, (host, port) in enumerate(self.peers):
                if not host:
                    raise ConfigError("empty host", key_path=f"peers[{i}]")
                _check_port(port, f"peers[{i}]")
        else:
            raise ConfigError("unknown neighbour transport", key_path="transport", value=self.transport,
                              allowed="'mcast' or 'peers'")
        _check_numbers((
            ("link_id", self.link_id, lambda v: 0 <= v <= 255, "0..255"),
            ("default_radius_m", self.default_radius_m, lambda v: v >= 0.0, ">= 0 m"),
            ("future_tolerance_s", self.future_tolerance_s, lambda v: v >= 0.0, ">= 0 s"),
            ("max_stream_age_s", self.max_stream_age_s, lambda v: v >= 0.0, ">= 0 s"),
            ("state_sign_skew_s", self.state_sign_skew_s, lambda v: v >= 0.0, ">= 0 s"),
            ("max_streams", self.max_streams, lambda v: v >= 1, ">= 1"),
            ("max_datagram_bytes", self.max_datagram_bytes, lambda v: v >= _MIN_DATAGRAM_BYTES,
             f">= {_MIN_DATAGRAM_BYTES}"),
            ("max_datagrams_per_poll", self.max_datagrams_per_poll, lambda v: v >= 1, ">= 1"),
        ), integer=("link_id", "max_streams", "max_datagram_bytes", "max_datagrams_per_poll"))

    @classmethod
    def parse(cls, spec: str, own_id: int, *, key_path: str = "neighbours", **options: Any) -> NeighbourChannelConfig:
        """A configuration from a transport string.

        Parameters
        ----------
        spec : str
            ``mcast:GROUP:PORT[,iface=ADDR]`` or ``peers:HOST:PORT,HOST:PORT,...[,bind=HOST:PORT]``.
        own_id : int
            This vehicle's id: without ``bind``, it picks the vehicle's own entry of the peers list.
        key_path : str, optional
            Where the string came from, for error messages.
        **options
            The other attributes (``link_id``, ``default_radius_m``, ...).

        Returns
        -------
        NeighbourChannelConfig

        Raises
        ------
        ConfigError
            If the string or an option is invalid; the message names ``key_path``.
        """
        scheme, _, rest = spec.partition(":")
        items = [item.strip() for item in rest.split(",")]
        if scheme not in ("mcast", "peers") or not rest or not all(items):
            raise ConfigError("not a neighbour transport", key_path=key_path, value=spec, allowed=_SPEC_HELP)
        settable = {f.name for f in dataclasses.fields(cls)} - {"transport", "group", "port", "iface", "bind", "peers"}
        if set(options) - settable:
            raise ConfigError("unknown option", key_path=key_path, value=sorted(set(options) - settable)[0],
                              allowed=", ".join(sorted(settable)))
        named = dict(item.split("=", 1) for item in items if "=" in item)
        addresses = [_parse_host_port(item, key_path) for item in items if "=" not in item]
        kwargs: dict[str, Any]
        if scheme == "mcast":
            if len(addresses) != 1 or set(named) - {"iface"}:
                raise ConfigError("not a multicast transport", key_path=key_path, value=spec,
                                  allowed="mcast:GROUP:PORT[,iface=ADDR]")
            (group, port), = addresses
            kwargs = {"group": group, "port": port, "iface": named.get("iface", "0.0.0.0")}
        else:
            if not addresses or set(named) - {"bind"}:
                raise ConfigError("not a peers transport", key_path=key_path, value=spec,
                                  allowed="peers:HOST:PORT,HOST:PORT,...[,bind=HOST:PORT]")
            if "bind" in named:
                bind = _parse_host_port(named["bind"], key_path)
                peers = [address for address in addresses if address != bind]
            elif 0 <= own_id < len(addresses):
                bind = addresses[own_id]
                peers = addresses[:own_id] + addresses[own_id + 1:]
            else:
                raise ConfigError(f"no entry for vehicle {own_id} in the peers list ({len(addresses)} entries)",
                                  key_path=key_path, value=spec,
                                  allowed="one HOST:PORT per vehicle id, or a bind=HOST:PORT option")
            kwargs = {"bind": bind, "peers": tuple(peers)}
        try:
            return cls(scheme, **kwargs, **options)
        except ConfigError as exc:
            raise exc._within(key_path) from None


# --------------------------------------------------------------------------------------------------------------------
# The channel


class _MulticastEndpoint(UdpEndpoint):
    """A :class:`UdpEndpoint` bound to an IPv4 multicast group's port and joined to the group.

    TTL 1, loopback on, port shared (``SO_REUSEADDR``/``SO_REUSEPORT``). Binding to the group address (Linux) keeps
    other datagrams to the same port out. Sending and receiving are :class:`UdpEndpoint`'s.
    """

    def __init__(self, group: str, port: int, iface: str) -> None:  # a socket set up before binding: no super()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind((group, port))
            membership = socket.inet_aton(group) + socket.inet_aton(iface)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(iface))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise MavlinkError(f"cannot join multicast {group}:{port} on {iface}: {exc.strerror or exc}") from None
        self.sock = sock
        self.address = sock.getsockname()
        self.send_errors = 0


def _resolve(host: str, port: int) -> tuple[str, int]:
    try:
        return socket.gethostbyname(host), port
    except OSError as exc:
        raise MavlinkError(f"cannot resolve neighbour host {host!r}: {exc}") from None


class NeighbourChannel:
    """Sends this vehicle's state to the team and receives the others' (signed MAVLink 2 over UDP).

    Parameters
    ----------
    config : NeighbourChannelConfig
        Transport and limits.
    own_id : int
        This vehicle's mission id; its packets carry system id ``own_id + 1``.
    key : bytes
        The team's 32-byte signing key (:func:`load_signing_key`).
    tlog : TlogWriter, optional
        Receives every packet sent and every accepted packet received.
    component_id : int, optional
        Source component of the packets sent (the ground console's channel sends as
        ``MAV_COMP_ID_MISSIONPLANNER``).

    Raises
    ------
    ConfigError
        If ``own_id`` is not 0..254.
    MavlinkError
        If the socket cannot be opened, a peer's host name cannot be resolved or the key is unusable.

    Attributes
    ----------
    counters : Counter
        Datagrams: ``rx`` received, ``oversized`` dropped unread, ``tx`` sent, ``send_errors`` (a destination
        could not be sent to). Packets: ``own`` (our system id, skipped unverified), the
        :class:`~flightstack.comms.mavlink.Verdict` names ``accepted``, ``unsigned``, ``bad_signature``,
        ``replayed``, ``too_old``, ``future``, ``malformed`` (also a datagram with bytes that are not a complete
        packet, e.g. truncated), ``undecodable`` (accepted but not a message of the dialect). States: ``states``,
        ``no_companion``, ``bad_state``, ``unknown_phase``, ``future_state`` (state time beyond
        ``future_tolerance_s``), ``state_time_mismatch`` (state time not its packet's signing time), ``ignored``
                (other accepted messages). ``commands``: accepted ``COMMAND_LONG`` and ``COMMAND_ACK`` messages (kept
        for :meth:`take_commands`).
    verifier : SignatureVerifier
        The incoming signature check (``verifier.stream_count`` is the stream table's size).
    """

    def __init__(self, config: NeighbourChannelConfig, own_id: int, key: bytes, tlog: TlogWriter | None = None,
                 *, component_id: int = COMPONENT_ID) -> None:
        _check_numbers((("own_id", own_id, lambda v: 0 <= v <= MAX_VEHICLE_ID, f"0..{MAX_VEHICLE_ID}"),),
                       integer=("own_id",))
        self.config = config
        self.own_id = int(own_id)
        self.system_id = self.own_id + 1
        self.codec = SigningCodec(self.system_id, component_id, key, link_id=config.link_id)
        self.verifier = SignatureVerifier(key, max_streams=config.max_streams, max_behind_s=config.max_stream_age_s,
                                          max_ahead_s=config.future_tolerance_s)
        self.tlog = tlog
        self.counters: Counter[str] = Counter()
        self.commands: deque[tuple[Any, tuple[str, int]]] = deque(maxlen=_MAX_COMMANDS)
        self._reported: set[str] = set()
        if config.transport == "mcast":
            self.endpoint: UdpEndpoint = _MulticastEndpoint(config.group, config.port, config.iface)
            self.destinations = [(config.group, config.port)]
        else:
            assert config.bind is not None  # checked by the config
            self.destinations = [_resolve(host, port) for host, port in config.peers]
            self.endpoint = UdpEndpoint(*config.bind)
        log.info("neighbour channel of vehicle %d on %s:%d -> %s", self.own_id, *self.endpoint.address,
                 ", ".join(f"{h}:{p}" for h, p in self.destinations) or "nobody")

    @property
    def address(self) -> tuple[str, int]:
        """The local address the channel is bound to."""
        return self.endpoint.address

    def fileno(self) -> int:
        """The socket's file descriptor (for selectors)."""
        return self.endpoint.fileno()

    def send(self, state: NeighbourState, now_s: float | None = None) -> bool:
        """Broadcast this vehicle's state (one datagram to every destination).

        Parameters
        ----------
        state : NeighbourState
            Must be this vehicle's (``state.vehicle_id == own_id``).
        now_s : float, optional
            Wall clock for the signing timestamp, Unix s; default now.

        Returns
        -------
        bool
            Whether every destination could be sent to (failures are counted ``send_errors``, never raised).
        """
        if state.vehicle_id != self.own_id:
            raise ValueError(f"channel of vehicle {self.own_id} cannot send the state of vehicle {state.vehicle_id}")
        now_s = time.time() if now_s is None else now_s
        datagram = encode_state(self.codec, state, now_s)
        sent = [self.endpoint.send(datagram, destination) for destination in self.destinations]
        self.counters["tx"] += 1
        if not all(sent):
            self.counters["send_errors"] += sent.count(False)
        if self.tlog is not None:
            for packet in split_packets(datagram)[0]:
                self.tlog.write(packet, round(now_s * 1e6))
        return all(sent)

    def send_message(self, msg: Any, address: tuple[str, int], now_s: float | None = None) -> bool:
        """Sign one message with the channel's identity and send it to one address (a command or its answer).

        Returns
        -------
        bool
            Whether it could be sent (a failure is counted ``send_errors``, never raised).
        """
        now_s = time.time() if now_s is None else now_s
        packet = self.codec.encode(msg, now_s)
        sent = self.endpoint.send(packet, address)
        self.counters["tx_messages"] += 1
        if not sent:
            self.counters["send_errors"] += 1
        if self.tlog is not None:
            self.tlog.write(packet, round(now_s * 1e6))
        return sent

    def take_commands(self) -> list[tuple[Any, tuple[str, int]]]:
        """The verified ``COMMAND_LONG`` and ``COMMAND_ACK`` messages received by :meth:`poll` since the last call,
        each with its sender's address, oldest first (the newest 64 are kept)."""
        taken = list(self.commands)
        self.commands.clear()
        return taken

    def poll(self, now_s: float | None = None) -> list[NeighbourState]:
        """Read every waiting datagram (at most ``max_datagrams_per_poll``) without blocking.

        Parameters
        ----------
        now_s : float, optional
            The local wall clock, Unix s (signing timestamp and state time checks); default now.

        Returns
        -------
        list of NeighbourState
            The states of other vehicles in verified, fresh packets, in arrival order.
        """
        now_s = time.time() if now_s is None else now_s
        states: list[NeighbourState] = []
        for data, sender in self.endpoint.receive(self.config.max_datagrams_per_poll):
            states.extend(self._datagram(data, sender, now_s))
        return states

    def _datagram(self, data: bytes, sender: tuple[str, int], now_s: float) -> list[NeighbourState]:
        counters = self.counters
        counters["rx"] += 1
        if len(data) > self.config.max_datagram_bytes:
            self._reject("oversized", sender)
            return []
        packets, malformed = split_packets(data)
        if malformed or not packets:
            self._reject("malformed", sender)
        messages: list[Any] = []
        for packet in packets:
            if packet[0] == mav.PROTOCOL_MARKER_V2 and len(packet) > 6 and packet[5] == self.system_id:
                counters["own"] += 1
                continue
            verdict = self.verifier.verify(packet, now_s)
            if verdict is not Verdict.ACCEPTED:
                self._reject(verdict.value, sender)
                continue
            counters["accepted"] += 1
            decoded = self.codec.decode(packet).messages
            if not decoded:
                self._reject("undecodable", sender)
                continue
            signed_s = packet_signing_time_s(packet)
            for msg in decoded:
                if msg.get_type() in _STATE_TYPES \
                        and abs(msg.time_usec * 1e-6 - signed_s) > self.config.state_sign_skew_s:
                    if msg.get_type() == "ODOMETRY":
                        self._reject("state_time_mismatch", sender)
                    continue
                messages.append(msg)
            if self.tlog is not None:
                self.tlog.write(packet, round(now_s * 1e6))
        commands = [msg for msg in messages if msg.get_type() in _COMMAND_TYPES]
        if commands:
            counters["commands"] += len(commands)
            self.commands.extend((msg, sender) for msg in commands)
            messages = [msg for msg in messages if msg.get_type() not in _COMMAND_TYPES]
        states = decode_states(messages, default_radius_m=self.config.default_radius_m, counters=counters)
        fresh = [s for s in states if s.t_s <= now_s + self.config.future_tolerance_s]
        if len(fresh) < len(states):
            self._reject("future_state", sender, len(states) - len(fresh))
        return fresh

    def _reject(self, reason: str, sender: tuple[str, int], count: int = 1) -> None:
        self.counters[reason] += count
        if reason not in self._reported:
            self._reported.add(reason)
            log.warning("neighbour channel of vehicle %d: dropping %s traffic from %s:%d (logged once per kind; "
                        "see the channel's counters)", self.own_id, reason, *sender[:2])

    def close(self) -> None:
        """Close the socket."""
        self.endpoint.close()

    def __enter__(self) -> NeighbourChannel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------------------------------
# The neighbour table


class NeighbourStatus(TextEnum):
    """How a neighbour is handed to the controller (see :class:`NeighbourTable`)."""

    #: Extrapolated at constant velocity from its newest good state.
    FRESH = "fresh"
    #: Silent (or estimator failed) for longer than ``stale_after_s``: held in place, radius growing.
    SILENT = "silent"
    #: Silent so long that the radius growth reached its limit: a static obstacle until it talks again.
    HAZARD = "hazard"
    #: Only failed estimates received so far: nothing to hand to the controller.
    NO_STATE = "no_state"


@dataclass(frozen=True)
class NeighbourReport:
    """One neighbour's line of :meth:`NeighbourTable.report`.

    Attributes
    ----------
    vehicle_id : int
        Its id.
    ident : str
        Its name (``Other.ident``).
    status : NeighbourStatus
        Fresh, silent, hazard or no state.
    age_s : float
        Report time minus the time of its newest good state, s (NaN without one).
    heard_age_s : float
        Report time minus the arrival time of its newest state (good or not), s.
    quality : int
        Quality of its newest state.
    phase : Phase
        Phase of its newest state.
    estimator_failed : bool
        Whether its newest state reports a failed estimate.
    radius_m : float
        Radius handed to the controller, m (NaN without a good state).
    radius_growth_m : float
        How much of that is growth for silence, m.
    pos_enu_m : ndarray, shape (3,)
        Position handed to the controller, ENU, m (NaN without a good state).
    updates : int
        States accepted from it.
    """

    vehicle_id: int
    ident: str
    status: NeighbourStatus
    age_s: float
    heard_age_s: float
    quality: int
    phase: Phase
    estimator_failed: bool
    radius_m: float
    radius_growth_m: float
    pos_enu_m: Array
    updates: int

    def as_row(self) -> dict[str, float | int | str | bool]:
        """Flat scalar columns for a run table (``pos_enu_m`` as ``x_m``, ``y_m``, ``z_m``)."""
        return {"vehicle_id": self.vehicle_id, "ident": self.ident, "status": self.status.value,
                "age_s": self.age_s, "heard_age_s": self.heard_age_s, "quality": self.quality,
                "phase": self.phase.value, "estimator_failed": self.estimator_failed, "radius_m": self.radius_m,
                "radius_growth_m": self.radius_growth_m, "x_m": float(self.pos_enu_m[0]),
                "y_m": float(self.pos_enu_m[1]), "z_m": float(self.pos_enu_m[2]), "updates": self.updates}


@dataclass
class _Entry:
    newest: NeighbourState
    heard_s: float
    good: NeighbourState | None = None
    updates: int = 0
    status: NeighbourStatus | None = None  # as last evaluated, for logging transitions


@dataclass(frozen=True)
class _View:
    status: NeighbourStatus
    pos_enu_m: Array
    vel_enu_m_s: Array
    radius_m: float
    growth_m: float
    age_s: float


_NAN3 = np.full(3, math.nan)
_NAN3.flags.writeable = False
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


class NeighbourTable:
    """The other vehicles' newest states, handed to the controller extrapolated to the control step's time.

    Parameters
    ----------
    own_id : int
        This vehicle's id (its own states are ignored).
    v_max_m_s : float
        Speed bound of every vehicle, m/s: how fast a silent neighbour's reachable set grows.
    stale_after_s : float, optional
        A neighbour whose newest good state is older than this is silent.
    max_radius_growth_m : float, optional
        Growth limit of a silent neighbour's radius; reaching it makes the neighbour a hazard.
    max_neighbours : int, optional
        Table size; states of further vehicles are dropped (counted ``full``), never an entry already there.
    allowed_ids : iterable of int, optional
        The mission's vehicle ids; states of other ids are dropped (counted ``not_allowed``).
    min_quality : int, optional
        A state whose quality is below this (``-1``, failed, always is) or whose position or velocity is not finite
        counts as a failed estimate.

    Raises
    ------
    ConfigError
        On an out-of-range parameter.

    Notes
    -----
    With ``age = t - t_good`` (``t_good`` the time of the newest good state), ``T = stale_after_s``,
    ``G = max_radius_growth_m``, :meth:`others` gives

    * ``age <= T`` (fresh): position ``p + v age``, velocity ``v``, radius ``r``;
    * ``age > T`` (silent): position ``p + v T``, velocity 0, radius ``r + min(v_max (age - T), G)``: the ball the
      neighbour can have reached flying at most at ``v_max`` since it was last extrapolated;
    * once ``v_max (age - T) >= G`` (hazard): the same, kept until a newer good state arrives.

    A neighbour that reports a failed estimate is handled as silent from its last good state. A warning is logged
    when a neighbour turns silent, when it becomes a hazard and when it reports a failed estimate; recovery is
    logged at info level.

    Attributes
    ----------
    counters : Counter
        ``accepted``, ``failed`` (accepted states with a failed estimate), ``older`` (not newer than the newest),
        ``own``, ``not_allowed``, ``full``.
    """

    def __init__(self, own_id: int, v_max_m_s: float, *, stale_after_s: float = 0.25,
                 max_radius_growth_m: float = 1.0, max_neighbours: int = 64,
                 allowed_ids: Iterable[int] | None = None, min_quality: int = 0) -> None:
        _check_numbers((
            ("own_id", own_id, lambda v: 0 <= v <= MAX_VEHICLE_ID, f"0..{MAX_VEHICLE_ID}"),
            ("v_max_m_s", v_max_m_s, lambda v: v > 0.0, "> 0 m/s"),
            ("stale_after_s", stale_after_s, lambda v: v >= 0.0, ">= 0 s"),
            ("max_radius_growth_m", max_radius_growth_m, lambda v: v >= 0.0, ">= 0 m"),
            ("max_neighbours", max_neighbours, lambda v: v >= 1, ">= 1"),
            ("min_quality", min_quality, lambda v: 0 <= v <= 100, "0..100"),
        ), integer=("own_id", "max_neighbours", "min_quality"))
        self.own_id = int(own_id)
        self.v_max_m_s = float(v_max_m_s)
        self.stale_after_s = float(stale_after_s)
        self.max_radius_growth_m = float(max_radius_growth_m)
        self.max_neighbours = int(max_neighbours)
        self.allowed_ids = None if allowed_ids is None else frozenset(int(i) for i in allowed_ids)
        self.min_quality = int(min_quality)
        self.counters: Counter[str] = Counter()
        self._entries: dict[int, _Entry] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, vehicle_id: object) -> bool:
        return vehicle_id in self._entries

    def _is_good(self, state: NeighbourState) -> bool:
        return (state.quality >= 0 and state.quality >= self.min_quality
                and bool(np.all(np.isfinite(state.pos_enu_m)) and np.all(np.isfinite(state.vel_enu_m_s))))

    def update(self, state: NeighbourState, now_s: float) -> bool:
        """Take a received state.

        Parameters
        ----------
        state : NeighbourState
            A neighbour's state.
        now_s : float
            Arrival time (local wall clock), Unix s.

        Returns
        -------
        bool
            Whether it was kept (the newest of an allowed neighbour other than this vehicle).
        """
        vid = state.vehicle_id
        entry = self._entries.get(vid)
        if vid == self.own_id:
            reason = "own"
        elif self.allowed_ids is not None and vid not in self.allowed_ids:
            reason = "not_allowed"
        elif entry is None and len(self._entries) >= self.max_neighbours:
            reason = "full"
            if self.counters[reason] == 0:
                log.warning("neighbour table full (%d entries): dropping vehicle %d", self.max_neighbours, vid)
        elif entry is not None and state.t_s <= entry.newest.t_s:
            reason = "older"
        else:
            reason = ""
        if reason:
            self.counters[reason] += 1
            return False
        good = self._is_good(state)
        if entry is None:
            entry = self._entries[vid] = _Entry(newest=state, heard_s=now_s)
            log.info("new neighbour %s", vehicle_name(vid))
        elif not good and self._is_good(entry.newest):
            log.warning("neighbour %s reports a failed estimate (quality %d): held like a silent one from its last "
                        "good state", vehicle_name(vid), state.quality)
        entry.newest, entry.heard_s = state, now_s
        entry.updates += 1
        if good:
            entry.good = state
        else:
            self.counters["failed"] += 1
        self.counters["accepted"] += 1
        return True

    def _view(self, vid: int, entry: _Entry, t_s: float) -> _View:
        good = entry.good
        if good is None:
            view = _View(NeighbourStatus.NO_STATE, _NAN3, _NAN3, math.nan, 0.0, math.nan)
        else:
            age = t_s - good.t_s
            if age <= self.stale_after_s:
                view = _View(NeighbourStatus.FRESH, good.pos_enu_m + good.vel_enu_m_s * age, good.vel_enu_m_s,
                             good.radius_m, 0.0, age)
            else:
                unbounded = self.v_max_m_s * (age - self.stale_after_s)
                growth = min(unbounded, self.max_radius_growth_m)
                status = NeighbourStatus.HAZARD if unbounded >= self.max_radius_growth_m else NeighbourStatus.SILENT
                view = _View(status, good.pos_enu_m + good.vel_enu_m_s * self.stale_after_s, _ZERO3,
                             good.radius_m + growth, growth, age)
        self._log_transition(vid, entry, view)
        return view

    def _log_transition(self, vid: int, entry: _Entry, view: _View) -> None:
        previous, entry.status = entry.status, view.status
        if previous is view.status or (previous is None and view.status is NeighbourStatus.FRESH):
            return
        name = vehicle_name(vid)
        if view.status is NeighbourStatus.SILENT:
            log.warning("neighbour %s silent for %.2f s: held at its extrapolated position, radius growing at "
                        "%.2f m/s", name, view.age_s, self.v_max_m_s)
        elif view.status is NeighbourStatus.HAZARD:
            log.warning("neighbour %s silent for %.2f s: now a hazard at %s with radius %.2f m until it talks again",
                        name, view.age_s, np.round(view.pos_enu_m, 2).tolist(), view.radius_m)
        elif view.status is NeighbourStatus.FRESH:
            log.info("neighbour %s fresh (newest good state %.2f s old)", name, view.age_s)

    def others(self, t_s: float) -> list[Other]:
        """The neighbours as the controller sees them at ``t_s`` (see the class notes), by vehicle id.

        Parameters
        ----------
        t_s : float
            Time of the control step, Unix s.

        Returns
        -------
        list of Other
            Quadrotors named :func:`~flightstack.config.vehicle_name`; neighbours without a good state are
            left out.
        """
        out: list[Other] = []
        for vid in sorted(self._entries):
            view = self._view(vid, self._entries[vid], t_s)
            if view.status is not NeighbourStatus.NO_STATE:
                out.append(Other(pos_enu_m=view.pos_enu_m, vel_enu_m_s=view.vel_enu_m_s, radius_m=view.radius_m,
                                 is_quadrotor=True, ident=vehicle_name(vid)))
        return out

    def report(self, t_s: float) -> list[NeighbourReport]:
        """Every neighbour's status at ``t_s``, by vehicle id, for logs and the run table."""
        out: list[NeighbourReport] = []
        for vid in sorted(self._entries):
            entry = self._entries[vid]
            view = self._view(vid, entry, t_s)
            out.append(NeighbourReport(
                vehicle_id=vid, ident=vehicle_name(vid), status=view.status, age_s=view.age_s,
                heard_age_s=t_s - entry.heard_s, quality=entry.newest.quality, phase=entry.newest.phase,
                estimator_failed=not self._is_good(entry.newest), radius_m=view.radius_m,
                radius_growth_m=view.growth_m, pos_enu_m=view.pos_enu_m, updates=entry.updates))
        return out
