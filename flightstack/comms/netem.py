"""Link impairment proxy: a UDP relay that loses, delays, duplicates, reorders and corrupts datagrams on purpose.

The kernel's ``netem`` queueing discipline is not available everywhere (containers, CI machines, no root), so this
is its portable stand-in for fault tests and for users: put an :class:`ImpairmentProxy` between an onboard process
and its PX4 link, its mocap stream or the neighbour channel (``flightstack netem --listen ... --forward ...``).

Topology
--------
Datagrams arriving at the *listen* address are sent on to the *forward* address (the **forward** direction);
datagrams the forward address sends back to the proxy go to the last client address seen on the listen socket (the
**reverse** direction), so the proxy can sit in a two-way link such as PX4's. Datagrams reaching the proxy's
forward-side socket from any other address are dropped (counted ``reverse_foreign``): the proxy is no open relay.

Impairments
-----------
Each direction has its own :class:`ImpairmentConfig` and its own random stream. For every datagram, in this order:

``loss``
    dropped with probability ``loss`` (counted ``dropped``);
``corrupt``
    with probability ``corrupt`` one byte, chosen uniformly, is XORed with a value 1..255, so it always changes
    (``corrupted``; empty datagrams are left alone);
``delay_s``, ``jitter_s``
    held for ``delay_s + U(-jitter_s, +jitter_s)`` seconds (uniform jitter, clipped at 0). Jitter never reorders:
    a datagram is never released before the one that arrived before it in the same direction (kernel netem without
    a rate does reorder under jitter); reordering is only what ``reorder`` asks for;
``duplicate``
    with probability ``duplicate`` the datagram is sent twice, back to back (``duplicated``);
``reorder``
    with probability ``reorder`` the datagram is held back when it is due and sent right after the next datagram
    of its direction, i.e. the two swap places (``reordered``); if no datagram follows within
    :data:`REORDER_MAX_HOLD_S` it is sent anyway.

All random draws of a datagram are made when it arrives, a fixed number per datagram, so a given sequence of
datagrams gets the same fate for a given ``seed`` whatever the timing. Each direction queues at most ``max_queue``
datagrams; more are dropped (``overflow``).

Counters (:attr:`ImpairmentProxy.counters`) are ``forward_<name>`` and ``reverse_<name>`` for every name of
:data:`COUNTER_NAMES`, plus ``reverse_no_client`` (a reply before any client was heard) and ``reverse_foreign``.
They are logged every ``stats_every_s`` and when the proxy stops.
"""

from __future__ import annotations

import logging
import math
import random
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from flightstack.config import ConfigError
from flightstack.errors import FlightstackError

__all__ = [
    "COUNTER_NAMES",
    "DEFAULT_MAX_QUEUE",
    "REORDER_MAX_HOLD_S",
    "ImpairmentConfig",
    "ImpairmentProxy",
    "NetemError",
    "parse_address",
]

log = logging.getLogger(__name__)

#: Per-direction counters: datagrams received, sent (duplicates included), lost on purpose, dropped for a full
#: queue, duplicated, held back for reordering, corrupted, and sends that failed.
COUNTER_NAMES = ("in", "sent", "dropped", "overflow", "duplicated", "reordered", "corrupted", "send_errors")
#: Datagrams one direction may hold at once (queued for their delay, plus one held back for reordering).
DEFAULT_MAX_QUEUE = 4096
#: Longest a datagram held back for reordering waits for a successor before it is sent anyway, s.
REORDER_MAX_HOLD_S = 0.1

_DIRECTIONS = ("forward", "reverse")
_MAX_READS = 256  # datagrams read from one socket per wakeup, so that releases are not starved
_IDLE_WAKE_S = 0.2  # longest select() timeout: how soon a stop request from a signal handler is seen
_RCVBUF_BYTES = 1 << 20
_MAX_DATAGRAM = 65535
_DRAWS = 7  # random numbers drawn per datagram (see _Direction.admit)


class NetemError(FlightstackError):
    """The proxy cannot start: an address cannot be resolved or bound."""


