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
The channel runs over Wi-Fi, so a datagram counts only when it passes two checks. Every packet must be signed with
the team's MAVLink signing key and pass :class:`~flightstack.comms.signing.SignatureVerifier`: signature correct,
timestamp newer than the last one of its stream (no replay, no reordering), not more than ``max_stream_age_s``
behind (new stream) nor ``future_tolerance_s`` ahead of the local clock. And the datagram must carry the pair tag
its sender made for this receiver (:mod:`flightstack.comms.keys`), so that no team member can speak as another:
nothing is stored, not even a stream's timestamp, before the tag has been checked. A state must carry the time it
was signed at (within ``state_sign_skew_s``), so that a sender cannot stamp one ahead of its packet and shadow its
own later updates; a team start is taken from the console's keyring only. Everything else is dropped and counted
in :attr:`NeighbourChannel.counters`; nothing a datagram contains makes :meth:`NeighbourChannel.poll` raise. The
stream table and the neighbour table are bounded. ``flightstack keys make`` writes the team's keyrings.
"""


from __future__ import annotations

import dataclasses
import ipaddress
import logging
import math
import socket
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack.comms.keys import Keyring
from flightstack.comms.mavlink import MavlinkError, TlogWriter, UdpEndpoint, mav
from flightstack.comms.neighbour_wire import (
    COMPONENT_ID,
    MAX_VEHICLE_ID,
    NeighbourState,
    decode_states,
    encode_state,
    is_tag_packet,
    seal,
    tag_for,
)
from flightstack.comms.signing import SignatureVerifier, SigningCodec, Verdict, packet_signing_time_s, split_packets
from flightstack.config import ConfigError, check_numbers

__all__ = [
    "COUNTER_NAMES",
    "NeighbourChannel",
    "NeighbourChannelConfig",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

# One signed ODOMETRY (at most 258 bytes), one signed DEBUG_VECT (at most 55 bytes) and one signed TUNNEL of pair
# tags (at most 158 bytes) fit in 480 bytes.
_MIN_DATAGRAM_BYTES = 480
#: Verified messages the channel keeps for :meth:`NeighbourChannel.take_commands` (at most ``_MAX_COMMANDS``).
_COMMAND_TYPES = frozenset({"COMMAND_LONG", "COMMAND_ACK"})
_STATE_TYPES = frozenset({"ODOMETRY", "DEBUG_VECT"})  # the two messages of a state, both stamped with its time
_MAX_COMMANDS = 64
#: Every counter of a channel, reported from the start with its zeros (a count that is not there was never made,
#: which a check must not read as 0).
COUNTER_NAMES = (
    "rx", "oversized", "tx", "tx_messages", "send_errors", "own", *(v.value for v in Verdict), "undecodable",
    "authenticated", "untagged", "bad_tag", "unknown_sender", "mixed_senders", "command_not_from_console",
    "states", "no_companion", "bad_state", "unknown_phase", "future_state", "state_time_mismatch", "ignored",
    "commands")

# --------------------------------------------------------------------------------------------------------------------
# Channel configuration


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
        How far ahead of the local clock a signing timestamp or a state's time may be, s: the bound on two
        companions' clock offset. ``flightstack preflight`` fails a companion whose clock is more than the site's
        ``clock.max_offset_s`` (5 ms by default) off the ground PC's, so two differ by 10 ms at most; the rest is
        margin. It reports signed packets outside the window.
    max_stream_age_s : float
        How far behind the local clock the first packet of a stream may be signed, s (older ones are ``too_old``):
        the clock window plus the longest delivery time a first packet may take (a recorded packet of a stream
        the receiver has no record of, e.g. after its restart, is older than that).
    state_sign_skew_s : float
        How far a state's own time may be from the signing time of its packet, s (else ``state_time_mismatch``):
        a sender stamps a state when it signs it, so a state cannot claim another time than its packet's.
    max_streams : int
        Size of the signing stream table.
    max_datagram_bytes : int
        Longer datagrams are dropped unread (counted ``oversized``); at least 480 (a state of a team of 15).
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
    future_tolerance_s: float = 0.05
    max_stream_age_s: float = 0.25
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
    keyring : Keyring
        This member's keys (:func:`~flightstack.comms.keys.load_keyring`); its system id must be ``own_id + 1``.
    tlog : TlogWriter, optional
        Receives every packet sent and every accepted packet received.
    component_id : int, optional
        Source component of the packets sent (the ground console's channel sends as
        ``MAV_COMP_ID_MISSIONPLANNER``).

    Raises
    ------
    ConfigError
        If ``own_id`` is not 0..254 or the keyring is another member's.
    MavlinkError
        If the socket cannot be opened or a peer's host name cannot be resolved.

    Attributes
    ----------
    counters : Counter
        Every name of :data:`COUNTER_NAMES`, from 0. Datagrams: ``rx`` received, ``oversized`` dropped unread, ``tx``
        sent, ``tx_messages`` (commands and answers sent), ``send_errors`` (a destination could not be sent to).
        Packets: ``own`` (our system id, skipped unverified), the :class:`~flightstack.comms.signing.Verdict` names
        ``accepted``, ``unsigned``, ``bad_signature``, ``replayed``, ``too_old``, ``future``, ``malformed`` (also a
        datagram with bytes that are not a complete packet, e.g. truncated), ``undecodable`` (accepted but not a message
        of the dialect). Datagrams again: ``authenticated`` (its pair tag for us checked), ``untagged`` (no tag for us),
        ``bad_tag`` (a tag that the claimed sender's pair key does not give: another member, or an outsider, speaking as
        it), ``unknown_sender`` (no pair key with it), ``mixed_senders`` (packets of several system ids).
        ``command_not_from_console``: a ``COMMAND_LONG`` from a vehicle. States: ``states``, ``no_companion``,
        ``bad_state``, ``unknown_phase``, ``future_state`` (state time beyond ``future_tolerance_s``),
        ``state_time_mismatch`` (state time not its packet's signing time), ``ignored`` (other accepted messages).
        ``commands``: accepted ``COMMAND_LONG`` and ``COMMAND_ACK`` messages (kept for :meth:`take_commands`).
    verifier : SignatureVerifier
        The incoming signature check (``verifier.stream_count`` is the stream table's size).
    clock_lead_s : dict of int to float
        For each member heard, by vehicle id: the largest amount by which the signing time of one of its
        authenticated datagrams was ahead of the local clock on arrival, s. About its clock's offset from ours
        less the shortest delivery time: a negative number is a clock behind ours, or a slow network.
    """

    def __init__(self, config: NeighbourChannelConfig, own_id: int, keyring: Keyring,
                 tlog: TlogWriter | None = None, *, component_id: int = COMPONENT_ID) -> None:
        check_numbers((("own_id", own_id, lambda v: 0 <= v <= MAX_VEHICLE_ID, f"0..{MAX_VEHICLE_ID}"),),
                       integer=("own_id",))
        self.config = config
        self.own_id = int(own_id)
        self.system_id = self.own_id + 1
        if keyring.system_id != self.system_id:
            raise ConfigError("the keyring is another member's", key_path="keyring.system_id",
                              value=keyring.system_id, allowed=f"{self.system_id} (this member's system id)")
        self.keyring = keyring
        self.codec = SigningCodec(self.system_id, component_id, keyring.link_key, link_id=config.link_id)
        self.verifier = SignatureVerifier(keyring.link_key, max_streams=config.max_streams,
                                          max_behind_s=config.max_stream_age_s, max_ahead_s=config.future_tolerance_s)
        self.tlog = tlog
        self.counters: Counter[str] = Counter(dict.fromkeys(COUNTER_NAMES, 0))
        self.clock_lead_s: dict[int, float] = {}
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
        datagram = seal(self.codec, self.keyring, encode_state(self.codec, state, now_s), now_s)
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
        datagram = seal(self.codec, self.keyring, self.codec.encode(msg, now_s), now_s)
        sent = self.endpoint.send(datagram, address)
        self.counters["tx_messages"] += 1
        if not sent:
            self.counters["send_errors"] += 1
        if self.tlog is not None:
            for packet in split_packets(datagram)[0]:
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
        accepted: list[int] = []
        for index, packet in enumerate(packets):
            if packet[0] == mav.PROTOCOL_MARKER_V2 and len(packet) > 6 and packet[5] == self.system_id:
                counters["own"] += 1
                continue
            verdict = self.verifier.verify(packet, now_s, commit=False)
            if verdict is not Verdict.ACCEPTED:
                self._reject(verdict.value, sender)
                continue
            counters["accepted"] += 1
            accepted.append(index)
        if not accepted:
            return []
        decoded: list[tuple[int, list[Any]]] = []
        for index in accepted:
            msgs = self.codec.decode(packets[index]).messages
            if msgs:
                decoded.append((index, msgs))
            else:
                self._reject("undecodable", sender)
        messages = self._authenticated(packets, decoded, sender, now_s)
        if self.tlog is not None and messages:
            for index, _ in decoded:
                self.tlog.write(packets[index], round(now_s * 1e6))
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

    def _authenticated(self, packets: list[bytes], decoded: list[tuple[int, list[Any]]],
                       sender: tuple[str, int], now_s: float) -> list[Any]:
        """The messages of a datagram's verified packets (``decoded``: their indices in ``packets``) if its pair tag
        for us is right, else none; their signing timestamps are committed then. The tag covers the packets before
        the first ``TUNNEL``; a verified packet after it is not covered and fails the datagram (bytes there that
        are no verified packet are ignored). The tags themselves, states whose time is not their signing time and
        commands from a vehicle are left out."""
        if not decoded:
            return []
        system_ids = {packets[index][5] for index, _ in decoded}
        if len(system_ids) > 1:
            self._reject("mixed_senders", sender)
            return []
        (system_id,) = system_ids
        if system_id not in self.keyring.pair_keys:
            self._reject("unknown_sender", sender)
            return []
        covered = next((i for i, packet in enumerate(packets) if is_tag_packet(packet)), len(packets))
        tag = tag_for((msg for index, msgs in decoded if index >= covered for msg in msgs), self.system_id)
        if tag is None or any(index > covered and not is_tag_packet(packets[index]) for index, _ in decoded):
            self._reject("untagged", sender)
            return []
        if not self.keyring.check(system_id, b"".join(packets[:covered]), tag):
            self._reject("bad_tag", sender)
            return []
        self.counters["authenticated"] += 1
        lead_s = packet_signing_time_s(packets[decoded[0][0]]) - now_s
        self.clock_lead_s[system_id - 1] = max(lead_s, self.clock_lead_s.get(system_id - 1, -math.inf))
        messages: list[Any] = []
        for index, msgs in decoded:
            packet = packets[index]
            self.verifier.commit(packet)
            if index >= covered:
                continue
            signed_s = packet_signing_time_s(packet)
            for msg in msgs:
                kind = msg.get_type()
                if kind in _STATE_TYPES and abs(msg.time_usec * 1e-6 - signed_s) > self.config.state_sign_skew_s:
                    if kind == "ODOMETRY":
                        self._reject("state_time_mismatch", sender)
                    continue
                if kind == "COMMAND_LONG" and system_id != self.keyring.console_system_id:
                    self._reject("command_not_from_console", sender)
                    continue
                messages.append(msg)
        return messages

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
