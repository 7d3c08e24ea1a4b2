"""``flightstack mocap-relay --site SITE``: the ground PC reads the mocap system and sends each vehicle its pose.

For every vehicle of the site, :class:`MocapRelay` opens the mocap system for the vehicle's rigid body
(:func:`flightstack.estimation.mocap.open_mocap_source`: the ``motioncapture`` library in a child process, the
site's up axis converted to ENU) and sends each new pose to ``companion:mocap_port`` as ``ATT_POS_MOCAP``
(:func:`flightstack.comms.mavlink.encode_mocap_pose`, the format the onboard process and the preflight read), from
the ground PC's address, with system id :data:`~flightstack.comms.mavlink.MOCAP_SYSTEM_ID`.

Capture stamps: ``time_usec`` is the pose's capture time on the ground PC's clock, its arrival from the mocap
system minus the site's ``mocap.latency_s`` (the library reports no frame timestamps). Companions whose clocks are
synchronized to the ground PC can therefore measure the whole capture-to-arrival delay, and the preflight measures
their clock offset from it.

Only the newest pose of a body is sent when several wait (the older ones are counted ``superseded``). Every
``report_every_s`` the relay logs, per body, the rate of poses sent and the capture-to-send latency (median, p95,
max); :meth:`MocapRelay.run` returns (and the CLI writes) a JSON summary of the same per body.
"""

from __future__ import annotations

import logging
import math
import selectors
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from flightstack.comms.mavlink import (
    MOCAP_COMPONENT_ID,
    MOCAP_SYSTEM_ID,
    MavlinkCodec,
    MavlinkError,
    UdpEndpoint,
    encode_mocap_pose,
)
from flightstack.config import ConfigError
from flightstack.errors import FlightstackError
from flightstack.estimation.mocap import MocapSource, MocapSourceError, open_mocap_source
from flightstack.lab.site import SiteConfig, VehicleSite
from flightstack.stats import sample_stats

__all__ = ["MocapRelay", "RelayError"]

log = logging.getLogger(__name__)

#: Latencies kept per body for the summary's percentiles.
_KEEP_LATENCIES = 100_000


class RelayError(FlightstackError):
    """The relay cannot start (mocap system unreachable, address not local)."""


@dataclass
class _Body:
    vehicle: VehicleSite
    source: MocapSource
    sent: int = 0
    superseded: int = 0
    window_sent: int = 0
    window_latency_ms: list[float] = field(default_factory=list)
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=_KEEP_LATENCIES))

    @property
    def destination(self) -> tuple[str, int]:
        return self.vehicle.companion, self.vehicle.mocap_port


