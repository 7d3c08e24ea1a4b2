"""The MAVLink adapter: the only module of flightstack that imports pymavlink (the signing module builds on it).

Everything that crosses a MAVLink link goes through here: encoding and robust decoding of MAVLink 2 packets
(:class:`MavlinkCodec`), non-blocking UDP endpoints (:class:`UdpEndpoint`), ``.tlog`` files (:class:`TlogWriter`),
PX4's byte-wise parameter encoding (:func:`param_to_wire`, :func:`param_from_wire`), PX4's ``custom_mode`` layout
(:func:`px4_custom_mode`, :func:`px4_mode_parts`) and the motion-capture wire format (:func:`encode_mocap_pose`,
:func:`decode_mocap_pose`), which the emulator's mocap publisher and the onboard process's mocap receiver share.
MAVLink 2 signing builds on this module in :mod:`flightstack.comms.signing`.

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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pymavlink.dialects.v20 import common as _dialect

from flightstack import frames
from flightstack.errors import FlightstackError

__all__ = [
    "MOCAP_COMPONENT_ID",
    "MOCAP_SYSTEM_ID",
    "PARAM_TYPE_FLOAT",
    "PARAM_TYPE_INT32",
    "PORT_API_LOCAL",
    "PORT_API_REMOTE",
    "PORT_GCS",
    "PORT_GCS_LOCAL",
    "PORT_MOCAP",
    "PORT_NEIGHBOURS",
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
    "UNKNOWN_COVARIANCE",
    "DecodeResult",
    "MavlinkCodec",
    "MavlinkError",
    "MavlinkLink",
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

# UDP port conventions: PX4 SITL's, plus this project's mocap and neighbour ports. Vehicle ``k`` (mission order)
# adds ``k`` to the per-vehicle ones.
#: Where an autopilot's onboard/API link sends (MAVSDK and MAVROS listen here), per vehicle.
PORT_API_REMOTE = 14540
#: Where ground-station links send (QGroundControl listens here).
PORT_GCS = 14550
#: Local ports of the emulated autopilot's API and ground-station links, per vehicle.
PORT_API_LOCAL = 14580
PORT_GCS_LOCAL = 18570
#: Where mocap poses (ATT_POS_MOCAP) are sent to a vehicle's onboard process, per vehicle.
PORT_MOCAP = 14640
#: The neighbour channel's port (multicast group or peer list base).
PORT_NEIGHBOURS = 14700

#: System and component id the motion-capture relay sends ``ATT_POS_MOCAP`` with (not a vehicle's id, not 0,
#: 245 or 255, which MAVSDK treats specially).
MOCAP_SYSTEM_ID = 200
MOCAP_COMPONENT_ID = _dialect.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY

_HEADER_LEN_V1 = 6
_HEADER_LEN_V2 = 10
_SIGNATURE_BLOCK_LEN = _dialect.MAVLINK_SIGNATURE_BLOCK_LEN  # link id, timestamp, signature
_MARKER_V2 = 0xFD


class MavlinkError(FlightstackError):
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
        """Decode every packet of one datagram (the parser starts afresh, so nothing carries over).

        Parameters
        ----------
        data : bytes
            The datagram.

        Returns
        -------
        DecodeResult
        """
        if _one_v2_packet(data):  # the usual datagram: pymavlink's packet decoder, without its byte-wise framing
            return self._decode_packet(data)
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = _HEADER_LEN_V1 + 2
        rx.have_prefix_error = False
        return self._parse(data, stream=False)

    def _decode_packet(self, packet: bytes) -> DecodeResult:
        """Decode one whole MAVLink 2 packet (CRC and, with signing set up, signature checked) into a result."""
        result = DecodeResult()
        try:
            msg = self._rx.decode(bytearray(packet))
        except Exception as exc:  # a bad CRC, signature or payload: the packet is dropped and counted
            log.debug("MAVLink decoder raised %r", exc)
            result.bad = 1
            return result
        _sort(msg, result)
        return result

    def decode_stream(self, data: bytes) -> DecodeResult:
        """Decode the packets completed by the next chunk of a byte stream (serial, TCP).

        A packet split across chunks is completed by the next call; ``truncated`` stays 0 (an incomplete tail is
        normal on a stream).
        """
        return self._parse(data, stream=True)

    def _parse(self, data: bytes, *, stream: bool) -> DecodeResult:
        result = DecodeResult()
        rx = self._rx
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises many kinds on hostile input; none may escape
            log.debug("MAVLink decoder raised %r", exc)
            result.bad += 1
            msgs = []
            rx.buf = bytearray()
            rx.buf_index = 0
            rx.expected_length = _HEADER_LEN_V1 + 2
        for msg in msgs:
            _sort(msg, result)
        if not stream:
            try:
                if rx.buf_len() > 0:
                    result.truncated = 1
            except Exception:  # pragma: no cover - defensive
                result.truncated = 1
        return result


def _one_v2_packet(data: bytes) -> bool:
    """Whether ``data`` is framed as exactly one MAVLink 2 packet (marker, known incompat flags, its length)."""
    if len(data) < _HEADER_LEN_V2 + 2 or data[0] != _MARKER_V2 or data[2] & ~_dialect.MAVLINK_IFLAG_SIGNED:
        return False
    signature = _SIGNATURE_BLOCK_LEN if data[2] & _dialect.MAVLINK_IFLAG_SIGNED else 0
    return len(data) == _HEADER_LEN_V2 + data[1] + 2 + signature


def _sort(msg: Any, result: DecodeResult) -> None:
    """Count ``msg`` (a pymavlink parse result) as bad, unknown or a message of ``result``."""
    if isinstance(msg, _dialect.MAVLink_bad_data):
        result.bad += 1
    elif isinstance(msg, _dialect.MAVLink_unknown):
        result.unknown += 1
    else:
        result.messages.append(msg)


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
    clock_us : callable, optional
        The clock of the records written without a stamp, Unix us (default the wall clock; a lockstep process
        gives its own).
    """

    def __init__(self, path: str | os.PathLike[str], clock_us: Callable[[], int] | None = None) -> None:
        self.path = Path(path)
        self.clock_us = clock_us or unix_time_us
        try:
            self._file = self.path.open("wb", buffering=1 << 16)
        except OSError as exc:
            raise MavlinkError(f"cannot write {self.path}: {exc.strerror or exc}") from None
        self.packets = 0

    def write(self, packet: bytes, t_unix_us: int | None = None) -> None:
        """Append one packet (or a datagram of packets) stamped ``t_unix_us`` (default now on :attr:`clock_us`)."""
        if self._file.closed:
            return
        stamp = self.clock_us() if t_unix_us is None else int(t_unix_us)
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


