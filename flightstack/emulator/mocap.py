"""The world's motion-capture system: each vehicle's pose as ``ATT_POS_MOCAP`` to its onboard process.

A :class:`MocapPublisher` samples one vehicle's true pose at ``rate_hz`` (world time), adds Gaussian position and
attitude noise, drops frames with probability ``dropout``, and delivers each frame ``latency_s`` plus a uniform
random jitter in ``[0, latency_jitter_s]`` after its capture on UDP, in the wire format of
:func:`flightstack.comms.mavlink.encode_mocap_pose` (the same code the onboard process decodes it with). Frames are
delivered in capture order, as a mocap system sends them: a frame whose jitter would let it overtake the one captured
ahead of it waits for that one. ``time_usec`` is the capture time on the mocap clock: ``epoch_us`` plus the world time
of the capture.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.comms.mavlink import (
    MOCAP_COMPONENT_ID,
    MOCAP_SYSTEM_ID,
    MavlinkCodec,
    TlogWriter,
    UdpEndpoint,
    encode_mocap_pose,
)
from flightstack.config import ConfigError
from flightstack.emulator.telemetry import next_due_s

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MocapConfig:
    """Motion-capture stream settings.

    Attributes
    ----------
    rate_hz : float
        Frames per second (0 disables the stream).
    latency_s : float
        Capture-to-delivery delay, s.
    latency_jitter_s : float
        Extra delay of each frame, uniform in ``[0, latency_jitter_s]``, s (0: every frame takes ``latency_s``). A
        frame is never delivered before the one captured ahead of it.
    pos_noise_m : float
        Standard deviation of the position noise per axis, m.
    rot_noise_rad : float
        Standard deviation of the attitude noise (small rotation per axis), rad.
    dropout : float
        Probability that a frame is lost, in [0, 1).
    """

    rate_hz: float = 100.0
    latency_s: float = 0.005
    latency_jitter_s: float = 0.0
    pos_noise_m: float = 0.0005
    rot_noise_rad: float = 0.002
    dropout: float = 0.0

    def __post_init__(self) -> None:
        checks = (("rate_hz", self.rate_hz >= 0.0), ("latency_s", 0.0 <= self.latency_s <= 5.0),
                  ("latency_jitter_s", 0.0 <= self.latency_jitter_s <= 5.0),
                  ("pos_noise_m", self.pos_noise_m >= 0.0), ("rot_noise_rad", self.rot_noise_rad >= 0.0),
                  ("dropout", 0.0 <= self.dropout < 1.0))
        for key, ok in checks:
            value = getattr(self, key)
            if not ok or not math.isfinite(value):
                raise ConfigError("out of range", key_path=f"mocap.{key}", value=value,
                                  allowed="rate_hz >= 0, 0 <= latency_s <= 5, 0 <= latency_jitter_s <= 5, noise >= 0, "
                                          "0 <= dropout < 1")


class MocapPublisher:
    """Samples and sends one vehicle's mocap frames.

    Parameters
    ----------
    config : MocapConfig
    endpoint : UdpEndpoint
        Socket to send from.
    destination : tuple of (str, int)
        Where the onboard process listens.
    epoch_us : int
        Mocap clock at world time 0, us.
    rng : numpy.random.Generator
        Noise and dropout source.
    tlog : TlogWriter or None
        Log of the frames sent.

    Attributes
    ----------
    frame_filter : callable or None
        Fault injection (:mod:`flightstack.emulator.faults`): ``frame_filter(t_s, pos_enu_m, q_wxyz, time_usec)``
        returns the frame to send instead, or ``None`` to drop it (counted in ``dropped``); ``None`` (the default):
        frames go out as captured.
    """

    def __init__(self, config: MocapConfig, endpoint: UdpEndpoint, destination: tuple[str, int], *, epoch_us: int,
                 rng: np.random.Generator, tlog: TlogWriter | None = None) -> None:
        self.config = config
        self.endpoint = endpoint
        self.destination = destination
        self.epoch_us = int(epoch_us)
        self.rng = rng
        self.tlog = tlog
        self.codec = MavlinkCodec(MOCAP_SYSTEM_ID, MOCAP_COMPONENT_ID)
        self.period_s = 1.0 / config.rate_hz if config.rate_hz > 0 else math.inf
        self._next_capture_s = 0.0
        self._queue: deque[tuple[float, bytes]] = deque()
        self._last_delivery_s = -math.inf
        self.captured = 0
        self.dropped = 0
        self.sent = 0
        self.frame_filter: Callable[[float, Array, Array, int], tuple[Array, Array, int] | None] | None = None

    def tick(self, t_s: float, state: Array) -> None:
        """Capture a frame if one is due at world time ``t_s`` and send the frames whose latency has passed."""
        if t_s + 1e-9 >= self._next_capture_s:
            self._next_capture_s = next_due_s(self._next_capture_s, self.period_s, t_s)
            self._capture(t_s, state)
        while self._queue and self._queue[0][0] <= t_s + 1e-9:
            _, packet = self._queue.popleft()
            self.endpoint.send(packet, self.destination)
            if self.tlog is not None:
                self.tlog.write(packet)
            self.sent += 1

    def _capture(self, t_s: float, state: Array) -> None:
        self.captured += 1
        if self.config.dropout > 0.0 and self.rng.random() < self.config.dropout:
            self.dropped += 1
            return
        cfg = self.config
        pos, q = state[0:3], state[6:10]
        if cfg.pos_noise_m > 0 or cfg.rot_noise_rad > 0:
            noise = self.rng.standard_normal(6)  # one draw per frame: position (3), then attitude (3)
            pos = pos + cfg.pos_noise_m * noise[0:3]
            q = frames.quat_multiply(q, frames.quat_from_rotvec(cfg.rot_noise_rad * noise[3:6]))
        time_usec = self.epoch_us + round(t_s * 1e6)
        if self.frame_filter is not None:
            frame = self.frame_filter(t_s, pos, q, time_usec)
            if frame is None:
                self.dropped += 1
                return
            pos, q, time_usec = frame
        packet = encode_mocap_pose(self.codec, time_usec, pos, q)
        delay_s = cfg.latency_s + (self.rng.uniform(0.0, cfg.latency_jitter_s) if cfg.latency_jitter_s > 0 else 0.0)
        self._last_delivery_s = max(t_s + delay_s, self._last_delivery_s)
        self._queue.append((self._last_delivery_s, packet))
