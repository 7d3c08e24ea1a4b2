"""Motion-capture inputs of the onboard process: ``ATT_POS_MOCAP`` over UDP, or a mocap system directly.

:func:`open_mocap_source` takes a spec string:

``udp:HOST:PORT`` (alias ``mavlink:HOST:PORT``)
    Binds a non-blocking UDP socket and decodes ``ATT_POS_MOCAP`` (NED/FRD on the wire, ENU/FLU here) as the
    emulator's mocap publisher or a ground relay sends it, one stream per vehicle. The capture time is the message's
    ``time_usec`` (mocap clock) plus ``clock_offset_s``.
``vicon:HOST``, ``optitrack:HOST``, ``qualisys:HOST``, ``vrpn:HOST``, ``mock:RIGID_BODIES``
    A mocap system through the ``motioncapture`` library. Its ``connect`` and ``waitForNextFrame`` block, and
    ``connect`` holds the Python interpreter lock while it looks for its host (a missing Vicon or OptiTrack server
    blocks it forever), so the library runs in a child process (spawned, ended by :meth:`MocapSource.close`, and
    by the kernel if this process dies) that sends each frame's pose over a socket pair; a missing system is a
    :class:`MocapSourceError` after ``connect_timeout_s``. The socket pair's kernel queue is the bounded frame
    queue: a frame that finds it full is dropped and counted ``overflow``. The library's Python binding exposes no
    frame timestamp, so the capture time is the arrival time minus ``latency_s``. Positions are in metres; the mocap
    world is taken as Z-up and ENU-aligned, or Y-up with ``up_axis="y"`` (:func:`flightstack.frames.mocap_y_up_to_enu`).
    The mock backend's rigid bodies are ``name(x,y,z,qw,qx,qy,qz)`` separated by ``;`` (checked: the quaternion is
    scalar-first, so ``cf1(1,2,3,1,0,0,0)`` is level, heading east).

Only the source's own body is kept: poses of other bodies are counted (``other_bodies``) and ignored. Every source
counts what it dropped in :attr:`MocapSource.counters` and never raises from :meth:`MocapSource.poll`. Times are
``time.time()`` seconds.
"""

from __future__ import annotations

import abc
import contextlib
import ctypes
import logging
import math
import multiprocessing
import select
import signal
import socket
import struct
import sys
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.comms.mavlink import MavlinkCodec, MavlinkError, UdpEndpoint, decode_mocap_pose
from flightstack.config import ConfigError
from flightstack.errors import FlightstackError

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

MOTIONCAPTURE_KINDS = ("vicon", "optitrack", "qualisys", "vrpn", "mock")
_ALLOWED_SPECS = ("udp:HOST:PORT, mavlink:HOST:PORT, vicon:HOST, optitrack:HOST, qualisys:HOST, vrpn:HOST, "
                  "mock:RIGID_BODIES")
#: How long the spawned child may take to import its modules before it starts connecting, s.
_WORKER_START_TIMEOUT_S = 60.0
#: Tolerance on the norm of a quaternion coming from a mocap system (it is renormalized).
_QUAT_NORM_TOLERANCE = 1e-3

# Child -> parent messages: one tag byte, then the payload.
_TAG_STATUS = b"S"  # utf-8 text: "connecting" or "connected"
_TAG_ERROR = b"E"  # utf-8 text
_TAG_NAMES = b"N"  # utf-8, the rigid bodies of the first frame, comma-separated
_TAG_FRAME = b"F"  # _FRAME struct
#: arrival time, has-body flag, position (3), quaternion w, x, y, z, other bodies in the frame, frames dropped before.
_FRAME = struct.Struct("<dB3d4dII")


@dataclass(frozen=True)
class MocapSample:
    """One pose of the vehicle's rigid body.

    Attributes
    ----------
    t_capture_s : float
        Capture time on this process's clock (``time.time()``), s.
    t_arrival_s : float
        When this process received it, s.
    pos_enu_m : ndarray, shape (3,)
        Position, ENU, m.
    q_enu_flu_wxyz : ndarray, shape (4,)
        Attitude FLU -> ENU, unit ``[w, x, y, z]``.
    body : str
        Rigid body name.
    """

    t_capture_s: float
    t_arrival_s: float
    pos_enu_m: Array
    q_enu_flu_wxyz: Array
    body: str


class MocapSourceError(FlightstackError):
    """A mocap source cannot be opened (socket, missing system, library error)."""