class MocapRelay:
    """Relays the site's mocap poses to the companions.

    Parameters
    ----------
    site : SiteConfig
        Its ``mocap`` must be ``kind: relay`` with a ``system`` the relay can read.
    vehicle_ids : sequence of int, optional
        The vehicles to serve (default: every vehicle of the site).
    connect_timeout_s : float
        How long the mocap system may take to answer, s.
    report_every_s : float
        Period of the rate and latency log lines, s.

    Raises
    ------
    ConfigError
        If the site has no mocap system for the relay to read.
    RelayError
        If the ground address is not local or the mocap system cannot be opened.
    """

    def __init__(self, site: SiteConfig, *, vehicle_ids: list[int] | None = None, connect_timeout_s: float = 5.0,
                 report_every_s: float = 5.0) -> None:
        mocap = site.mocap
        spec = mocap.reader_spec
        if mocap.kind != "relay" or spec is None:
            raise ConfigError("nothing for the relay to read", key_path="mocap", file=site.source,
                              value={"kind": mocap.kind, "system": mocap.system},
                              allowed="kind: relay with system: vicon, optitrack, qualisys, vrpn or mock")
        if not (math.isfinite(report_every_s) and report_every_s > 0):
            raise ConfigError("out of range", key_path="report_every_s", value=report_every_s, allowed="> 0 s")
        self.site = site
        self.spec = spec
        self.report_every_s = float(report_every_s)
        self.counters: Counter[str] = Counter()
        self.error: str | None = None
        vehicles = [site.vehicle(i) for i in vehicle_ids] if vehicle_ids is not None else list(site.vehicles)
        self._stop = threading.Event()
        self._bodies: list[_Body] = []
        try:
            self.endpoint = UdpEndpoint(site.ground.address, 0)
        except MavlinkError as exc:
            raise RelayError(f"{exc} (is ground.address {site.ground.address} an address of this PC?)") from None
        self.codec = MavlinkCodec(MOCAP_SYSTEM_ID, MOCAP_COMPONENT_ID)

        def open_body(vehicle: VehicleSite) -> MocapSource:
            return open_mocap_source(spec, body=vehicle.body, connect_timeout_s=connect_timeout_s,
                                     up_axis=mocap.up_axis, latency_s=mocap.latency_s,
                                     backend_options=mocap.options)

        # One reader per body, each a child process. They are opened from this thread, one after the other: a
        # reader's child dies with the thread that started it (parent-death signal), so no worker threads here.
        errors = []
        for vehicle in vehicles:
            try:
                self._bodies.append(_Body(vehicle, open_body(vehicle)))
            except MocapSourceError as exc:
                errors.append(f"{vehicle.body}: {exc}")
        if errors:
            self.close()
            raise RelayError("; ".join(errors))
        self.selector = selectors.DefaultSelector()
        for body in self._bodies:
            self.selector.register(body.source.fileno(), selectors.EVENT_READ)
        log.info("relaying %s to %s from %s:%d", spec,
                 ", ".join(f"{b.vehicle.body} -> {b.destination[0]}:{b.destination[1]}" for b in self._bodies),
                 *self.endpoint.address)

    def stop(self) -> None:
        """Make :meth:`run` return (from another thread or a signal handler)."""
        self._stop.set()

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Relay until :meth:`stop`, ``duration_s`` or a mocap stream failure; returns the summary.

        Returns
        -------
        dict
            ``site``, ``spec``, ``started_unix_s``, ``duration_s``, ``error`` (``None``, or why the relay stopped
            early), ``send_errors`` and per body (``bodies``): ``vehicle_id``, ``destination``, ``sent``,
            ``rate_hz``, ``latency_ms`` (capture to send: median, p95, max), ``superseded`` and the mocap
            source's counters.
        """
        started = time.time()
        self.error = None
        next_report = started + self.report_every_s
        window_start = started
        while not self._stop.is_set():
            now = time.time()
            if duration_s is not None and now - started >= duration_s:
                break
            timeout = min(next_report - now, 0.2)
            if duration_s is not None:
                timeout = min(timeout, started + duration_s - now)
            self.selector.select(max(timeout, 0.0))
            for body in self._bodies:
                self._relay(body)
            dead = [b.vehicle.body for b in self._bodies if not getattr(b.source, "alive", True)]
            if dead:
                self.error = f"the mocap stream of {', '.join(dead)} failed (see the log)"
                log.error("%s: stopping the relay", self.error)
                break
            now = time.time()
            if now >= next_report:
                self._report(now - window_start)
                window_start, next_report = now, now + self.report_every_s
        return self.summary(time.time() - started, started)

    def _relay(self, body: _Body) -> None:
        samples = body.source.poll()
        if not samples:
            return
        body.superseded += len(samples) - 1
        sample = samples[-1]
        packet = encode_mocap_pose(self.codec, round(sample.t_capture_s * 1e6), sample.pos_enu_m,
                                   sample.q_enu_flu_wxyz)
        if not self.endpoint.send(packet, body.destination):
            self.counters["send_errors"] += 1
        latency_ms = (time.time() - sample.t_capture_s) * 1e3
        body.sent += 1
        body.window_sent += 1
        body.window_latency_ms.append(latency_ms)
        body.latency_ms.append(latency_ms)

    def _report(self, window_s: float) -> None:
        for body in self._bodies:
            stats = sample_stats(body.window_latency_ms)
            if body.window_sent == 0:
                log.warning("%s: no pose for %.1f s (is the rigid body visible and named %r?)", body.vehicle.body,
                            window_s, body.vehicle.body)
            else:
                log.info("%s -> %s:%d: %.1f Hz, latency median %.1f ms, p95 %.1f ms, max %.1f ms",
                         body.vehicle.body, *body.destination, body.window_sent / window_s, stats["median"],
                         stats["p95"], stats["max"])
            body.window_sent = 0
            body.window_latency_ms.clear()

    def summary(self, duration_s: float, started_unix_s: float) -> dict[str, Any]:
        """The run's summary (see :meth:`run`)."""
        return {
            "site": self.site.name,
            "spec": self.spec,
            "started_unix_s": started_unix_s,
            "duration_s": duration_s,
            "error": self.error,
            "send_errors": self.counters["send_errors"],
            "bodies": {b.vehicle.body: {
                "vehicle_id": b.vehicle.id,
                "destination": f"{b.destination[0]}:{b.destination[1]}",
                "sent": b.sent,
                "rate_hz": b.sent / duration_s if duration_s > 0 else None,
                "latency_ms": sample_stats(b.latency_ms),
                "superseded": b.superseded,
                "counters": dict(b.source.counters),
            } for b in self._bodies},
        }

    def close(self) -> None:
        """End the mocap readers and close the socket."""
        for body in self._bodies:
            body.source.close()
        if hasattr(self, "selector"):
            self.selector.close()
        self.endpoint.close()

    def __enter__(self) -> MocapRelay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
