"""The MAVLink adapter: the only module of flightstack that imports pymavlink.

Everything that crosses a MAVLink link goes through here: encoding and robust decoding of MAVLink 2 packets
(:class:`MavlinkCodec`), non-blocking UDP endpoints (:class:`UdpEndpoint`), ``.tlog`` files (:class:`TlogWriter`),
PX4's byte-wise parameter encoding (:func:`param_to_wire`, :func:`param_from_wire`), PX4's ``custom_mode`` layout
(:func:`px4_custom_mode`, :func:`px4_mode_parts`) and the motion-capture wire format (:func:`encode_mocap_pose`,
:func:`decode_mocap_pose`), which the emulator's mocap publisher and the onboard process's mocap receiver share.

The MAVLink dialect is pymavlink's generated ``common`` module for MAVLink 2 (``pymavlink.dialects.v20.common``),
imported directly so that no ``MAVLINK20`` environment variable is needed and every packet sent is a MAVLink 2
packet. Its message classes, ``*_encode`` methods and enum constants are reachable as :data:`mav` (for example
``mav.MAV_CMD_COMPONENT_ARM_DISARM``), so callers never import pymavlink themselves.

Frames: MAVLink and PX4 use NED world and FRD body frames; the mocap helpers here take and return ENU/FLU values
and convert with :mod:`flightstack.frames`.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import socket
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pymavlink.dialects.v20 import common as _dialect

from flightstack import frames

__all__ = [
    "MOCAP_COMPONENT_ID",
    "MOCAP_SYSTEM_ID",
    "PARAM_TYPE_FLOAT",
    "PARAM_TYPE_INT32",
    "PX4_AUTO_LAND",
    "PX4_AUTO_LOITER",
    "PX4_AUTO_READY",
    "PX4_AUTO_RTL",
    "PX4_AUTO_TAKEOFF",
    "PX4_MAIN_ACRO",
    "PX4_MAIN_ALTCTL",
    "PX4_MAIN_AUTO",
    "PX4_MAIN_MANUAL",
    "PX4_MAIN_OFFBOARD",
    "PX4_MAIN_POSCTL",
    "PX4_MAIN_STABILIZED",
    "DecodeResult",
    "MavlinkCodec",
    "MavlinkError",
    "MocapPose",
    "TlogWriter",
    "UdpEndpoint",
    "decode_mocap_pose",
    "encode_mocap_pose",
    "mav",
    "nan_params",
    "param_from_wire",
    "param_id_text",
    "param_to_wire",
    "px4_custom_mode",
    "px4_mode_parts",
    "read_tlog",
    "unix_time_us",
]

log = logging.getLogger(__name__)

#: The MAVLink 2 ``common`` dialect module: message classes, ``MAV_*`` enum constants.
mav: Any = _dialect

Array = NDArray[np.float64]

PARAM_TYPE_INT32 = _dialect.MAV_PARAM_TYPE_INT32
PARAM_TYPE_FLOAT = _dialect.MAV_PARAM_TYPE_REAL32

# PX4 main modes and AUTO sub-modes (PX4 px4_custom_mode.h).
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6

#: System and component id the motion-capture relay sends ``ATT_POS_MOCAP`` with (not a vehicle's id, not 0,
#: 245 or 255, which MAVSDK treats specially).
MOCAP_SYSTEM_ID = 200
MOCAP_COMPONENT_ID = _dialect.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY

_HEADER_LEN_V1 = 6


class MavlinkError(Exception):
    """A MAVLink link cannot be set up (socket bind, file) or a value cannot be encoded."""


def unix_time_us() -> int:
    """Wall-clock time, microseconds since the Unix epoch."""
    return time.time_ns() // 1000


# --------------------------------------------------------------------------------------------------------------------
# Encoding and decoding


@dataclass
class DecodeResult:
    """What one datagram contained.

    Attributes
    ----------
    messages : list
        Well-formed messages of known types (pymavlink message objects).
    bad : int
        Packets dropped for a bad CRC, a bad length, a bad prefix or a decoding error.
    unknown : int
        Well-framed packets of message ids the dialect does not know (their CRC cannot be checked).
    truncated : int
        1 if the datagram ended inside a packet, else 0.
    """

    messages: list[Any] = field(default_factory=list)
    bad: int = 0
    unknown: int = 0
    truncated: int = 0


class MavlinkCodec:
    """MAVLink 2 encoder and robust datagram decoder for one (system id, component id).

    Parameters
    ----------
    system_id, component_id : int
        Source ids of the packets this codec encodes.

    Notes
    -----
    Each UDP datagram is decoded on its own (the parser is reset before every datagram), so a truncated or corrupt
    datagram never swallows the packets of the next one. Every exception raised by pymavlink while decoding is
    caught and counted; :meth:`decode` never raises.
    """

    def __init__(self, system_id: int, component_id: int) -> None:
        if not (0 < system_id < 256 and 0 <= component_id < 256):
            raise MavlinkError(f"invalid MAVLink ids: system {system_id} (1..255), component {component_id} (0..255)")
        self.system_id = system_id
        self.component_id = component_id
        #: Encoder with the message ``*_encode`` methods (``codec.mav.heartbeat_encode(...)``).
        self.mav: Any = _dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx: Any = _dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx.robust_parsing = True

    def encode(self, msg: Any) -> bytes:
        """Pack ``msg`` as a MAVLink 2 packet with this codec's ids and the next sequence number."""
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def decode(self, data: bytes) -> DecodeResult:
        """Decode every packet of one datagram.

        Parameters
        ----------
        data : bytes
            The datagram.

        Returns
        -------
        DecodeResult
        """
        result = DecodeResult()
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = _HEADER_LEN_V1 + 2
        rx.have_prefix_error = False
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises many kinds on hostile input; none may escape
            log.debug("MAVLink decoder raised %r", exc)
            result.bad += 1
            msgs = []
        for msg in msgs:
            if isinstance(msg, _dialect.MAVLink_bad_data):
                result.bad += 1
            elif isinstance(msg, _dialect.MAVLink_unknown):
                result.unknown += 1
            else:
                result.messages.append(msg)
        try:
            if rx.buf_len() > 0:
                result.truncated = 1
        except Exception:  # pragma: no cover - defensive
            result.truncated = 1
        return result


