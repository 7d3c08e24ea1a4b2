"""The faults ``flightstack fly`` injects itself: impaired links, hostile traffic, killed processes.

:class:`FlyFaults` sits in the orchestrator. Before the processes start it decides how they are wired: a vehicle
whose PX4 link or mocap stream is impaired listens on a free port behind an
:class:`~flightstack.comms.netem.ImpairmentProxy` that takes the emulator's port; every directed neighbour link
(vehicle ``j`` to vehicle ``k``) that a ``neighbours`` fault names goes through a proxy of its own; a ``hostile``
fault adds an attacker (a thread with its own socket: a stranger on the lab's Wi-Fi, or, for ``insider`` and
``time-forgery``, a holder of one of the team's keyrings) that sends to the vehicles' neighbour ports and, for
``replay``, hears every vehicle's broadcasts as one more peer. Without faults the wiring
is the plain one and nothing runs.

While the mission runs, :meth:`FlyFaults.poll` switches each proxy's impairment as its faults start and end (a
proxy cannot change its impairment while it runs, so it is replaced by one on the same port: the datagrams it
still holds are lost), enables and disables the attackers, and says which processes to kill. Times are mission
times, read by ``fly`` from the vehicles' tables.
"""

from __future__ import annotations

import logging
import random
import selectors
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flightstack.comms.keys import Keyring
from flightstack.comms.mavlink import MavlinkCodec, UdpEndpoint
from flightstack.comms.neighbour_wire import COMPONENT_ID, NeighbourState, encode_state, seal
from flightstack.comms.netem import ImpairmentConfig, ImpairmentProxy
from flightstack.comms.signing import SigningCodec
from flightstack.config import MissionConfig
from flightstack.faults.spec import FaultSpec, check_faults

__all__ = ["FlyFaults", "PortPlan", "emulator_faults_args", "onboard_faults_args"]

log = logging.getLogger(__name__)

_REPLAY_DELAY_S = 1.0
_FUTURE_S = 30.0
#: The signing-time window the neighbour channel once allowed ahead of a receiver's clock, s: the time forgeries
#: stay inside it.
_OLD_WINDOW_S = 5.0
#: The smallest time offset of a forgery, s: beyond the receivers' windows (signing times 0.05 s ahead, first
#: packets of a stream 0.25 s behind, states 0.1 s off their signing time).
_FORGED_OFFSET_MIN_S = 0.3
#: A forged stream's link id (a stream the receivers have no record of).
_FORGED_LINK_ID = 77
_ATTACK_POLL_S = 0.01
_OVERSIZED_BYTES = 1600
_SEED_STRIDE = 7919



#: Ports handed out for later binding come from below the kernel's ephemeral range (Linux: 32768-60999) and above the
#: ports of `fly` (its bases plus offsets up to 7000 stay below 22000), so that no
#: socket bound to port 0 meanwhile (the emulator's, a proxy's, the ground station's) can take one first.
_UNCLAIMED_PORTS = (24000, 32000)


def unclaimed_udp_port(host: str, rng: random.Random | None = None) -> int:
    """A UDP port on ``host`` that is free now and outside the ephemeral range (see ``_UNCLAIMED_PORTS``).

    Raises
    ------
    OSError
        If no free port is found in 200 tries.
    """
    rng = rng or random.Random()
    for _ in range(200):
        port = rng.randrange(*_UNCLAIMED_PORTS)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind((host, port))
            except OSError:
                continue
            return port
    raise OSError(f"no free UDP port in {_UNCLAIMED_PORTS[0]}..{_UNCLAIMED_PORTS[1]} on {host}")

@dataclass(frozen=True)
class PortPlan:
    """The ports ``fly`` gives the emulator and the onboard processes (vehicle at mission index ``k``: ``+ k``).

    Attributes
    ----------
    host : str
    api_base, mocap_base, neighbour_base : int
        Where the emulator sends each vehicle's PX4 link and mocap stream, and each vehicle's neighbour port.
    """

    host: str
    api_base: int
    mocap_base: int
    neighbour_base: int