class MocapSource(abc.ABC):
    """A stream of one vehicle's mocap poses.

    Attributes
    ----------
    body : str
        The vehicle's rigid body name (given to every sample).
    counters : collections.Counter
        ``samples`` delivered and what was dropped (per source kind).
    """

    def __init__(self, body: str) -> None:
        self.body = body
        self.counters: Counter[str] = Counter()

    @abc.abstractmethod
    def poll(self) -> list[MocapSample]:
        """Every sample received since the last call, oldest first; never blocks, never raises."""

    @abc.abstractmethod
    def fileno(self) -> int:
        """File descriptor that becomes readable when samples wait (for selectors)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the socket (and end the child process, if any)."""

    def __enter__(self) -> MocapSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class UdpMocapSource(MocapSource):
    """``ATT_POS_MOCAP`` packets on a UDP port.

    Parameters
    ----------
    host, port : str, int
        Local address to bind (port 0 picks a free one, see :attr:`address`).
    body : str
        Rigid body name given to the samples (the stream is the vehicle's own).
    clock_offset_s : float
        Added to ``time_usec * 1e-6`` (this clock minus the mocap clock), s.

    Raises
    ------
    MocapSourceError
        If the port cannot be bound.

    Notes
    -----
    Counters: ``samples``, ``bad_packets`` (CRC, length, truncated), ``unknown_messages`` (ids not in the dialect),
    ``other_messages`` (well-formed messages that are not ``ATT_POS_MOCAP``), ``invalid_poses`` (non-finite or
    non-unit). The arrival time is the time of the :meth:`poll` that read the datagram.
    """

    def __init__(self, host: str, port: int, *, body: str, clock_offset_s: float = 0.0) -> None:
        super().__init__(body)
        try:
            self._endpoint = UdpEndpoint(host, port)
        except MavlinkError as exc:
            raise MocapSourceError(f"mocap source udp:{host}:{port}: {exc}") from None
        self.address = self._endpoint.address
        self.clock_offset_s = float(clock_offset_s)
        self._codec = MavlinkCodec(1, 0)  # decoding only: these ids are never sent

    def poll(self) -> list[MocapSample]:
        samples: list[MocapSample] = []
        datagrams = self._endpoint.receive()
        now = time.time()
        for data, _ in datagrams:
            result = self._codec.decode(data)
            self.counters["bad_packets"] += result.bad + result.truncated
            self.counters["unknown_messages"] += result.unknown
            for msg in result.messages:
                if msg.get_type() != "ATT_POS_MOCAP":
                    self.counters["other_messages"] += 1
                    continue
                pose = decode_mocap_pose(msg)
                if pose is None:
                    self.counters["invalid_poses"] += 1
                    continue
                samples.append(MocapSample(pose.time_usec * 1e-6 + self.clock_offset_s, now, pose.pos_enu_m,
                                           pose.q_enu_flu_wxyz, self.body))
        self.counters["samples"] += len(samples)
        return samples

    def fileno(self) -> int:
        return self._endpoint.fileno()

    def close(self) -> None:
        self._endpoint.close()


