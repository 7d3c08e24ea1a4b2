"""The MAVLink adapter: the only module of flightstack that imports pymavlink.

Everything that crosses a MAVLink link goes through here: encoding and robust decoding of MAVLink 2 packets
(:class:`MavlinkCodec`), non-blocking UDP endpoints (:class:`UdpEndpoint`), ``.tlog`` files (:class:`TlogWriter`),
PX4's byte-wise parameter encoding (:func:`param_to_wire`, :func:`param_from_wire`), PX4's ``custom_mode`` layout
(:func:`px4_custom_mode`, :func:`px4_mode_parts`) and the motion-capture wire format (:func:`encode_mocap_pose`,
:func:`decode_mocap_pose`), which the emulator's mocap publisher and the onboard process's mocap receiver share,
and MAVLink 2 signing (:class:`SigningCodec` signs, :class:`SignatureVerifier` checks incoming packets; see the
"MAVLink 2 signing" section for why pymavlink's own check is not used).

The MAVLink dialect is pymavlink's generated ``common`` module for MAVLink 2 (``pymavlink.dialects.v20.common``),
imported directly so that no ``MAVLINK20`` environment variable is needed and every packet sent is a MAVLink 2
packet. Its message classes, ``*_encode`` methods and enum constants are reachable as :data:`mav` (for example
``mav.MAV_CMD_COMPONENT_ARM_DISARM``), so callers never import pymavlink themselves.

Frames: MAVLink and PX4 use NED world and FRD body frames; the mocap helpers here take and return ENU/FLU values
and convert with :mod:`flightstack.frames`.
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import logging
import math
import os
import socket
import struct
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pymavlink.dialects.v20 import common as _dialect

from flightstack import frames
from flightstack.enums import TextEnum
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
    "SIGNATURE_BLOCK_LEN",
    "SIGNING_EPOCH_UNIX_S",
    "SIGNING_KEY_LEN",
    "SIGNING_TICKS_PER_S",
    "UNKNOWN_COVARIANCE",
    "DecodeResult",
    "MavlinkCodec",
    "MavlinkError",
    "MavlinkLink",
    "MocapPose",
    "SignatureVerifier",
    "SigningCodec",
    "TlogWriter",
    "UdpEndpoint",
    "Verdict",
    "decode_mocap_pose",
    "encode_mocap_pose",
    "mav",
    "nan_params",
    "packet_signing_time_s",
    "param_from_wire",
    "param_id_text",
    "param_to_wire",
    "px4_custom_mode",
    "px4_mode_parts",
    "read_tlog",
    "signing_timestamp",
    "split_packets",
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
_SIGNATURE_LEN = 13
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
    signature = _SIGNATURE_LEN if data[2] & _dialect.MAVLINK_IFLAG_SIGNED else 0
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
    pos_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
    q = np.array(msg.q, dtype=float)
    norm = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else 0.0
    if not np.all(np.isfinite(pos_ned)) or abs(norm - 1.0) > 1e-3:
        return None
    return MocapPose(int(msg.time_usec), frames.ned_to_enu(pos_ned), frames.quat_ned_frd_to_enu_flu(q / norm))


# --------------------------------------------------------------------------------------------------------------------
# MAVLink 2 signing
#
# Frame of a signed MAVLink 2 packet: header (10 bytes, incompat flag 0x01 set) + payload + CRC (2) + signature block
# (13) = link id (1) + timestamp (6, little-endian, 10 us units since 2015-01-01 00:00 UTC) + signature (6) = the first
# 48 bits of sha256(key + every byte of the packet before the signature). Outgoing packets are signed by pymavlink's
# own signing support (``MAVLink.signing``) in :class:`SigningCodec`. Incoming packets are verified here, by
# :class:`SignatureVerifier`, and not by pymavlink's ``check_signature``: pymavlink 2.4.50 stores a stream's timestamp
# before it compares the signature, so one forged packet with a far-future timestamp locks the real sender out.
#
# What pymavlink does with a signed packet when its parser has no key (``signing.secret_key is None``, as in every
# :class:`MavlinkCodec`): it skips the 13-byte signature block when it frames and CRC-checks the packet and returns
# the message with ``_signed = False``; the signature is not looked at. So a tampered signature decodes just as well,
# and every packet must go through :meth:`SignatureVerifier.verify` first and be decoded only if it is accepted.

#: Length of a MAVLink 2 signing key, bytes.
SIGNING_KEY_LEN = 32
#: Signature block of a signed packet: link id (1) + timestamp (6) + signature (6).
SIGNATURE_BLOCK_LEN = _dialect.MAVLINK_SIGNATURE_BLOCK_LEN
#: The signing timestamp's epoch, 2015-01-01 00:00:00 UTC, in Unix seconds.
SIGNING_EPOCH_UNIX_S = 1420070400
#: Signing timestamp units per second (10 us units).
SIGNING_TICKS_PER_S = 100_000

_HEADER_LEN_V2 = 10
_CRC_LEN = 2
_SIGNATURE_LEN = 6
_IFLAG_SIGNED = _dialect.MAVLINK_IFLAG_SIGNED
_MAGIC_V1 = _dialect.PROTOCOL_MARKER_V1
_MAGIC_V2 = _dialect.PROTOCOL_MARKER_V2


def signing_timestamp(unix_s: float) -> int:
    """The MAVLink signing timestamp of a Unix time: 10 us units since 2015-01-01 00:00 UTC (never negative)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S))