def nan_params(*values: float) -> list[float]:
    """Seven command parameters: ``values`` followed by NaN for the unset ones (as MAVSDK sends to PX4)."""
    params = [float(v) for v in values]
    return params + [math.nan] * (7 - len(params))


# --------------------------------------------------------------------------------------------------------------------
# PX4 custom mode and parameters


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's ``custom_mode`` word: ``main_mode << 16 | sub_mode << 24`` (little-endian ``px4_custom_mode`` union)."""
    return (int(main_mode) & 0xFF) << 16 | (int(sub_mode) & 0xFF) << 24


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a PX4 ``custom_mode`` word."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def param_to_wire(value: float, param_type: int) -> float:
    """The ``param_value`` float of a parameter in PX4's byte-wise encoding.

    Parameters
    ----------
    value : float
        The parameter's value.
    param_type : int
        ``MAV_PARAM_TYPE_INT32`` (the integer's four bytes are copied into the float field) or
        ``MAV_PARAM_TYPE_REAL32``.

    Returns
    -------
    float
    """
    if param_type == PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    if param_type == PARAM_TYPE_FLOAT:
        return struct.unpack("<f", struct.pack("<f", float(value)))[0]
    raise MavlinkError(f"unsupported parameter type {param_type}; the emulator uses INT32 and REAL32")


def param_from_wire(wire_value: float, param_type: int) -> float:
    """Inverse of :func:`param_to_wire`: an INT32's bytes read back from the float field (as ``float``)."""
    if param_type == PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
    return float(wire_value)


def param_id_text(param_id: Any) -> str:
    """A ``param_id`` field (bytes or text, NUL-padded to 16) as text; undecodable bytes become ``'?'``."""
    if isinstance(param_id, (bytes, bytearray)):
        param_id = bytes(param_id).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(param_id).split("\x00", 1)[0][:16]


# --------------------------------------------------------------------------------------------------------------------
# Sockets and logs


class UdpEndpoint:
    """A non-blocking UDP socket bound to ``(host, port)``.

    Parameters
    ----------
    host : str
        Local address to bind, e.g. ``'127.0.0.1'``.
    port : int
        Local port; 0 picks a free one (see :attr:`address`).

    Raises
    ------
    MavlinkError
        If the socket cannot be bound.
    """

    MAX_DATAGRAM = 65535

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setblocking(False)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise MavlinkError(f"cannot bind UDP {host}:{port}: {exc.strerror or exc}") from None
        self.address: tuple[str, int] = self.sock.getsockname()
        self.send_errors = 0

    def fileno(self) -> int:
        """The socket's file descriptor (for selectors)."""
        return self.sock.fileno()

    def send(self, data: bytes, address: tuple[str, int]) -> bool:
        """Send one datagram; errors (nobody listening, buffer full) are counted, not raised."""
        try:
            self.sock.sendto(data, address)
            return True
        except OSError:
            self.send_errors += 1
            return False

    def receive(self, max_datagrams: int = 256) -> list[tuple[bytes, tuple[str, int]]]:
        """Every datagram waiting (at most ``max_datagrams``), never blocking."""
        out: list[tuple[bytes, tuple[str, int]]] = []
        for _ in range(max_datagrams):
            try:
                data, address = self.sock.recvfrom(self.MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                # A previous send to a closed port comes back as ECONNREFUSED on the next receive (Linux).
                if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET, errno.EHOSTUNREACH, errno.ENETUNREACH):
                    continue
                break
            out.append((data, address))
        return out

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