class _Link:
    """One proxied link: its faults, the proxy now in place, the counters of the ones replaced."""

    def __init__(self, name: str, listen: tuple[str, int], forward: tuple[str, int], faults: Sequence[FaultSpec],
                 seed_offset: int) -> None:
        self.name = name
        self.listen = listen
        self.forward = forward
        self.faults = tuple(faults)
        self.seed_offset = seed_offset
        self.current: tuple[ImpairmentConfig, ImpairmentConfig] | None = None
        self.proxy: ImpairmentProxy | None = None
        self.totals: Counter[str] = Counter()

    def wanted(self, active: Sequence[FaultSpec]) -> tuple[ImpairmentConfig, ImpairmentConfig]:
        """(forward, reverse) impairments when ``active`` faults act (the last one listed wins)."""
        forward = reverse = ImpairmentConfig()
        for spec in active:
            settings = spec.impairment()
            cfg = ImpairmentConfig(**{**settings, "seed": int(settings["seed"]) + _SEED_STRIDE * self.seed_offset})
            direction = spec.get("direction") if spec.kind == "px4-link" else "down"
            forward = cfg if direction in ("down", "both") else forward
            reverse = cfg if direction in ("up", "both") else reverse
        return forward, reverse

    def apply(self, wanted: tuple[ImpairmentConfig, ImpairmentConfig]) -> bool:
        """Put a proxy with these impairments in place; returns whether anything changed."""
        if wanted == self.current:
            return False
        if self.proxy is not None:
            self.totals.update(self.proxy.counters)
            self.proxy.close()
        self.proxy = ImpairmentProxy(self.listen, self.forward, wanted[0], wanted[1]).start()
        self.current = wanted
        return True

    def close(self) -> dict[str, int]:
        if self.proxy is not None:
            self.totals.update(self.proxy.counters)
            self.proxy.close()
            self.proxy = None
        return dict(self.totals)


class _UnsignedCodec(MavlinkCodec):
    """A codec that sends neighbour datagrams without signatures (for :func:`encode_state`)."""

    def encode(self, msg: Any, now_s: float | None = None) -> bytes:
        return super().encode(msg)