_DATAGRAM_SCHEMES = ("udpin:", "udpout:", "udp:", "udpbcast:", "mcast:")
_STREAM_SCHEMES = ("tcp:", "tcpin:")


class MavlinkLink:
    """A MAVLink link opened from a pymavlink connection string, with a robust decoder and a two-way ``.tlog``.

    Parameters
    ----------
    connection : str
        pymavlink connection string: ``udpin:HOST:PORT`` (listen; packets go to the :attr:`MAX_UDP_PEERS` senders
        of MAVLink heard most recently), ``udpout:HOST:PORT`` (send there), ``udpbcast:``, ``mcast:``,
        ``tcp:HOST:PORT``, ``tcpin:HOST:PORT`` or a serial device ``/dev/ttyS1,921600`` (device and baud rate).
    codec : MavlinkCodec
        Encoder and decoder (its ids are ours on this link).
    tlog : TlogWriter or None
        Log of every packet received and sent.

    Raises
    ------
    MavlinkError
        If the connection string is malformed or the link cannot be opened.

    Notes
    -----
    pymavlink's ``mavutil`` only provides the transport here (``recv`` / ``write`` of raw bytes); decoding is
    :class:`MavlinkCodec`'s, per datagram on UDP (a corrupt datagram cannot affect the next) and as a byte stream on
    serial and TCP links. ``mavutil`` is imported on first use, with ``MAVLINK20`` set so its own (unused) parser
    is MAVLink 2.
    """

    #: Most peers a listening UDP link (``udpin:``) sends to: the most recently heard senders of MAVLink.
    MAX_UDP_PEERS = 4

    def __init__(self, connection: str, codec: MavlinkCodec, *, tlog: TlogWriter | None = None) -> None:
        text = str(connection).strip()
        if not text:
            raise MavlinkError("empty MAVLink connection string")
        self.connection = text
        self.codec = codec
        self.tlog = tlog
        self.datagrams = text.startswith(_DATAGRAM_SCHEMES)
        if not self.datagrams and not text.startswith(_STREAM_SCHEMES) and not text.startswith("/"):
            raise MavlinkError(f"unsupported MAVLink connection {text!r}: use udpin:HOST:PORT, udpout:HOST:PORT, "
                               "tcp:HOST:PORT, tcpin:HOST:PORT or a serial device such as /dev/ttyS1,921600")
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        try:
            self._port: Any = mavutil.mavlink_connection(text, source_system=codec.system_id,
                                                         source_component=codec.component_id, autoreconnect=True)
        except Exception as exc:  # socket, serial and value errors of all kinds
            raise MavlinkError(f"cannot open MAVLink link {text!r}: {exc}") from None
        self.rx_bytes = 0
        self.tx_packets = 0
        self.read_errors = 0
        #: Senders not taken as peers of a listening UDP link: their datagram held no MAVLink message, or they
        #: were the least recently heard of more than :attr:`MAX_UDP_PEERS`.
        self.ignored_senders = 0
        self._udp_server = bool(getattr(self._port, "udp_server", False)) and hasattr(self._port, "clients")

    def fileno(self) -> int:
        """The file descriptor to wait on (selectors)."""
        return int(self._port.fd)

    def receive(self, max_reads: int = 1024) -> DecodeResult:
        """Read and decode whatever is waiting, never blocking.

        Returns
        -------
        DecodeResult
            Every message received (in order) and the counters of what was dropped.
        """
        total = DecodeResult()
        for _ in range(max_reads):
            known = set(self._port.clients) if self._udp_server else None
            try:
                data = self._port.recv(4096)
            except OSError as exc:  # a closed peer (ECONNRESET), a vanished serial adapter
                self.read_errors += 1
                log.debug("MAVLink link %s: read error %s", self.connection, exc)
                break
            if not data:
                break
            data = bytes(data if not isinstance(data, str) else data.encode("latin-1"))
            self.rx_bytes += len(data)
            if self.tlog is not None:
                self.tlog.write(data)
            part = self.codec.decode(data) if self.datagrams else self.codec.decode_stream(data)
            if known is not None:
                self._keep_peers(known, bool(part.messages))
            total.messages.extend(part.messages)
            total.bad += part.bad
            total.unknown += part.unknown
            total.truncated += part.truncated
            if not self.datagrams and len(data) < 4096:
                break
        return total

    def _keep_peers(self, known: set[tuple[str, int]], valid: bool) -> None:
        """Bound the peers of a listening UDP link (pymavlink's ``mavudp.clients``, every one of which gets every
        packet sent): a new sender counts only if its datagram held a MAVLink message, and only the
        :attr:`MAX_UDP_PEERS` most recently heard are kept. Without this, every address that ever sent a byte would
        receive every setpoint for the rest of the flight, and a flood of senders would stall the loop."""
        clients: set[tuple[str, int]] = self._port.clients
        alive: dict[tuple[str, int], float] = self._port.clients_last_alive
        if not valid:
            for sender in clients - known:
                clients.discard(sender)
                alive.pop(sender, None)
                self.ignored_senders += 1
        while len(clients) > self.MAX_UDP_PEERS:
            oldest = min(clients, key=lambda address: alive.get(address, -math.inf))
            clients.discard(oldest)
            alive.pop(oldest, None)
            self.ignored_senders += 1

    def send(self, msg: Any) -> bytes:
        """Encode ``msg`` with the codec and send it; returns the packet (send errors are absorbed by pymavlink)."""
        packet = self.codec.encode(msg)
        self.send_packet(packet)
        return packet

    def send_packet(self, packet: bytes) -> None:
        """Send an encoded packet as is."""
        try:
            self._port.write(packet)
        except OSError as exc:
            log.debug("MAVLink link %s: write error %s", self.connection, exc)
            return
        self.tx_packets += 1
        if self.tlog is not None:
            self.tlog.write(packet)

    def close(self) -> None:
        """Close the link and its log."""
        try:
            self._port.close()
        except Exception:  # pragma: no cover - closing twice or a dead serial port
            pass
        if self.tlog is not None:
            self.tlog.close()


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


#: A MAVLink covariance field (21 elements) that says "unknown": NaN first.
UNKNOWN_COVARIANCE: tuple[float, ...] = (math.nan,) + (0.0,) * 20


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
    x, y, z = frames.enu_to_ned(pos_enu_m).tolist()
    q_ned_frd = frames.quat_enu_flu_to_ned_frd(q_enu_flu_wxyz).tolist()
    return codec.encode(codec.mav.att_pos_mocap_encode(int(time_usec), q_ned_frd, x, y, z, UNKNOWN_COVARIANCE))


def decode_mocap_pose(msg: Any) -> MocapPose | None:
    """The pose of an ``ATT_POS_MOCAP`` message in ENU/FLU, or ``None`` if it is not one or is not finite/unit."""
    if msg is None or msg.get_type() != "ATT_POS_MOCAP":
        return None
    if not all(math.isfinite(value) for value in (msg.x, msg.y, msg.z, *msg.q)):
        return None
    q = np.array(msg.q, dtype=float)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:
        return None
    return MocapPose(int(msg.time_usec), frames.ned_to_enu((msg.x, msg.y, msg.z)),
                     frames.quat_ned_frd_to_enu_flu(q / norm))