def packet_signing_time_s(packet: bytes) -> float:
    """The signing timestamp of one signed MAVLink 2 packet (already verified), as Unix seconds."""
    block = len(packet) - SIGNATURE_BLOCK_LEN
    return int.from_bytes(packet[block + 1:block + 7], "little") / SIGNING_TICKS_PER_S + SIGNING_EPOCH_UNIX_S


def _check_key(key: bytes) -> bytes:
    key = bytes(key)
    if len(key) != SIGNING_KEY_LEN:
        raise MavlinkError(f"a MAVLink signing key has {SIGNING_KEY_LEN} bytes, got {len(key)}")
    if not any(key):
        raise MavlinkError("an all-zero MAVLink signing key means 'signing disabled'; use a random key")
    return key


class SigningCodec(MavlinkCodec):
    """A :class:`MavlinkCodec` whose encoded packets are all signed.

    Parameters
    ----------
    system_id, component_id : int
        Source ids.
    key : bytes
        The 32-byte secret key.
    link_id : int, optional
        The signing link id (0..255); one stream is ``(link_id, system_id, component_id)``.

    Notes
    -----
    Signing is pymavlink's (``MAVLink.signing`` with ``sign_outgoing``); the codec only keeps the timestamp right:
    before each packet it is raised to the wall clock, ``max(now, last + 1)``, so it follows the clock, increases
    strictly even when packets are sent within one 10 us tick, and a restarted process starts above every
    timestamp it sent before (unless the wall clock stepped backwards meanwhile: receivers then drop its packets
    as replays until the clock has caught up). :meth:`decode` is the plain, unverifying decoder (see
    :class:`SignatureVerifier`).
    """

    def __init__(self, system_id: int, component_id: int, key: bytes, link_id: int = 0) -> None:
        super().__init__(system_id, component_id)
        if not 0 <= link_id < 256:
            raise MavlinkError(f"invalid MAVLink signing link id {link_id} (0..255)")
        signing = self.mav.signing
        signing.secret_key = _check_key(key)
        signing.link_id = int(link_id)
        signing.sign_outgoing = True
        signing.timestamp = 0

    @property
    def timestamp(self) -> int:
        """The signing timestamp the next packet gets at the latest (10 us units since 2015)."""
        return int(self.mav.signing.timestamp)

    def encode(self, msg: Any, now_s: float | None = None) -> bytes:
        """Pack and sign ``msg``.

        Parameters
        ----------
        msg : MAVLink message
            From ``codec.mav.<name>_encode(...)``.
        now_s : float, optional
            Wall-clock Unix time for the signing timestamp; default now.

        Returns
        -------
        bytes
            The signed packet.
        """
        signing = self.mav.signing
        signing.timestamp = max(signing.timestamp, signing_timestamp(time.time() if now_s is None else now_s))
        return super().encode(msg)


def split_packets(datagram: bytes) -> tuple[list[bytes], bool]:
    """Cut a datagram into MAVLink packets by their framing (no CRC or signature check).

    Parameters
    ----------
    datagram : bytes
        One UDP datagram.

    Returns
    -------
    packets : list of bytes
        The complete MAVLink 1 and 2 frames found from the start, in order.
    malformed : bool
        Whether bytes were left that are not a complete frame (garbage or a truncated packet); framing stops there.
    """
    packets: list[bytes] = []
    i, n = 0, len(datagram)
    while i < n:
        magic = datagram[i]
        if magic == _MAGIC_V2 and i + 3 <= n:
            length = _HEADER_LEN_V2 + datagram[i + 1] + _CRC_LEN
            if datagram[i + 2] & _IFLAG_SIGNED:
                length += SIGNATURE_BLOCK_LEN
        elif magic == _MAGIC_V1 and i + 2 <= n:
            length = _HEADER_LEN_V1 + datagram[i + 1] + _CRC_LEN
        else:
            return packets, True
        if i + length > n:
            return packets, True
        packets.append(bytes(datagram[i:i + length]))
        i += length
    return packets, False


class Verdict(TextEnum):
    """What :meth:`SignatureVerifier.verify` decided about a packet (the values double as counter names)."""

    ACCEPTED = "accepted"
    #: A MAVLink 1 packet or a MAVLink 2 packet without the signed flag.
    UNSIGNED = "unsigned"
    #: Signed, but not with our key (or altered).
    BAD_SIGNATURE = "bad_signature"
    #: Correctly signed, but not newer than the last accepted packet of its stream (replay or reordering).
    REPLAYED = "replayed"
    #: Correctly signed, first packet of a stream, more than ``max_behind_s`` behind the local clock.
    TOO_OLD = "too_old"
    #: Correctly signed, more than ``max_ahead_s`` ahead of the local clock.
    FUTURE = "future"
    #: Not one well-framed MAVLink 2 packet.
    MALFORMED = "malformed"