class _Attacker:
    """A stranger on the neighbour channel (see :mod:`flightstack.faults.spec`, kind ``hostile``).

    Parameters
    ----------
    spec : FaultSpec
    targets : list of (vehicle id, (host, port))
        The vehicles attacked and their neighbour ports.
    impersonate : dict of int to int
        For each target, the team member whose identity the forged states claim.
    lure_m : dict of int to ndarray
        For each target, where the forged neighbour is said to be (on the target's lane).
    host : str
    seed : int
    keyrings : dict of int to Keyring
        The team's keyrings by system id: ``insider`` holds the console's, ``time-forgery`` the impersonated
        vehicle's.
    """

    def __init__(self, spec: FaultSpec, targets: list[tuple[int, tuple[str, int]]], impersonate: dict[int, int],
                 lure_m: dict[int, np.ndarray], host: str, seed: int, keyrings: Mapping[int, Keyring]) -> None:
        self.spec = spec
        self.attack = str(spec.get("attack"))
        self.targets = targets
        self.impersonate = impersonate
        self.lure_m = lure_m
        self.period_s = 1.0 / float(spec.get("rate_hz"))
        self.address = (host, unclaimed_udp_port(host))
        self.endpoint: UdpEndpoint | None = None
        self.rng = random.Random(seed)
        self.enabled = threading.Event()
        self.counters: Counter[str] = Counter()
        wrong_key = bytes(self.rng.getrandbits(8) for _ in range(32))
        self._forgers = {vid: SigningCodec(vid + 1, COMPONENT_ID, wrong_key) for vid in set(impersonate.values())}
        self._keyrings = keyrings
        console = next(iter(keyrings.values())).console_system_id if keyrings else 0
        self._insider = keyrings.get(console)
        self._stolen = {vid: keyrings[vid + 1] for vid in set(impersonate.values()) if vid + 1 in keyrings}
        # Streams of the time forgeries: the impersonated vehicle's own (link 0) and one nobody has a record of.
        self._stream_codecs = {(vid, link): SigningCodec(vid + 1, COMPONENT_ID, ring.link_key, link_id=link)
                               for vid, ring in self._stolen.items() for link in (0, _FORGED_LINK_ID)}
        self._recorded: deque[tuple[float, bytes]] = deque(maxlen=10_000)
        self._fake_id = 20
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"attacker-{self.attack}", daemon=True)

    def start(self) -> None:
        """Bind its socket (:attr:`address`: the replay attacker records what reaches it) and start."""
        self.endpoint = UdpEndpoint(*self.address)
        self._thread.start()

    def close(self) -> dict[str, int]:
        self._stop.set()
        if self.endpoint is not None:
            self._thread.join(timeout=5.0)
            self.endpoint.close()
        return dict(self.counters)

    def _run(self) -> None:
        assert self.endpoint is not None
        selector = selectors.DefaultSelector()
        selector.register(self.endpoint.sock, selectors.EVENT_READ)
        next_s = time.time()
        try:
            while not self._stop.is_set():
                selector.select(_ATTACK_POLL_S)
                now = time.time()
                for data, _ in self.endpoint.receive():
                    if self.attack == "replay":
                        self._recorded.append((now, data))
                        self.counters["recorded"] += 1
                if not self.enabled.is_set():
                    next_s = now
                    continue
                if self.attack == "replay":
                    while self._recorded and self._recorded[0][0] + _REPLAY_DELAY_S <= now:
                        self._send_all(self._recorded.popleft()[1], "replayed")
                elif now >= next_s:
                    next_s += self.period_s
                    if self.attack == "wrong-key":
                        self._wrong_key(now)
                    elif self.attack == "insider":
                        self._impersonate(now)
                    elif self.attack == "time-forgery":
                        self._forge_times(now)
                    else:
                        self._junk(now)
        finally:
            selector.close()

    def _send(self, data: bytes, address: tuple[str, int], what: str) -> None:
        assert self.endpoint is not None
        self.endpoint.send(data, address)
        self.counters[what] += 1

    def _send_all(self, data: bytes, what: str) -> None:
        for _, address in self.targets:
            self._send(data, address, what)

    def _forged(self, target: int, codec: MavlinkCodec, vid: int, now: float, sign_at: float) -> bytes:
        state = NeighbourState(vehicle_id=vid, t_s=now, pos_enu_m=self.lure_m[target], vel_enu_m_s=np.zeros(3),
                               radius_m=0.2)
        return encode_state(codec, state, sign_at)  # type: ignore[arg-type]

    def _wrong_key(self, now: float) -> None:
        """Forged states signed with another key; every other one with a signing time 30 s ahead."""
        self.counters["ticks"] += 1
        ahead = self.counters["ticks"] % 2 == 0
        for target, address in self.targets:
            vid = self.impersonate[target]
            self._send(self._forged(target, self._forgers[vid], vid, now, now + (_FUTURE_S if ahead else 0.0)),
                       address, "future_forged" if ahead else "forged")

    def _impersonate(self, now: float) -> None:
        """States of another vehicle from a key holder (the console's keyring): signed with the team's key at the
        right time, tagged with the only pair key it shares with the target, its own."""
        assert self._insider is not None
        ring = self._insider
        for target, address in self.targets:
            vid = self.impersonate[target]
            codec = SigningCodec(vid + 1, COMPONENT_ID, ring.link_key, link_id=_FORGED_LINK_ID)
            speaking_as = Keyring(vid + 1, ring.console_system_id, ring.link_key,
                                  {target + 1: ring.pair_keys[target + 1]})
            self._send(seal(codec, speaking_as, self._forged(target, codec, vid, now, now), now), address,
                       "impersonated")

    def _forge_times(self, now: float) -> None:
        """States of the impersonated vehicle made with its own keyring (a copy of its companion's), with times
        inside the old 5 s window but outside today's: signed ahead, stamped ahead of their signing time, and
        signed behind on its own stream and on a new one, in turn."""
        self.counters["ticks"] += 1
        kind = ("signed_ahead", "stamped_ahead", "signed_behind_own_stream", "signed_behind_new_stream")[
            self.counters["ticks"] % 4]
        offset_s = self.rng.uniform(_FORGED_OFFSET_MIN_S, _OLD_WINDOW_S - 0.1)
        for target, address in self.targets:
            vid = self.impersonate[target]
            codec = self._stream_codecs[(vid, _FORGED_LINK_ID if kind == "signed_behind_new_stream" else 0)]
            state_s = sign_s = now
            if kind == "signed_ahead":
                state_s = sign_s = now + offset_s
            elif kind == "stamped_ahead":
                state_s = now + offset_s
            else:
                state_s = sign_s = now - offset_s
            codec.mav.signing.timestamp = 0  # signed at sign_s: the codec never signs below its last packet
            self._send(seal(codec, self._stolen[vid], self._forged(target, codec, vid, state_s, sign_s), sign_s),
                       address, kind)

    def _junk(self, now: float) -> None:
        """Random bytes, an oversized datagram, a truncated and an unsigned state from a fake id, every tick."""
        self._fake_id = 20 + (self._fake_id - 19) % 230
        codec = _UnsignedCodec(self._fake_id + 1, COMPONENT_ID)
        for target, address in self.targets:
            unsigned = self._forged(target, codec, self._fake_id, now, now)
            for what, data in (("random", self.rng.randbytes(self.rng.randint(1, 400))),
                               ("oversized", self.rng.randbytes(_OVERSIZED_BYTES)),
                               ("truncated", unsigned[: self.rng.randint(1, len(unsigned) - 1)]),
                               ("unsigned", unsigned)):
                self._send(data, address, what)