def _check_fraction(value: object, key: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ConfigError("not a probability", key_path=key, value=value, allowed="a number from 0 to 1")


def _check_duration(value: object, key: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
        raise ConfigError("out of range", key_path=key, value=value, allowed="a finite number of seconds >= 0")


@dataclass(frozen=True)
class ImpairmentConfig:
    """What one direction of an :class:`ImpairmentProxy` does to its datagrams (see the module notes).

    Attributes
    ----------
    loss : float
        Probability that a datagram is dropped, 0..1.
    delay_s : float
        Mean delay, s.
    jitter_s : float
        Half-width of the uniform jitter around ``delay_s``, s.
    duplicate : float
        Probability that a datagram is sent twice, 0..1.
    reorder : float
        Probability that a datagram swaps places with the next one, 0..1.
    corrupt : float
        Probability that one byte of a datagram is changed, 0..1.
    seed : int
        Seed of the direction's random stream.

    Raises
    ------
    ConfigError
        On a probability outside 0..1, a negative or non-finite time, a seed that is not an integer.
    """

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for key in ("loss", "duplicate", "reorder", "corrupt"):
            _check_fraction(getattr(self, key), key)
        for key in ("delay_s", "jitter_s"):
            _check_duration(getattr(self, key), key)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError("not an integer", key_path="seed", value=self.seed, allowed="an integer seed")


def parse_address(text: str, key_path: str = "address") -> tuple[str, int]:
    """``HOST:PORT`` as ``(host, port)``.

    Parameters
    ----------
    text : str
        E.g. ``"127.0.0.1:14540"`` or ``"localhost:0"`` (port 0: any free port, for a listen address).
    key_path : str, optional
        Where the text came from, for the error message (e.g. ``"--listen"``).

    Returns
    -------
    tuple of (str, int)

    Raises
    ------
    ConfigError
        If it is not ``HOST:PORT`` with a port 0..65535.
    """
    host, sep, port_text = str(text).rpartition(":")
    if not sep or not host or not port_text.isdigit() or int(port_text) > 65535:
        raise ConfigError("not an address", key_path=key_path, value=text, allowed="HOST:PORT, port 0..65535")
    return host, int(port_text)


class _Direction:
    """One direction's random stream, queue, held-back datagram and counters."""

    def __init__(self, name: str, config: ImpairmentConfig, max_queue: int) -> None:
        self.name = name
        self.config = config
        self.max_queue = max_queue
        self.rng = random.Random(f"{config.seed}:{name}")
        #: (due, datagram, copies, hold back), due times non-decreasing.
        self.queue: deque[tuple[float, bytes, int, bool]] = deque()
        #: The datagram held back for reordering: (deadline, datagram, copies).
        self.held: tuple[float, bytes, int] | None = None
        self.last_due = -math.inf
        self.counts = dict.fromkeys(COUNTER_NAMES, 0)

    def admit(self, data: bytes, now: float) -> None:
        """Decide the fate of a datagram that arrived at ``now`` (monotonic s) and queue it."""
        cfg, counts = self.config, self.counts
        lose, corrupt, u_pos, u_flip, u_delay, dup, hold = (self.rng.random() for _ in range(_DRAWS))
        counts["in"] += 1
        if lose < cfg.loss:
            counts["dropped"] += 1
            return
        if len(self.queue) + (self.held is not None) >= self.max_queue:
            counts["overflow"] += 1
            return
        if corrupt < cfg.corrupt and data:
            i = int(u_pos * len(data))
            data = data[:i] + bytes([data[i] ^ (1 + int(u_flip * 255))]) + data[i + 1:]
            counts["corrupted"] += 1
        due = max(now + max(0.0, cfg.delay_s + cfg.jitter_s * (2.0 * u_delay - 1.0)), self.last_due)
        self.last_due = due
        copies = 1
        if dup < cfg.duplicate:
            copies = 2
            counts["duplicated"] += 1
        self.queue.append((due, data, copies, hold < cfg.reorder))

    def next_due(self) -> float:
        """When something is due next (monotonic s; ``inf``: nothing waits)."""
        head = self.queue[0][0] if self.queue else math.inf
        return min(head, self.held[0]) if self.held is not None else head

    def release(self, now: float, send: Callable[[bytes], bool | None]) -> None:
        """Send everything due at ``now``, in order of due time (``send`` returns whether it worked, or ``None``
        when there is nobody to send to)."""
        while True:
            head_due = self.queue[0][0] if self.queue else math.inf
            held_due = self.held[0] if self.held is not None else math.inf
            if min(head_due, held_due) > now:
                return
            if held_due < head_due:  # nothing followed in time: it goes out in order after all
                self._emit(self.held[1], self.held[2], send)  # type: ignore[index]
                self.held = None
                continue
            _, data, copies, hold = self.queue.popleft()
            if hold and self.held is None:
                self.held = (head_due + REORDER_MAX_HOLD_S, data, copies)
                self.counts["reordered"] += 1
                continue
            self._emit(data, copies, send)
            if self.held is not None:
                self._emit(self.held[1], self.held[2], send)
                self.held = None

    def _emit(self, data: bytes, copies: int, send: Callable[[bytes], bool | None]) -> None:
        for _ in range(copies):
            ok = send(data)
            if ok:
                self.counts["sent"] += 1
            elif ok is not None:
                self.counts["send_errors"] += 1


def _udp_socket(host: str, port: int, what: str) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
        sock.bind((host, port))
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise NetemError(f"cannot bind the {what} socket to {host}:{port}: {exc.strerror or exc}") from None
    return sock


def _resolve(host: str, port: int) -> tuple[str, int]:
    try:
        info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except OSError as exc:
        raise NetemError(f"cannot resolve the forward address {host}:{port}: {exc}") from None
    address = info[0][4]
    return str(address[0]), int(address[1])


class ImpairmentProxy:
    """A two-way UDP relay that impairs both directions (see the module notes).

    Parameters
    ----------
    listen : tuple of (str, int)
        Address clients send to; port 0 picks a free one (see :attr:`listen_address`).
    forward : tuple of (str, int)
        Where their datagrams go.
    config : ImpairmentConfig
        Impairments of the forward direction (listen -> forward).
    reverse : ImpairmentConfig, optional
        Impairments of the reverse direction (forward -> last client); default ``config``.
    max_queue : int, optional
        Datagrams each direction may hold at once; more are dropped and counted ``overflow``.
    stats_every_s : float, optional
        Log the counters this often (info level); ``None``: only when the proxy stops.

    Raises
    ------
    ConfigError
        On a bad ``max_queue`` or ``stats_every_s``, or a configuration that is not an :class:`ImpairmentConfig`.
    NetemError
        If the forward address cannot be resolved, a socket cannot be bound, or the proxy would forward to itself.

    Notes
    -----
    Use :meth:`start` / :meth:`close` (or ``with``) to run it in a daemon thread, or :meth:`run` in the foreground.
    The loop sleeps in ``select`` until the next datagram is due or one arrives (at most 0.2 s, to see a stop
    request); it never spins.
    """

    def __init__(self, listen: tuple[str, int], forward: tuple[str, int], config: ImpairmentConfig,
                 reverse: ImpairmentConfig | None = None, *, max_queue: int = DEFAULT_MAX_QUEUE,
                 stats_every_s: float | None = None) -> None:
        reverse = config if reverse is None else reverse
        for key, cfg in (("config", config), ("reverse", reverse)):
            if not isinstance(cfg, ImpairmentConfig):
                raise ConfigError("not an ImpairmentConfig", key_path=key, value=cfg)
        if isinstance(max_queue, bool) or not isinstance(max_queue, int) or max_queue < 1:
            raise ConfigError("out of range", key_path="max_queue", value=max_queue, allowed="an integer >= 1")
        if stats_every_s is not None and not (isinstance(stats_every_s, (int, float)) and stats_every_s > 0
                                              and math.isfinite(stats_every_s)):
            raise ConfigError("out of range", key_path="stats_every_s", value=stats_every_s,
                              allowed="a finite number of seconds > 0, or None")
        self.forward_address = _resolve(*forward)
        self._listen = _udp_socket(listen[0], listen[1], "listen")
        host, port = self._listen.getsockname()[:2]
        self._listen_address = (str(host), int(port))
        try:
            if self._listen_address == self.forward_address:
                raise NetemError(f"the proxy would forward to itself ({forward[0]}:{forward[1]})")
            self._upstream = _udp_socket("0.0.0.0", 0, "forward-side")
        except NetemError:
            self._listen.close()
            raise
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector = selectors.DefaultSelector()
        for sock in (self._listen, self._upstream, self._wake_r):
            self._selector.register(sock, selectors.EVENT_READ)
        self._directions = {"forward": _Direction("forward", config, max_queue),
                            "reverse": _Direction("reverse", reverse, max_queue)}
        self._extra = {"reverse_no_client": 0, "reverse_foreign": 0}
        self._client: tuple[str, int] | None = None
        self.stats_every_s = stats_every_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ public
    @property
    def listen_address(self) -> tuple[str, int]:
        """The address the listen socket is bound to (the actual port when 0 was asked for)."""
        return self._listen_address

    @property
    def client_address(self) -> tuple[str, int] | None:
        """The last client heard on the listen socket (where replies go), if any."""
        return self._client

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot of the counters: ``forward_<name>``, ``reverse_<name>`` (:data:`COUNTER_NAMES`) and
        ``reverse_no_client``, ``reverse_foreign``."""
        out = {f"{d}_{name}": value for d in _DIRECTIONS for name, value in self._directions[d].counts.items()}
        out.update(self._extra)
        return out

    def start(self) -> ImpairmentProxy:
        """Run the relay in a daemon thread; returns ``self``."""
        if self._closed:
            raise NetemError("the proxy is closed")
        if self._thread is None:
            self._thread = threading.Thread(target=self.run, args=(self._stop,), name="netem", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread (if started), close the sockets; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._selector.close()
        for sock in (self._listen, self._upstream, self._wake_r, self._wake_w):
            sock.close()

    def run(self, stop: threading.Event) -> None:
        """Relay until ``stop`` is set (or :meth:`close` is called); the counters are logged at the end.

        Parameters
        ----------
        stop : threading.Event
            Set it (from another thread or a signal handler) to end the loop.
        """
        log.info("netem %s:%d -> %s:%d: forward %s, reverse %s", *self.listen_address, *self.forward_address,
                 self._directions["forward"].config, self._directions["reverse"].config)
        next_stats = time.monotonic() + self.stats_every_s if self.stats_every_s else math.inf
        try:
            while not (stop.is_set() or self._stop.is_set()):
                now = time.monotonic()
                self._release(now)
                if now >= next_stats:
                    self._log_counters("counters")
                    next_stats = now + self.stats_every_s  # type: ignore[operator]
                due = min(next_stats, *(d.next_due() for d in self._directions.values()))
                try:
                    events = self._selector.select(min(max(due - time.monotonic(), 0.0), _IDLE_WAKE_S))
                except (OSError, ValueError):  # closed under us
                    break
                for key, _ in events:
                    self._read(key.fileobj)  # type: ignore[arg-type]
        finally:
            self._log_counters("final counters")

    def __enter__(self) -> ImpairmentProxy:
        """``with ImpairmentProxy(...) as proxy:`` starts the thread; leaving the block closes the proxy."""
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ loop
    def _read(self, sock: socket.socket) -> None:
        if sock is self._wake_r:
            try:
                sock.recv(64)
            except OSError:
                pass
            return
        for _ in range(_MAX_READS):
            try:
                data, address = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP errors of earlier sends (ECONNREFUSED), a closed socket
                continue
            now = time.monotonic()  # after the datagram arrived: its delay is never shortened
            address = (str(address[0]), int(address[1]))
            if sock is self._listen:
                self._client = address
                self._directions["forward"].admit(data, now)
            elif address == self.forward_address:
                self._directions["reverse"].admit(data, now)
            else:
                self._extra["reverse_foreign"] += 1

    def _release(self, now: float) -> None:
        self._directions["forward"].release(now, self._send_forward)
        self._directions["reverse"].release(now, self._send_reverse)

    def _send_forward(self, data: bytes) -> bool | None:
        return self._sendto(self._upstream, data, self.forward_address)

    def _send_reverse(self, data: bytes) -> bool | None:
        if self._client is None:
            self._extra["reverse_no_client"] += 1
            return None
        return self._sendto(self._listen, data, self._client)

    @staticmethod
    def _sendto(sock: socket.socket, data: bytes, address: tuple[str, int]) -> bool:
        try:
            sock.sendto(data, address)
            return True
        except OSError:
            return False

    def _log_counters(self, what: str) -> None:
        c = self.counters
        parts = [f"{d} " + " ".join(f"{name} {c[f'{d}_{name}']}" for name in COUNTER_NAMES) for d in _DIRECTIONS]
        log.info("netem %s:%d -> %s:%d %s: %s; reverse no_client %d foreign %d", *self.listen_address,
                 *self.forward_address, what, "; ".join(parts), c["reverse_no_client"], c["reverse_foreign"])