class SignatureVerifier:
    """Checks the signature and timestamp of incoming signed MAVLink 2 packets, one stream table per link.

    Parameters
    ----------
    key : bytes
        The shared 32-byte secret key.
    max_streams : int, optional
        Size of the stream table (least recently accepted streams are forgotten first).
    max_behind_s : float, optional
        How far behind the local clock the first packet of a stream may be (MAVLink: one minute).
    max_ahead_s : float, optional
        How far ahead of the local clock any packet may be.

    Notes
    -----
    Rules, in order, for each packet (:meth:`verify`); nothing is changed before the signature has been checked:

    1. A MAVLink 2 frame whose length matches its header, else ``MALFORMED``; the signed flag must be set, else
       ``UNSIGNED`` (MAVLink 1 packets cannot be signed).
    2. ``sha256(key + packet[:-6])[:6] == packet[-6:]``, compared in constant time (``hmac.compare_digest``),
       else ``BAD_SIGNATURE``.
    3. Timestamp at most ``max_ahead_s`` ahead of the local clock, else ``FUTURE``. Without this bound a stolen key
       is not needed for harm, but a key holder with a wrong clock would lock its own stream for the future.
    4. Stream ``(link_id, system_id, component_id)`` known: timestamp strictly greater than its last one, else
       ``REPLAYED``. New stream: timestamp at most ``max_behind_s`` behind the local clock, else ``TOO_OLD``, and
       greater than every timestamp of a stream forgotten by the bounded table, else ``REPLAYED`` (so evicting a
       stream does not reopen it to replays of its old packets).
    5. Accepted: the stream's timestamp is stored and the stream becomes the most recently used.

    Only correctly signed packets can create streams, so without the key a flood cannot fill or churn the table;
    with the key, the table stays at ``max_streams`` entries.
    """

    def __init__(self, key: bytes, *, max_streams: int = 256, max_behind_s: float = 60.0,
                 max_ahead_s: float = 5.0) -> None:
        if max_streams < 1:
            raise MavlinkError(f"the stream table needs at least one entry, got max_streams={max_streams}")
        if not (max_behind_s >= 0.0 and max_ahead_s >= 0.0):
            raise MavlinkError(f"signing time tolerances must be >= 0 s, got {max_behind_s}, {max_ahead_s}")
        self._key = _check_key(key)
        self.max_streams = int(max_streams)
        self._max_behind = int(max_behind_s * SIGNING_TICKS_PER_S)
        self._max_ahead = int(max_ahead_s * SIGNING_TICKS_PER_S)
        self._streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self._evicted_max = -1
        #: Streams forgotten because the table was full.
        self.evicted = 0

    @property
    def stream_count(self) -> int:
        """Number of streams in the table (at most ``max_streams``)."""
        return len(self._streams)

    def stream_timestamp(self, link_id: int, system_id: int, component_id: int) -> int | None:
        """Last accepted timestamp of a stream, or ``None`` if it is not in the table."""
        return self._streams.get((link_id, system_id, component_id))

    def verify(self, packet: bytes, now_s: float) -> Verdict:
        """Check one packet (see the class notes for the rules).

        Parameters
        ----------
        packet : bytes
            Exactly one MAVLink frame (see :func:`split_packets`).
        now_s : float
            The local wall clock, Unix seconds.

        Returns
        -------
        Verdict
        """
        n = len(packet)
        if n < 1 or packet[0] not in (_MAGIC_V1, _MAGIC_V2):
            return Verdict.MALFORMED
        if packet[0] == _MAGIC_V1:
            return Verdict.UNSIGNED
        if n < _HEADER_LEN_V2:
            return Verdict.MALFORMED
        if not packet[2] & _IFLAG_SIGNED:
            return Verdict.UNSIGNED
        if n != _HEADER_LEN_V2 + packet[1] + _CRC_LEN + SIGNATURE_BLOCK_LEN:
            return Verdict.MALFORMED
        digest = hashlib.sha256(self._key + packet[:-_SIGNATURE_LEN]).digest()[:_SIGNATURE_LEN]
        if not hmac.compare_digest(digest, packet[-_SIGNATURE_LEN:]):
            return Verdict.BAD_SIGNATURE
        block = n - SIGNATURE_BLOCK_LEN
        timestamp = int.from_bytes(packet[block + 1:block + 7], "little")
        now = signing_timestamp(now_s)
        if timestamp > now + self._max_ahead:
            return Verdict.FUTURE
        stream = (packet[block], packet[5], packet[6])
        last = self._streams.get(stream)
        if last is not None:
            if timestamp <= last:
                return Verdict.REPLAYED
        elif timestamp + self._max_behind < now:
            return Verdict.TOO_OLD
        elif timestamp <= self._evicted_max:
            return Verdict.REPLAYED
        self._streams[stream] = timestamp
        self._streams.move_to_end(stream)
        while len(self._streams) > self.max_streams:
            _, forgotten = self._streams.popitem(last=False)
            self._evicted_max = max(self._evicted_max, forgotten)
            self.evicted += 1
        return Verdict.ACCEPTED