@dataclass
class _Timed:
    """A one-shot fault (``kill``, ``kill-emulator``) and whether it has been done."""

    spec: FaultSpec
    done: bool = False


class FlyFaults:
    """The fly-layer faults of one run, and the wiring they need (see the module notes).

    Parameters
    ----------
    faults : sequence of FaultSpec
        The run's fly-layer faults.
    mission : MissionConfig
    ports : PortPlan
    keyrings : dict of int to Keyring, optional
        The run's keyrings by system id (the ``insider`` and ``time-forgery`` attackers hold one).

    Raises
    ------
    ConfigError
        If a fault is not a fly fault or names a vehicle the mission does not have.

    Attributes
    ----------
    events : list of dict
        ``{"fault", "event", "t_unix_s", "t_mission_s"}`` for every impairment switched, attacker started or
        stopped and process killed.
    """

    def __init__(self, faults: Sequence[FaultSpec], mission: MissionConfig, ports: PortPlan,
                 keyrings: Mapping[int, Keyring] | None = None) -> None:
        ids = [e.id for e in mission.vehicles]
        check_faults(faults, vehicle_ids=ids, layer="fly")
        self.faults = tuple(faults)
        self.mission = mission
        self.ports = ports
        self.keyrings = dict(keyrings or {})
        self.events: list[dict[str, Any]] = []
        self._ids = ids
        host = ports.host
        self._links: list[_Link] = []
        self._px4: dict[int, int] = {}
        self._mocap: dict[int, int] = {}
        self._neighbour_dest: dict[tuple[int, int], tuple[str, int]] = {}
        for k, vid in enumerate(ids):
            for kind, base, table in (("px4-link", ports.api_base, self._px4), ("mocap-link", ports.mocap_base,
                                                                                  self._mocap)):
                specs = [s for s in self.faults if s.kind == kind and s.vehicle == vid]
                if specs:
                    table[k] = unclaimed_udp_port(host)
                    self._links.append(_Link(f"{kind} v{vid}", (host, base + k), (host, table[k]), specs,
                                             len(self._links)))
        for j, sender in enumerate(ids):
            for k, receiver in enumerate(ids):
                specs = [s for s in self.faults if s.kind == "neighbours" and sender != receiver
                         and s.get("from") in (None, sender) and s.get("to") in (None, receiver)]
                if specs:
                    listen = (host, unclaimed_udp_port(host))
                    self._links.append(_Link(f"neighbours v{sender}->v{receiver}", listen,
                                             (host, ports.neighbour_base + k), specs, len(self._links)))
                    self._neighbour_dest[(j, k)] = listen
        self._attackers = [self._attacker(spec, n) for n, spec in enumerate(self.faults) if spec.kind == "hostile"]
        self._timed = [_Timed(s) for s in self.faults if s.kind in ("kill", "kill-emulator")]
        self._on: dict[int, bool] = {}

    @property
    def timed(self) -> bool:
        """Whether a fault waits for a mission time (``fly`` then reads the vehicles' mission starts)."""
        return any(s.at_s is not None for s in self.faults)

    def _attacker(self, spec: FaultSpec, n: int) -> _Attacker:
        ids, mission = self._ids, self.mission
        victims = [v for v in ids if spec.get("to") in (None, v)]
        targets = [(v, (self.ports.host, self.ports.neighbour_base + ids.index(v))) for v in victims]
        impersonate = {v: next((o for o in ids if o != v), v) for v in victims}
        lure = {v: (np.asarray(mission.vehicle_by_id(v).start_m) + np.asarray(mission.vehicle_by_id(v).goal_m)) / 2.0
                for v in victims}
        return _Attacker(spec, targets, impersonate, lure, self.ports.host, seed=n, keyrings=self.keyrings)

    # ------------------------------------------------------------------ wiring
    def px4_connection(self, k: int) -> str:
        """The ``--px4`` connection of the onboard process of the vehicle at mission index ``k``."""
        return f"udpin:{self.ports.host}:{self._px4.get(k, self.ports.api_base + k)}"

    def mocap_source(self, k: int) -> str:
        """Its ``--mocap`` source."""
        return f"udp:{self.ports.host}:{self._mocap.get(k, self.ports.mocap_base + k)}"

    def neighbour_channel(self, k: int) -> str:
        """Its ``--neighbours`` specification (``peers:bind=own,peer,...``)."""
        host = self.ports.host
        own = f"{host}:{self.ports.neighbour_base + k}"
        peers = [self._neighbour_dest.get((k, j), (host, self.ports.neighbour_base + j))
                 for j in range(len(self._ids)) if j != k]
        peers += [a.address for a in self._attackers if a.attack == "replay"]
        return f"peers:bind={own}," + ",".join(f"{h}:{p}" for h, p in peers)

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        """Put the proxies in place and start the attackers (before any process starts)."""
        for link in self._links:
            link.apply(link.wanted([s for s in link.faults if s.active(None)]))
        for attacker in self._attackers:
            attacker.start()
        self._switch_attackers({})

    def _mission_time(self, spec: FaultSpec, now_s: float, t0: Mapping[int, float | None]) -> float | None:
        ref = spec.vehicle if spec.vehicle is not None else next(
            (spec.get(key) for key in ("from", "to") if key in dict(spec.options)), None)
        if ref is not None:
            start = t0.get(ref)
        else:
            known = [t for t in t0.values() if t is not None]
            start = min(known) if known else None
        return None if start is None else now_s - start

    def poll(self, now_s: float, t0: Mapping[int, float | None]) -> list[int | None]:
        """Apply the faults due at ``now_s`` (Unix s); returns the processes to SIGKILL now (vehicle ids; ``None``
        for the emulator).

        Parameters
        ----------
        now_s : float
        t0 : mapping of int to float or None
            Each vehicle's mission start (Unix s; ``None``: not started).
        """
        for link in self._links:
            active = [s for s in link.faults if s.active(self._mission_time(s, now_s, t0))]
            if link.apply(link.wanted(active)):
                self._event(link.name, "impairment " + (", ".join(map(str, active)) or "off"), now_s, t0, active)
        self._switch_attackers(t0, now_s)
        kills: list[int | None] = []
        for timed in self._timed:
            t = self._mission_time(timed.spec, now_s, t0)
            if not timed.done and t is not None and t >= float(timed.spec.at_s or 0.0):
                timed.done = True
                kills.append(timed.spec.vehicle)
                self._event(str(timed.spec), "fired", now_s, t0, [timed.spec])
        return kills

    def _switch_attackers(self, t0: Mapping[int, float | None], now_s: float | None = None) -> None:
        now_s = time.time() if now_s is None else now_s
        for n, attacker in enumerate(self._attackers):
            on = attacker.spec.active(self._mission_time(attacker.spec, now_s, t0))
            if on != self._on.get(n, False):
                self._on[n] = on
                (attacker.enabled.set if on else attacker.enabled.clear)()
                self._event(str(attacker.spec), "start" if on else "end", now_s, t0, [attacker.spec])

    def _event(self, what: str, event: str, now_s: float, t0: Mapping[int, float | None],
               specs: Sequence[FaultSpec]) -> None:
        t = self._mission_time(specs[0], now_s, t0) if specs else None
        self.events.append({"fault": what, "event": event, "t_unix_s": round(now_s, 3),
                            "t_mission_s": None if t is None else round(t, 3)})
        log.warning("fault injection: %s: %s%s", what, event, "" if t is None else f" at mission time {t:.2f} s")

    def close(self) -> dict[str, Any]:
        """Stop every proxy and attacker; returns the events and counters (for the run's summary)."""
        return {"events": self.events,
                "proxies": {link.name: link.close() for link in self._links},
                "attackers": {str(a.spec): a.close() for a in self._attackers}}


def onboard_faults_args(faults: Sequence[FaultSpec], vehicle_id: int) -> list[str]:
    """The ``--fault`` arguments of one onboard process."""
    return [arg for s in faults if s.layer == "onboard" and s.vehicle == vehicle_id for arg in ("--fault", str(s))]


def emulator_faults_args(faults: Sequence[FaultSpec]) -> list[str]:
    """The ``--fault`` arguments of the emulator."""
    return [arg for s in faults if s.layer == "emulator" for arg in ("--fault", str(s))]

