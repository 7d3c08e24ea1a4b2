"""Site files (``sites/*.yaml``): what differs from one lab to the next, validated like the mission files.

A mission says what the team flies; a site says where: the motion-capture system and how its poses reach the
companions, each vehicle's mocap rigid body, PX4 link and companion address, the neighbour channel and its
keyrings, the clock synchronization the stack expects and the ground PC. The same mission flies in every lab;
:func:`onboard_arguments` and :func:`onboard_settings` turn (site, mission, vehicle id) into the arguments of
``flightstack onboard``. ``sites/example_lab.yaml`` documents every key.

Site files (top-level keys; unknown keys anywhere are errors)::

    name: example_lab
    ground: {address: 192.168.10.2, start: operator}
    mocap: {kind: relay, system: vicon, host: 192.168.10.3, up_axis: z, latency_s: 0.004, rate_hz: 100}
    clock: {max_offset_s: 0.005, expected_latency_s: 0.006}
    neighbours: {transport: mcast, group: 239.255.145.51, port: 14700, key_dir: keys}
    vehicles:
      - {id: 0, body: quad0, companion: 192.168.10.20, px4: "udpout:127.0.0.1:14550", mocap_port: 14640}
    preflight: {duration_s: 3, offboard_loss_max_s: 1.0, ...}

Mocap delivery (``mocap.kind``):

``relay``
    The ground PC reads the mocap system (``mocap.system``) and sends every vehicle its own pose as
    ``ATT_POS_MOCAP`` to ``companion:mocap_port`` (``flightstack mocap-relay``); the companions listen on that
    port. ``system: external`` means another program sends the poses in that format (the bundled emulator does).
``vicon``, ``optitrack``, ``qualisys``, ``vrpn``, ``mock``
    Every companion connects to the mocap system itself through the ``motioncapture`` library.

A relative ``neighbours.key_dir`` starts from the site file's folder. It holds the team's keyrings
(``flightstack keys make --site SITE``): ``v<id>.keys`` for each vehicle, ``console.keys`` for the ground console;
each companion needs its own file only.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flightstack.comms.keys import keyring_file
from flightstack.comms.mavlink import PORT_MOCAP, PORT_NEIGHBOURS
from flightstack.comms.team_start import START_MODES
from flightstack.config import ConfigError, MissionConfig
from flightstack.config.files import _read_yaml
from flightstack.config.rules import (
    _NON_NEGATIVE,
    _POSITIVE,
    _construct,
    _Flag,
    _Items,
    _Number,
    _OptionalPath,
    _read_section,
    _Rule,
    _rule,
    _Section,
    _Text,
    _Validated,
)

__all__ = [
    "MOCAP_KINDS",
    "OFFBOARD_LOSS_ACTIONS",
    "RELAY_SYSTEMS",
    "ClockSite",
    "GroundSite",
    "MocapSite",
    "NeighboursSite",
    "PreflightSite",
    "SiteConfig",
    "VehicleSite",
    "load_site",
    "mocap_source_spec",
    "neighbour_spec",
    "onboard_arguments",
    "onboard_argv",
    "onboard_settings",
    "site_from_dict",
]

#: What a companion reads its pose from (``mocap.kind``).
MOCAP_KINDS = ("relay", "vicon", "optitrack", "qualisys", "vrpn", "mock")
#: What the ground relay reads (``mocap.system``); ``external``: another program sends the poses.
RELAY_SYSTEMS = ("vicon", "optitrack", "qualisys", "vrpn", "mock", "external")
#: PX4 ``COM_OBL_RC_ACT`` values of the offboard-loss actions a site may accept.
OFFBOARD_LOSS_ACTIONS = {"position": 0, "altitude": 1, "manual": 2, "return": 3, "land": 4, "hold": 5,
                         "terminate": 6, "disarm": 7}
_STREAM_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
_PX4_ALLOWED = "udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial " \
               "device DEVICE,BAUD such as /dev/ttyS1,921600"

_PORT = _Number(integer=True, ge=1, le=65535)
_HOST = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


# --------------------------------------------------------------------------------------------------------------------
# Rules that only sites need


@dataclass(frozen=True)
class _Ipv4(_Rule):
    multicast: bool = False

    def describe(self) -> str:
        return "an IPv4 multicast group (224.0.0.0 .. 239.255.255.255)" if self.multicast else \
            "an IPv4 address such as 192.168.10.20 (give the machine a fixed lease)"

    def check(self, value: Any, path: str) -> Any:
        text = _Text().check(value, path)
        try:
            address = ipaddress.IPv4Address(text)
        except ValueError:
            raise self.error("not an IPv4 address", value, path) from None
        if self.multicast and not address.is_multicast:
            raise self.error("not a multicast group", value, path)
        return text


@dataclass(frozen=True)
class _Px4Connection(_Rule):
    def describe(self) -> str:
        return _PX4_ALLOWED

    def check(self, value: Any, path: str) -> Any:
        text = _Text().check(value, path).strip()
        if text.startswith("/"):
            device, sep, baud = text.partition(",")
            if not device[1:] or (sep and not (baud.isdigit() and int(baud) > 0)):
                raise self.error("not a serial device with a baud rate", value, path)
            return text
        scheme, _, rest = text.partition(":")
        host, sep, port = rest.rpartition(":")
        low = 0 if scheme == "udpin" else 1
        if scheme not in _STREAM_SCHEMES or not sep or not _HOST.fullmatch(host) or not port.isdigit() \
                or not low <= int(port) <= 65535:
            raise self.error("not a PX4 connection", value, path)
        return text


@dataclass(frozen=True)
class _Options(_Rule):
    def describe(self) -> str:
        return "a mapping of option names to text values"

    def check(self, value: Any, path: str) -> Any:
        if not isinstance(value, Mapping):
            raise self.error(f"wrong type: {type(value).__name__}, not a mapping", value, path)
        for key, item in value.items():
            if not isinstance(key, str) or not isinstance(item, str):
                raise self.error("option names and values must be text (quote numbers)", {key: item}, f"{path}.{key}")
        return dict(value)


@dataclass(frozen=True)
class _Words(_Rule):
    choices: tuple[str, ...]

    def describe(self) -> str:
        return "a non-empty list of " + ", ".join(repr(c) for c in self.choices)

    def check(self, value: Any, path: str) -> Any:
        if not isinstance(value, (list, tuple)) or not value:
            raise self.error("not a non-empty list", value, path)
        word = _Text(self.choices)
        return tuple(word.check(item, f"{path}[{i}]") for i, item in enumerate(value))


@dataclass(frozen=True)
class _OptionalSection(_Section):
    def check(self, value: Any, path: str) -> Any:
        return None if value is None else super().check(value, path)


# --------------------------------------------------------------------------------------------------------------------
# Sections


@dataclass(frozen=True)
class GroundSite(_Validated):
    """The ground PC.

    Attributes
    ----------
    address : str
        Its IPv4 address on the lab network; the mocap relay sends from it.
    start : str
        Who starts a team mission once every vehicle hovers at its start: ``operator`` (the team start of
        ``flightstack fleet``, key ``s``; ``flightstack onboard --start operator``) or ``auto`` (by itself). A
        vehicle flying alone has no neighbour channel to hear a team start on and always starts by itself.
    """

    address: str = field(metadata=_rule(_Ipv4()))
    start: str = field(default="auto", metadata=_rule(_Text(START_MODES)))


@dataclass(frozen=True)
class MocapSite(_Validated):
    """The motion-capture system and how the poses reach the companions.

    Attributes
    ----------
    kind : str
        One of :data:`MOCAP_KINDS`: ``relay`` (ATT_POS_MOCAP over UDP from the ground) or a system each companion
        reads directly.
    system : str
        With ``kind: relay``, what ``flightstack mocap-relay`` reads (:data:`RELAY_SYSTEMS`); ``external`` when
        another program sends the poses.
    host : str
        Address of the mocap server (for ``mock``: its rigid bodies, ``name(x,y,z,qw,qx,qy,qz);...``).
    up_axis : str
        ``z`` or ``y``: the mocap world's vertical axis.
    latency_s : float
        The mocap system's capture-to-delivery latency, s (the relay stamps capture times with it).
    rate_hz : float
        The mocap system's frame rate, Hz.
    options : dict of str to str
        Extra ``motioncapture.connect`` options (e.g. ``{port: "22223"}`` for Qualisys).
    """

    kind: str = field(metadata=_rule(_Text(MOCAP_KINDS)))
    system: str = field(default="external", metadata=_rule(_Text(RELAY_SYSTEMS)))
    host: str = field(default="", metadata=_rule(_Text(empty_ok=True)))
    up_axis: str = field(default="z", metadata=_rule(_Text(("z", "y"))))
    latency_s: float = field(default=0.005, metadata=_rule(_Number(ge=0.0, le=1.0)))
    rate_hz: float = field(default=100.0, metadata=_rule(_POSITIVE))
    options: dict[str, str] = field(default_factory=dict, metadata=_rule(_Options()))

    def _check(self) -> None:
        if self.kind != "relay" and self.system != "external":
            raise ConfigError(f"mocap.system is for kind 'relay' only (kind is {self.kind!r})", key_path="system",
                              value=self.system, allowed="leave it out, or set kind: relay")
        if self.reader_spec is not None and not self.host.strip():
            what = "its rigid bodies, name(x,y,z,qw,qx,qy,qz);..." if "mock" in (self.kind, self.system) else \
                "the mocap server's address"
            raise ConfigError("missing the mocap host", key_path="host", allowed=f"add host: {what}")

    @property
    def reader_spec(self) -> str | None:
        """The :func:`~flightstack.estimation.mocap.open_mocap_source` spec of the mocap system (``vicon:HOST``),
        read by the ground relay (``kind: relay``) or by each companion; ``None`` when an external relay sends."""
        system = self.system if self.kind == "relay" else self.kind
        return None if system == "external" else f"{system}:{self.host}"


@dataclass(frozen=True)
class ClockSite(_Validated):
    """What the stack expects of the clocks.

    Attributes
    ----------
    max_offset_s : float
        Largest offset between a companion's clock and the mocap (relay) clock, s. Measured by the preflight as the
        5th percentile of (arrival - capture stamp) of the relayed poses minus ``expected_latency_s``.
    expected_latency_s : float
        Capture-to-arrival delay of a relayed pose when the clocks agree, s: the mocap latency plus the relay and
        the network.
    """

    max_offset_s: float = field(default=0.005, metadata=_rule(_POSITIVE))
    expected_latency_s: float = field(default=0.006, metadata=_rule(_NON_NEGATIVE))


@dataclass(frozen=True)
class NeighboursSite(_Validated):
    """The signed neighbour channel.

    Attributes
    ----------
    transport : str
        ``mcast`` (one IPv4 multicast group) or ``peers`` (unicast to every other companion).
    group : str
        Multicast group (``mcast``).
    port : int
        UDP port of the channel (each vehicle's ``neighbour_port`` may override it with ``peers``).
    key_dir : Path
        The folder of the team's keyrings (:func:`flightstack.comms.keys.keyring_file`; a relative path starts
        from the site file's folder).
    """

    transport: str = field(metadata=_rule(_Text(("mcast", "peers"))))
    key_dir: Path = field(metadata=_rule(_OptionalPath()))
    group: str = field(default="239.255.145.51", metadata=_rule(_Ipv4(multicast=True)))
    port: int = field(default=PORT_NEIGHBOURS, metadata=_rule(_PORT))

    def _check(self) -> None:
        if self.key_dir is None:
            raise ConfigError("missing required key", key_path="key_dir", allowed="the folder of the team's keyrings")


@dataclass(frozen=True, kw_only=True)
class VehicleSite(_Validated):
    """One vehicle of the lab.

    Attributes
    ----------
    id : int
        Its mission id (PX4 ``MAV_SYS_ID`` must be ``id + 1``).
    body : str
        Its rigid-body name in the mocap system.
    companion : str
        IPv4 address of its companion computer.
    px4 : str
        Connection string of the companion's PX4 link.
    mocap_port : int
        UDP port the companion receives its relayed pose on.
    neighbour_port : int or None
        Neighbour channel port of this companion (``peers`` transport), default ``neighbours.port``.
    """

    id: int = field(metadata=_rule(_Number(integer=True, ge=0, le=254)))
    body: str = field(metadata=_rule(_Text()))
    companion: str = field(metadata=_rule(_Ipv4()))
    px4: str = field(metadata=_rule(_Px4Connection()))
    mocap_port: int = field(default=PORT_MOCAP, metadata=_rule(_PORT))
    neighbour_port: int | None = field(default=None, metadata=_rule(_Number(integer=True, ge=1, le=65535,
                                                                            none_ok=True)))


@dataclass(frozen=True)
class PreflightSite(_Validated):
    """Thresholds of ``flightstack preflight``.

    Attributes
    ----------
    duration_s : float
        How long the links are watched (vision sent, probes exchanged), s.
    offboard_loss_max_s : float
        Largest accepted ``COM_OF_LOSS_T``, s.
    offboard_loss_actions : tuple of str
        Accepted ``COM_OBL_RC_ACT`` actions (names of :data:`OFFBOARD_LOSS_ACTIONS`).
    require_vision_yaw : bool
        Whether ``EKF2_EV_CTRL`` must include yaw (bit 3), not only the position bits.
    mocap_min_rate_hz : float
        Lowest accepted pose rate of the vehicle's body, Hz (EKF2 wants 30-50 Hz at least).
    mocap_max_latency_s : float
        Largest accepted median capture-to-arrival delay, s (relayed poses only).
    max_tilt_rad : float
        Largest tilt of the vehicle standing on the floor, rad (more: a wrong up axis or rigid-body definition).
    vision_max_error_m : float
        Largest accepted median distance between PX4's LOCAL_POSITION_NED and the mocap position, m.
    cpu_max_fraction : float
        Largest accepted p99 of the NMPC step time, as a fraction of the control period.
    cpu_steps : int
        Timed NMPC steps.
    cpu_neighbours : int
        Neighbours in the timed scene (besides the mission's obstacles).
    """

    duration_s: float = field(default=3.0, metadata=_rule(_Number(gt=0.0, le=60.0)))
    offboard_loss_max_s: float = field(default=1.0, metadata=_rule(_POSITIVE))
    offboard_loss_actions: tuple[str, ...] = field(default=("land", "hold"),
                                                   metadata=_rule(_Words(tuple(OFFBOARD_LOSS_ACTIONS))))
    require_vision_yaw: bool = field(default=False, metadata=_rule(_Flag()))
    mocap_min_rate_hz: float = field(default=50.0, metadata=_rule(_POSITIVE))
    mocap_max_latency_s: float = field(default=0.03, metadata=_rule(_POSITIVE))
    max_tilt_rad: float = field(default=0.26, metadata=_rule(_Number(gt=0.0, lt=3.2)))
    vision_max_error_m: float = field(default=0.05, metadata=_rule(_POSITIVE))
    cpu_max_fraction: float = field(default=0.5, metadata=_rule(_Number(gt=0.0, le=1.0)))
    cpu_steps: int = field(default=300, metadata=_rule(_Number(integer=True, ge=10, le=100000)))
    cpu_neighbours: int = field(default=3, metadata=_rule(_Number(integer=True, ge=0, le=64)))


@dataclass(frozen=True, kw_only=True)
class SiteConfig(_Validated):
    """A lab.

    Attributes
    ----------
    name : str
    source : Path or None
        The file it was loaded from.
    ground : GroundSite
    mocap : MocapSite
    clock : ClockSite
    neighbours : NeighboursSite or None
        Needed to fly missions of more than one vehicle.
    vehicles : tuple of VehicleSite
    preflight : PreflightSite
    """

    name: str = field(metadata=_rule(_Text()))
    source: Path | None = field(default=None, metadata=_rule(_OptionalPath(), yaml_key=False))
    ground: GroundSite = field(metadata=_rule(_Section(GroundSite)))
    mocap: MocapSite = field(metadata=_rule(_Section(MocapSite)))
    clock: ClockSite = field(default_factory=ClockSite, metadata=_rule(_Section(ClockSite)))
    neighbours: NeighboursSite | None = field(default=None, metadata=_rule(_OptionalSection(NeighboursSite)))
    vehicles: tuple[VehicleSite, ...] = field(metadata=_rule(_Items(VehicleSite, min_items=1)))
    preflight: PreflightSite = field(default_factory=PreflightSite, metadata=_rule(_Section(PreflightSite)))

    def _check(self) -> None:
        unique = [("id", lambda v: v.id), ("body", lambda v: v.body),
                  ("mocap_port", lambda v: (v.companion, v.mocap_port))]
        if self.neighbours is not None and self.neighbours.transport == "peers":
            port = self.neighbours.port
            unique.append(("neighbour_port", lambda v: (v.companion, v.neighbour_port or port)))
        for key, of in unique:
            first: dict[Any, int] = {}
            for i, vehicle in enumerate(self.vehicles):
                value = of(vehicle)
                if value in first:
                    what = "companion address and port" if isinstance(value, tuple) else key
                    raise ConfigError(f"same {what} as vehicles[{first[value]}]", key_path=f"vehicles[{i}].{key}",
                                      value=getattr(vehicle, key), allowed=f"a {key} of its own")
                first[value] = i

    def vehicle(self, vehicle_id: int) -> VehicleSite:
        """The site entry of a vehicle.

        Raises
        ------
        ConfigError
            If the site has no vehicle with this id.
        """
        for vehicle in self.vehicles:
            if vehicle.id == vehicle_id:
                return vehicle
        raise ConfigError(f"site {self.name!r} has no vehicle {vehicle_id}", key_path="vehicles", file=self.source,
                          allowed=f"one of {[v.id for v in self.vehicles]}, or add it to the site file")


# --------------------------------------------------------------------------------------------------------------------
# Reading


def site_from_dict(data: Mapping[str, Any], *, source: str | os.PathLike[str] | None = None,
                   base_dir: str | os.PathLike[str] | None = None) -> SiteConfig:
    """Build a site from a mapping with the keys of a site file.

    Parameters
    ----------
    data : mapping
        See the module docstring.
    source : str or Path, optional
        The file the mapping came from (recorded, and named in errors).
    base_dir : str or Path, optional
        Folder that a relative ``neighbours.key_dir`` starts from; default the folder of ``source``, else the
        current directory.

    Returns
    -------
    SiteConfig

    Raises
    ------
    ConfigError
        On an unknown or missing key, a wrong type or an impossible value.
    """
    source_path = Path(source) if source is not None else None
    if base_dir is None:
        base_dir = source_path.parent if source_path is not None else Path()
    try:
        kwargs, _ = _read_section(data, "", SiteConfig)
        neighbours = kwargs.get("neighbours")
        if neighbours is not None and not neighbours.key_dir.is_absolute():
            kwargs["neighbours"] = dataclasses.replace(neighbours, key_dir=Path(base_dir) / neighbours.key_dir)
        return _construct(SiteConfig, "", {**kwargs, "source": source_path})
    except ConfigError as exc:
        raise exc._in_file(source_path) from None


def load_site(path: str | os.PathLike[str]) -> SiteConfig:
    """Load a site file (``sites/*.yaml``; safe YAML, at most 1 MiB, no repeated keys).

    Raises
    ------
    ConfigError
        If the file cannot be read, is not valid YAML or does not describe a valid site.
    """
    path = Path(path)
    return site_from_dict(_read_yaml(path), source=path, base_dir=path.parent)


# --------------------------------------------------------------------------------------------------------------------
# Site + mission -> onboard process


def mocap_source_spec(site: SiteConfig, vehicle_id: int) -> str:
    """The companion's mocap source (``flightstack onboard --mocap``) of a vehicle.

    ``udp:0.0.0.0:<mocap_port>`` with a relay, else the mocap system's spec (the body is passed separately).

    Raises
    ------
    ConfigError
        If the companion would have to read a Y-up mocap world directly: the onboard process has no up-axis
        option (the relay converts).
    """
    vehicle = site.vehicle(vehicle_id)
    mocap = site.mocap
    if mocap.kind == "relay":
        return f"udp:0.0.0.0:{vehicle.mocap_port}"
    if mocap.up_axis != "z":
        raise ConfigError("flightstack onboard reads Z-up mocap worlds only", key_path="mocap.up_axis",
                          value=mocap.up_axis, file=site.source,
                          allowed="kind: relay (the ground relay converts a Y-up world), or a Z-up mocap world")
    assert mocap.reader_spec is not None  # direct kinds always have one
    return mocap.reader_spec


def neighbour_spec(site: SiteConfig, vehicle_id: int, team_ids: Sequence[int]) -> str | None:
    """The neighbour channel (``flightstack onboard --neighbours``) of a vehicle flying with ``team_ids``.

    ``mcast`` joins the group on the companion's address; ``peers`` binds the companion's address and sends to
    every other vehicle of the team. ``None`` for a vehicle flying alone.

    Raises
    ------
    ConfigError
        If a vehicle is not in the site, or a team flies without a neighbours section.
    """
    own = site.vehicle(vehicle_id)
    others = [site.vehicle(i) for i in team_ids if i != vehicle_id]
    if not others:
        return None
    channel = site.neighbours
    if channel is None:
        raise ConfigError(f"{len(others) + 1} vehicles fly together: the site needs a neighbours section",
                          key_path="neighbours", file=site.source,
                          allowed="transport, group/port and key_dir of the signed neighbour channel")
    if channel.transport == "mcast":
        return f"mcast:{channel.group}:{channel.port},iface={own.companion}"
    return ",".join([f"peers:bind={own.companion}:{own.neighbour_port or channel.port}",
                     *(f"{v.companion}:{v.neighbour_port or channel.port}" for v in others)])


def onboard_settings(site: SiteConfig, mission: MissionConfig, vehicle_id: int, *,
                     out_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Keyword arguments of :class:`flightstack.onboard.OnboardConfig` for a vehicle of ``mission`` in ``site``.

    Returns
    -------
    dict
        ``mission``, ``vehicle_id``, ``px4``, ``mocap``, ``mocap_body``, ``neighbours``, ``key_file``, ``start``,
        ``out_dir``.

    Raises
    ------
    ConfigError
        If the vehicle is not in the mission or the site, or the site cannot serve the mission.
    """
    try:
        mission.vehicle_by_id(vehicle_id)
    except KeyError as exc:
        raise ConfigError(f"mission {mission.name!r} has no vehicle {vehicle_id}", key_path="vehicle",
                          allowed=f"one of {[e.id for e in mission.vehicles]}") from exc
    return {"mission": mission, "vehicle_id": vehicle_id, **_links(site, vehicle_id, [e.id for e in mission.vehicles]),
            "out_dir": Path(out_dir)}


def _links(site: SiteConfig, vehicle_id: int, team_ids: Sequence[int]) -> dict[str, Any]:
    """``px4``, ``mocap``, ``mocap_body``, ``neighbours``, ``key_file`` and ``start`` of a vehicle flying with
    ``team_ids``."""
    vehicle = site.vehicle(vehicle_id)
    spec = neighbour_spec(site, vehicle_id, team_ids)
    return {"px4": vehicle.px4, "mocap": mocap_source_spec(site, vehicle_id), "mocap_body": vehicle.body,
            "neighbours": spec,
            "key_file": keyring_file(site.neighbours.key_dir, vehicle_id)
            if spec is not None and site.neighbours is not None else None,
            "start": site.ground.start if spec is not None else "auto"}


def onboard_argv(site: SiteConfig, vehicle_id: int, *, mission_path: str | os.PathLike[str],
                 team_ids: Sequence[int], out_dir: str | os.PathLike[str] | None = None) -> list[str]:
    """The ``flightstack onboard`` arguments of a vehicle flying the mission file ``mission_path`` with
    ``team_ids`` in this site (the lower-level form of :func:`onboard_arguments`).

    Returns
    -------
    list of str
        Starting with ``"onboard"``.
    """
    links = _links(site, vehicle_id, team_ids)
    args = ["onboard", "--mission", str(mission_path), "--vehicle", str(vehicle_id), "--px4", links["px4"],
            "--mocap", links["mocap"], "--mocap-body", links["mocap_body"]]
    if links["neighbours"] is not None:
        args += ["--neighbours", links["neighbours"], "--key-file", str(links["key_file"])]
    if links["start"] != "auto":
        args += ["--start", links["start"]]
    if out_dir is not None:
        args += ["--out", str(out_dir)]
    return args


def onboard_arguments(site: SiteConfig, mission: MissionConfig, vehicle_id: int, *,
                      out_dir: str | os.PathLike[str] | None = None) -> list[str]:
    """The ``flightstack`` arguments that run a vehicle's onboard process in this site.

    Parameters
    ----------
    site : SiteConfig
    mission : MissionConfig
        Loaded from a file (its ``source`` is passed as ``--mission``).
    vehicle_id : int
    out_dir : str or Path, optional
        ``--out``; default the onboard process's own default.

    Returns
    -------
    list of str
        Starting with ``"onboard"``; the same links as :func:`onboard_settings`.

    Raises
    ------
    ConfigError
        As :func:`onboard_settings`, or if the mission was not loaded from a file.
    """
    if mission.source is None:
        raise ConfigError("the mission must come from a file to be passed to flightstack onboard",
                          key_path="mission")
    onboard_settings(site, mission, vehicle_id, out_dir=out_dir or ".")  # validates vehicle, mission and site
    return onboard_argv(site, vehicle_id, mission_path=mission.source, team_ids=[e.id for e in mission.vehicles],
                        out_dir=out_dir)
