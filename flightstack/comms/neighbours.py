"""The neighbour channel: every vehicle broadcasts its estimated state, signed, and hears the others'.

Each vehicle's onboard process sends its state at the control rate through a :class:`NeighbourChannel` (the
datagrams of :mod:`flightstack.comms.neighbour_wire`), reads the other vehicles' states from it (never blocking)
and keeps them in a :class:`~flightstack.comms.neighbour_table.NeighbourTable`, which hands the NMPC the neighbours
extrapolated to the control step's time. Times are Unix seconds on the vehicles' wall clocks, which must be
NTP-synchronized (a few milliseconds apart at most).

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
The channel runs over Wi-Fi, so a packet counts only when :class:`~flightstack.comms.signing.SignatureVerifier`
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
import os
import socket
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack.comms.mavlink import MavlinkError, TlogWriter, UdpEndpoint, mav
from flightstack.comms.neighbour_wire import COMPONENT_ID, MAX_VEHICLE_ID, NeighbourState, decode_states, encode_state
from flightstack.comms.signing import (
    SIGNING_KEY_LEN,
    SignatureVerifier,
    SigningCodec,
    Verdict,
    packet_signing_time_s,
    split_packets,
)
from flightstack.config import ConfigError, check_numbers

__all__ = [
    "NeighbourChannel",
    "NeighbourChannelConfig",
    "load_signing_key",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

# One signed ODOMETRY (at most 258 bytes) plus one signed DEBUG_VECT (at most 55 bytes) fit in 320 bytes.
_MIN_DATAGRAM_BYTES = 320
#: Verified messages the channel keeps for :meth:`NeighbourChannel.take_commands` (at most ``_MAX_COMMANDS``).
_COMMAND_TYPES = frozenset({"COMMAND_LONG", "COMMAND_ACK"})
_STATE_TYPES = frozenset({"ODOMETRY", "DEBUG_VECT"})  # the two messages of a state, both stamped with its time
_MAX_COMMANDS = 64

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
        check_numbers((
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
        :class:`~flightstack.comms.signing.Verdict` names ``accepted``, ``unsigned``, ``bad_signature``,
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
        check_numbers((("own_id", own_id, lambda v: 0 <= v <= MAX_VEHICLE_ID, f"0..{MAX_VEHICLE_ID}"),),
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