class TlogWriter:
    """Writes a ``.tlog``: repeated 8-byte big-endian Unix-microsecond timestamp + raw MAVLink packet.

    Parameters
    ----------
    path : str or Path
        The file (created, truncated).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            self._file = self.path.open("wb", buffering=1 << 16)
        except OSError as exc:
            raise MavlinkError(f"cannot write {self.path}: {exc.strerror or exc}") from None
        self.packets = 0

    def write(self, packet: bytes, t_unix_us: int | None = None) -> None:
        """Append one packet (or a datagram of packets) stamped ``t_unix_us`` (default now)."""
        if self._file.closed:
            return
        stamp = unix_time_us() if t_unix_us is None else int(t_unix_us)
        self._file.write(struct.pack(">Q", stamp) + bytes(packet))
        self.packets += 1

    def close(self) -> None:
        """Flush and close."""
        if not self._file.closed:
            self._file.close()


def read_tlog(path: str | os.PathLike[str]) -> list[tuple[int, Any]]:
    """Read a ``.tlog`` back.

    Parameters
    ----------
    path : str or Path
        A file written by :class:`TlogWriter` (or by MAVSDK / MAVProxy).

    Returns
    -------
    list of (int, message)
        Unix-microsecond timestamp and decoded message of every well-formed packet.
    """
    blob = Path(path).read_bytes()
    out: list[tuple[int, Any]] = []
    codec = MavlinkCodec(1, 1)
    i = 0
    while i + 8 + 12 <= len(blob):
        (stamp,) = struct.unpack(">Q", blob[i:i + 8])
        start = i + 8
        if blob[start] == 0xFD:
            length = 12 + blob[start + 1] + (13 if blob[start + 2] & 0x01 else 0)
        elif blob[start] == 0xFE:
            length = 8 + blob[start + 1]
        else:
            break
        out.extend((stamp, msg) for msg in codec.decode(blob[start:start + length]).messages)
        i = start + length
    return out


# --------------------------------------------------------------------------------------------------------------------
# Motion capture wire format


@dataclass(frozen=True)
class MocapPose:
    """One motion-capture sample of one rigid body.

    Attributes
    ----------
    time_usec : int
        Capture timestamp, microseconds on the mocap system's clock.
    pos_enu_m : ndarray, shape (3,)
        Position, ENU world frame, m.
    q_enu_flu_wxyz : ndarray, shape (4,)
        Attitude, FLU body to ENU world, Hamilton ``[w, x, y, z]``.
    """

    time_usec: int
    pos_enu_m: Array
    q_enu_flu_wxyz: Array


def encode_mocap_pose(codec: MavlinkCodec, time_usec: int, pos_enu_m: ArrayLike, q_enu_flu_wxyz: ArrayLike) -> bytes:
    """An ``ATT_POS_MOCAP`` (#138) packet: NED position and FRD->NED quaternion, per the MAVLink definition.

    Parameters
    ----------
    codec : MavlinkCodec
        Encoder (its ids are the mocap relay's).
    time_usec : int
        Capture timestamp, us.
    pos_enu_m : array_like, shape (3,)
        Position, ENU, m.
    q_enu_flu_wxyz : array_like, shape (4,)
        Attitude FLU -> ENU.

    Returns
    -------
    bytes
    """
    pos_ned_m = frames.enu_to_ned(pos_enu_m)
    q_ned_frd = frames.quat_enu_flu_to_ned_frd(q_enu_flu_wxyz)
    msg = codec.mav.att_pos_mocap_encode(int(time_usec), [float(c) for c in q_ned_frd], float(pos_ned_m[0]),
                                         float(pos_ned_m[1]), float(pos_ned_m[2]), [math.nan] + [0.0] * 20)
    return codec.encode(msg)


def decode_mocap_pose(msg: Any) -> MocapPose | None:
    """The pose of an ``ATT_POS_MOCAP`` message in ENU/FLU, or ``None`` if it is not one or is not finite/unit."""
    if msg is None or msg.get_type() != "ATT_POS_MOCAP":
        return None
    pos_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
    q = np.array(msg.q, dtype=float)
    norm = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else 0.0
    if not np.all(np.isfinite(pos_ned)) or abs(norm - 1.0) > 1e-3:
        return None
    return MocapPose(int(msg.time_usec), frames.ned_to_enu(pos_ned), frames.quat_ned_frd_to_enu_flu(q / norm))