class MotionCaptureSource(MocapSource):
    """A mocap system through the ``motioncapture`` library, run in a child process.

    Parameters
    ----------
    kind : str
        ``"vicon"``, ``"optitrack"``, ``"qualisys"``, ``"vrpn"`` or ``"mock"``.
    options : mapping of str to str
        ``motioncapture.connect`` configuration, e.g. ``{"hostname": "192.168.1.10"}``.
    body : str
        The vehicle's rigid body name; other bodies are ignored.
    up_axis : {"z", "y"}
        The mocap world's vertical axis.
    latency_s : float
        Assumed capture-to-arrival delay: ``t_capture_s = t_arrival_s - latency_s``.
    connect_timeout_s : float
        How long the system may take to answer, s.

    Raises
    ------
    MocapSourceError
        If the library reports an error or the system does not answer within ``connect_timeout_s``.

    Notes
    -----
    Counters: ``samples``, ``other_bodies`` (poses of other rigid bodies), ``frames_without_body`` (frames in which
    the body was not seen), ``invalid_poses`` (non-finite or non-unit), ``overflow`` (frames the child dropped
    because the queue was full).
    """

    def __init__(self, kind: str, options: Mapping[str, str], *, body: str, up_axis: str = "z",
                 latency_s: float = 0.005, connect_timeout_s: float = 5.0) -> None:
        super().__init__(body)
        self.kind = kind
        self.up_axis = up_axis
        self.latency_s = float(latency_s)
        self.error: str | None = None
        self._names_logged = False
        self._sock, child_sock = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        context = multiprocessing.get_context("spawn")
        self._process = context.Process(target=_motioncapture_worker, args=(kind, dict(options), body, child_sock),
                                        name=f"flightstack-mocap-{kind}", daemon=True)
        try:
            self._process.start()
        finally:
            child_sock.close()
        where = options.get("hostname", options.get("rigid_bodies", ""))
        try:
            self._await_connection(f"{kind} system at {where!r}", connect_timeout_s)
        except BaseException:
            self.close()
            raise
        log.info("connected to the %s system at %r (body %r, %s-up)", kind, where, body, up_axis)

    def _await_connection(self, what: str, connect_timeout_s: float) -> None:
        deadline = time.monotonic() + _WORKER_START_TIMEOUT_S
        connecting = False
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                if connecting:
                    raise MocapSourceError(f"the {what} did not answer within {connect_timeout_s:g} s; check the "
                                           "host name, the network and that the mocap software is streaming")
                raise MocapSourceError(f"the motioncapture worker for the {what} did not start")
            readable, _, _ = select.select([self._sock], [], [], remaining)
            if not readable:
                continue
            data = self._sock.recv(65536)
            tag, text = data[:1], data[1:].decode("utf-8", errors="replace")
            if tag == _TAG_ERROR:
                raise MocapSourceError(f"the {what} cannot be opened: {text}")
            if tag == _TAG_STATUS and text == "connecting":
                connecting = True
                deadline = time.monotonic() + connect_timeout_s
            elif tag == _TAG_STATUS and text == "connected":
                return

    def poll(self) -> list[MocapSample]:
        samples: list[MocapSample] = []
        while True:
            try:
                data = self._sock.recv(65536)
            except OSError:  # BlockingIOError: nothing left
                break
            tag = data[:1]
            if tag == _TAG_FRAME and len(data) == 1 + _FRAME.size:
                sample = self._sample(_FRAME.unpack(data[1:]))
                if sample is not None:
                    samples.append(sample)
            elif tag == _TAG_NAMES and not self._names_logged:
                self._names_logged = True
                log.info("%s rigid bodies: %s (keeping %r)", self.kind, data[1:].decode("utf-8", "replace"),
                         self.body)
            elif tag == _TAG_ERROR and self.error is None:
                self.error = data[1:].decode("utf-8", errors="replace")
                log.error("the %s mocap stream failed: %s", self.kind, self.error)
        self.counters["samples"] += len(samples)
        return samples

    def _sample(self, values: tuple[Any, ...]) -> MocapSample | None:
        t_arrival, has_body = values[0], values[1]
        self.counters["other_bodies"] += values[9]
        self.counters["overflow"] += values[10]
        if not has_body:
            self.counters["frames_without_body"] += 1
            return None
        pos = np.array(values[2:5], dtype=float)
        q = np.array(values[5:9], dtype=float)
        norm = float(np.linalg.norm(q)) if np.isfinite(q).all() else math.nan
        if not (np.isfinite(pos).all() and abs(norm - 1.0) <= _QUAT_NORM_TOLERANCE):
            self.counters["invalid_poses"] += 1
            return None
        q = frames.quat_normalize(q)
        if self.up_axis == "y":
            pos, q = frames.mocap_y_up_to_enu(pos, q)
        return MocapSample(t_arrival - self.latency_s, t_arrival, pos, q, self.body)

    def fileno(self) -> int:
        return self._sock.fileno()

    @property
    def alive(self) -> bool:
        """Whether the child process still runs and has reported no error."""
        return self.error is None and self._process.is_alive()

    def close(self) -> None:
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(2.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(2.0)
        self._sock.close()


def _motioncapture_worker(kind: str, options: dict[str, str], body: str, sock: socket.socket) -> None:
    """Child process: connect, then send every frame's pose of ``body`` to the parent."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: die with the parent
    import motioncapture

    def send_text(tag: bytes, text: str) -> None:
        with contextlib.suppress(OSError):
            sock.send(tag + text.encode("utf-8")[:4000])

    send_text(_TAG_STATUS, "connecting")
    try:
        mocap = motioncapture.connect(kind, options)
    except Exception as exc:  # the library raises RuntimeError with its reason
        send_text(_TAG_ERROR, str(exc) or type(exc).__name__)
        return
    send_text(_TAG_STATUS, "connected")
    named = False
    dropped = 0
    nan4 = (math.nan,) * 4
    while True:
        try:
            mocap.waitForNextFrame()
            t_arrival = time.time()
            bodies = mocap.rigidBodies
        except Exception as exc:
            send_text(_TAG_ERROR, str(exc) or type(exc).__name__)
            return
        if not named:
            named = True
            send_text(_TAG_NAMES, ",".join(sorted(bodies)))
        rigid_body = bodies.get(body)
        others = len(bodies) - (rigid_body is not None)
        if rigid_body is None:
            payload = _FRAME.pack(t_arrival, 0, *nan4[:3], *nan4, others, dropped)
        else:
            rot = rigid_body.rotation
            payload = _FRAME.pack(t_arrival, 1, *map(float, rigid_body.position), rot.w, rot.x, rot.y, rot.z, others,
                                  dropped)
        try:
            sock.send(_TAG_FRAME + payload, socket.MSG_DONTWAIT)
            dropped = 0
        except BlockingIOError:
            dropped += 1
        except OSError:  # the parent closed its end
            return


def open_mocap_source(spec: str, *, body: str, clock_offset_s: float = 0.0, connect_timeout_s: float = 5.0,
                      up_axis: str = "z", latency_s: float = 0.005,
                      backend_options: Mapping[str, str] | None = None) -> MocapSource:
    """Open the mocap source a spec string names (see the module docstring).

    Parameters
    ----------
    spec : str
        ``udp:HOST:PORT``, ``mavlink:HOST:PORT``, ``vicon:HOST``, ``optitrack:HOST``, ``qualisys:HOST``,
        ``vrpn:HOST`` or ``mock:RIGID_BODIES``.
    body : str
        The vehicle's rigid body name.
    clock_offset_s : float
        UDP: added to the mocap capture stamps (this clock minus the mocap clock), s.
    connect_timeout_s : float
        Direct mocap systems: how long the system may take to answer, s.
    up_axis : {"z", "y"}
        Direct mocap systems: the mocap world's vertical axis.
    latency_s : float
        Direct mocap systems: assumed capture-to-arrival delay, s.
    backend_options : mapping of str to str, optional
        Direct mocap systems: extra ``motioncapture.connect`` options (e.g. ``{"port": "22223"}`` for Qualisys).

    Returns
    -------
    MocapSource

    Raises
    ------
    ConfigError
        If the spec or an option is invalid.
    MocapSourceError
        If the source cannot be opened.
    """
    kind, _, rest = str(spec).partition(":")
    if not isinstance(body, str) or not body:
        raise ConfigError("must be a non-empty rigid body name", key_path="mocap.body", value=body)
    for key, value, ok in (("clock_offset_s", clock_offset_s, math.isfinite(clock_offset_s)),
                           ("connect_timeout_s", connect_timeout_s,
                            math.isfinite(connect_timeout_s) and connect_timeout_s > 0),
                           ("latency_s", latency_s, math.isfinite(latency_s) and latency_s >= 0)):
        if not ok:
            raise ConfigError("out of range", key_path=f"mocap.{key}", value=value,
                              allowed="finite; connect_timeout_s > 0, latency_s >= 0")
    if up_axis not in ("z", "y"):
        raise ConfigError("unknown up axis", key_path="mocap.up_axis", value=up_axis, allowed="'z' or 'y'")
    if kind in ("udp", "mavlink"):
        host, _, port_text = rest.rpartition(":")
        if not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
            raise ConfigError("invalid mocap source", key_path="mocap.source", value=spec,
                              allowed=f"{kind}:HOST:PORT with PORT in 0..65535")
        return UdpMocapSource(host, int(port_text), body=body, clock_offset_s=clock_offset_s)
    if kind in MOTIONCAPTURE_KINDS and rest:
        options = {"rigid_bodies": rest} if kind == "mock" else {"hostname": rest}
        options.update(backend_options or {})
        return MotionCaptureSource(kind, options, body=body, up_axis=up_axis, latency_s=latency_s,
                                   connect_timeout_s=connect_timeout_s)
    raise ConfigError("unknown mocap source", key_path="mocap.source", value=spec, allowed=_ALLOWED_SPECS)
