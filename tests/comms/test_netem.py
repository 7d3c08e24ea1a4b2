"""The link impairment proxy over real UDP sockets on 127.0.0.1: relaying both ways, each impairment (loss within a
binomial tolerance, delay never shortened, duplicates, reordering, corruption), determinism per seed, the bounded
queue, clean shutdown, configuration errors, and the ``flightstack netem`` command."""

import logging
import math
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightstack.comms.netem import (
    COUNTER_NAMES,
    REORDER_MAX_HOLD_S,
    ImpairmentConfig,
    ImpairmentProxy,
    NetemError,
    parse_address,
)
from flightstack.config import ConfigError
from flightstack.emulator.testing import free_udp_port

REPO_ROOT = Path(__file__).resolve().parents[2]
HOST = "127.0.0.1"
GUARD_S = 10.0  # how long to wait for datagrams that must arrive (a guard against a hang, not a timing check)


def _socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind((HOST, 0))
    return sock


@pytest.fixture
def sink():
    """The forward target."""
    with _socket() as sock:
        yield sock


@pytest.fixture
def client():
    """The proxy's client."""
    with _socket() as sock:
        yield sock


def _proxy(sink: socket.socket, config: ImpairmentConfig, **kwargs) -> ImpairmentProxy:
    return ImpairmentProxy((HOST, 0), sink.getsockname(), config, **kwargs).start()


def _receive(sock: socket.socket, count: int) -> list[tuple[float, bytes, tuple[str, int]]]:
    """``count`` datagrams as (monotonic arrival time, data, sender)."""
    out = []
    deadline = time.monotonic() + GUARD_S
    while len(out) < count:
        remaining = deadline - time.monotonic()
        assert remaining > 0, f"only {len(out)} of {count} datagrams arrived"
        sock.settimeout(remaining)
        data, address = sock.recvfrom(65535)
        out.append((time.monotonic(), data, address))
    return out


def _nothing_more(sock: socket.socket) -> bool:
    sock.setblocking(False)
    try:
        sock.recvfrom(65535)
    except BlockingIOError:
        return True
    finally:
        sock.setblocking(True)
    return False


def _wait_for(predicate, what: str) -> None:
    deadline = time.monotonic() + GUARD_S
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.002)


def _settled(proxy: ImpairmentProxy, direction: str, count: int) -> bool:
    """Whether ``count`` datagrams came in and each has been sent, dropped or refused."""
    c = proxy.counters
    done = c[f"{direction}_dropped"] + c[f"{direction}_overflow"] + c[f"{direction}_sent"] \
        - c[f"{direction}_duplicated"]
    return c[f"{direction}_in"] == count and done == count


def _numbered(i: int, size: int = 16) -> bytes:
    return struct.pack("<I", i) + bytes(size - 4)


def _relay_numbered(proxy: ImpairmentProxy, client: socket.socket, sink: socket.socket, count: int) -> list[int]:
    """Send ``count`` numbered datagrams in batches; the numbers the sink got, in arrival order."""
    got: list[int] = []
    for start in range(0, count, 100):
        end = min(count, start + 100)
        for i in range(start, end):
            client.sendto(_numbered(i), proxy.listen_address)
        _wait_for(lambda end=end: _settled(proxy, "forward", end), "the batch")
        expected = proxy.counters["forward_sent"] - len(got)
        got += [struct.unpack_from("<I", data)[0] for _, data, _ in _receive(sink, expected)]
    return got


# --------------------------------------------------------------------------------------------------------------------
# Relaying


def test_relays_both_ways_to_the_last_client(sink, client):
    with _proxy(sink, ImpairmentConfig()) as proxy:
        client.sendto(b"ping", proxy.listen_address)
        ((_, data, upstream),) = _receive(sink, 1)
        assert data == b"ping" and proxy.client_address == client.getsockname()
        sink.sendto(b"pong", upstream)
        ((_, reply, source),) = _receive(client, 1)
        assert reply == b"pong" and source == proxy.listen_address
        with _socket() as second:  # replies follow the client that spoke last
            second.sendto(b"ping2", proxy.listen_address)
            _receive(sink, 1)
            sink.sendto(b"pong2", upstream)
            assert _receive(second, 1)[0][1] == b"pong2"
        _wait_for(lambda: _settled(proxy, "reverse", 2), "the counters")
        c = proxy.counters
        assert (c["forward_in"], c["forward_sent"], c["reverse_in"], c["reverse_sent"]) == (2, 2, 2, 2)
    assert set(c) == {f"{d}_{n}" for d in ("forward", "reverse") for n in COUNTER_NAMES} | {
        "reverse_no_client", "reverse_foreign"}


def test_datagrams_from_strangers_on_the_forward_side_are_not_relayed(sink, client):
    with _proxy(sink, ImpairmentConfig()) as proxy:
        client.sendto(b"hello", proxy.listen_address)
        upstream = _receive(sink, 1)[0][2]
        with _socket() as stranger:
            stranger.sendto(b"inject", upstream)
            _wait_for(lambda: proxy.counters["reverse_foreign"] == 1, "the stranger's datagram")
        assert proxy.counters["reverse_in"] == 0 and _nothing_more(client)


def test_each_direction_has_its_own_impairments(sink, client):
    with _proxy(sink, ImpairmentConfig(), reverse=ImpairmentConfig(loss=1.0)) as proxy:
        for i in range(20):
            client.sendto(_numbered(i), proxy.listen_address)
        upstream = _receive(sink, 20)[0][2]
        for i in range(20):
            sink.sendto(_numbered(i), upstream)
        _wait_for(lambda: _settled(proxy, "reverse", 20), "the replies")
        c = proxy.counters
        assert c["forward_sent"] == 20 and c["reverse_dropped"] == 20 and _nothing_more(client)


# --------------------------------------------------------------------------------------------------------------------
# Impairments


def test_loss_fraction_is_within_a_binomial_tolerance(sink, client):
    n, p = 2000, 0.3
    with _proxy(sink, ImpairmentConfig(loss=p, seed=11)) as proxy:
        got = _relay_numbered(proxy, client, sink, n)
        dropped = proxy.counters["forward_dropped"]
    assert len(got) == n - dropped == len(set(got))
    assert abs(dropped / n - p) <= 4.0 * math.sqrt(p * (1.0 - p) / n)
    assert got == sorted(got)  # loss alone never reorders


def test_same_seed_same_fate_other_seed_other_fate(sink, client):
    fates = []
    for seed in (5, 5, 6):
        with _proxy(sink, ImpairmentConfig(loss=0.5, seed=seed)) as proxy:
            fates.append(_relay_numbered(proxy, client, sink, 200))
    assert fates[0] == fates[1] and fates[0] != fates[2]


def test_delay_and_jitter_never_deliver_early_and_keep_the_order(sink, client):
    delay_s, jitter_s = 0.05, 0.02
    with _proxy(sink, ImpairmentConfig(delay_s=delay_s, jitter_s=jitter_s, seed=3)) as proxy:
        sent_at = []
        for i in range(30):
            sent_at.append(time.monotonic())
            client.sendto(_numbered(i), proxy.listen_address)
        got = _receive(sink, 30)
    numbers = [struct.unpack_from("<I", data)[0] for _, data, _ in got]
    assert numbers == list(range(30))
    assert all(t >= sent_at[i] + delay_s - jitter_s for (t, _, _), i in zip(got, numbers, strict=True))


def test_plain_delay_is_never_shortened(sink, client):
    with _proxy(sink, ImpairmentConfig(delay_s=0.08)) as proxy:
        for i in range(5):
            before = time.monotonic()
            client.sendto(_numbered(i), proxy.listen_address)
            ((arrived, _, _),) = _receive(sink, 1)
            assert arrived >= before + 0.08


def test_duplicates_are_sent_twice_and_counted(sink, client):
    n = 400
    with _proxy(sink, ImpairmentConfig(duplicate=0.5, seed=2)) as proxy:
        got = _relay_numbered(proxy, client, sink, n)
        duplicated = proxy.counters["forward_duplicated"]
    assert len(got) == n + duplicated and proxy.counters["forward_sent"] == n + duplicated
    assert sorted(set(got)) == list(range(n))
    assert sum(got.count(i) == 2 for i in range(n)) == duplicated
    assert abs(duplicated / n - 0.5) <= 4.0 * math.sqrt(0.25 / n)


def test_reordering_swaps_a_datagram_with_the_next_one(sink, client):
    # With a delay every datagram waits in the queue, so the swaps depend on the send times only (gaps under
    # REORDER_MAX_HOLD_S), not on when the proxy's thread happens to run.
    n = 20
    with _proxy(sink, ImpairmentConfig(delay_s=0.02, reorder=1.0)) as proxy:
        for i in range(n):
            client.sendto(_numbered(i), proxy.listen_address)
        got = [struct.unpack_from("<I", data)[0] for _, data, _ in _receive(sink, n)]
        reordered = proxy.counters["forward_reordered"]
    assert sorted(got) == list(range(n)) and got != list(range(n))
    assert all(abs(position - number) <= 1 for position, number in enumerate(got))  # neighbours swap
    assert reordered == sum(got[k] == got[k + 1] + 1 for k in range(n - 1))


def test_a_held_datagram_goes_out_alone_when_nothing_follows(sink, client):
    with _proxy(sink, ImpairmentConfig(reorder=1.0)) as proxy:
        before = time.monotonic()
        client.sendto(b"alone", proxy.listen_address)
        ((arrived, data, _),) = _receive(sink, 1)
    assert data == b"alone" and arrived >= before + REORDER_MAX_HOLD_S
    assert proxy.counters["forward_reordered"] == 1


def test_corruption_changes_exactly_one_byte(sink, client):
    payloads = [bytes(range(i, i + 32)) for i in range(20)]
    with _proxy(sink, ImpairmentConfig(corrupt=1.0, seed=9)) as proxy:
        for payload in payloads:
            client.sendto(payload, proxy.listen_address)
        got = [data for _, data, _ in _receive(sink, 20)]
        client.sendto(b"", proxy.listen_address)  # nothing to corrupt: passed on as it is
        assert _receive(sink, 1)[0][1] == b""
        assert proxy.counters["forward_corrupted"] == 20
    for sent, received in zip(payloads, got, strict=True):
        assert len(received) == len(sent)
        assert sum(a != b for a, b in zip(sent, received, strict=True)) == 1
    assert len({next(k for k in range(32) if s[k] != r[k]) for s, r in zip(payloads, got, strict=True)}) > 1


def test_queue_is_bounded_and_close_drops_what_waits(sink, client):
    proxy = _proxy(sink, ImpairmentConfig(delay_s=30.0), max_queue=10)
    for i in range(50):
        client.sendto(_numbered(i), proxy.listen_address)
    _wait_for(lambda: proxy.counters["forward_in"] == 50, "the datagrams")
    assert proxy.counters["forward_overflow"] == 40 and proxy.counters["forward_sent"] == 0
    proxy.close()
    assert _nothing_more(sink)


# --------------------------------------------------------------------------------------------------------------------
# Life cycle and configuration


def test_close_is_idempotent_frees_the_port_and_logs_the_counters(sink, client, caplog):
    caplog.set_level(logging.INFO, logger="flightstack.comms.netem")
    port = free_udp_port()
    proxy = ImpairmentProxy((HOST, port), sink.getsockname(), ImpairmentConfig(), stats_every_s=0.01).start()
    assert proxy.listen_address == (HOST, port)
    client.sendto(b"x", proxy.listen_address)
    _receive(sink, 1)
    _wait_for(lambda: any("netem" in r.message and " counters: forward in 1" in r.message
                          for r in caplog.records), "a periodic counters line")
    thread = proxy._thread
    proxy.close()
    proxy.close()
    assert thread is not None and not thread.is_alive()
    assert any("final counters: forward in 1 sent 1" in r.message for r in caplog.records)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
        again.bind((HOST, port))
    with pytest.raises(NetemError, match="closed"):
        proxy.start()


def test_run_in_the_foreground_until_stopped(sink, client):
    import threading

    proxy = ImpairmentProxy((HOST, 0), sink.getsockname(), ImpairmentConfig())
    stop = threading.Event()
    runner = threading.Thread(target=proxy.run, args=(stop,))
    runner.start()
    try:
        client.sendto(b"fg", proxy.listen_address)
        assert _receive(sink, 1)[0][1] == b"fg"
    finally:
        stop.set()
        runner.join(GUARD_S)
        proxy.close()
    assert not runner.is_alive()


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"loss": -0.1}, "loss"), ({"loss": 1.5}, "loss"), ({"duplicate": math.nan}, "duplicate"),
    ({"reorder": True}, "reorder"), ({"corrupt": "0.1"}, "corrupt"), ({"delay_s": -0.01}, "delay_s"),
    ({"delay_s": math.inf}, "delay_s"), ({"jitter_s": math.nan}, "jitter_s"), ({"seed": 1.5}, "seed"),
    ({"seed": True}, "seed"),
])
def test_config_errors_name_the_key(kwargs, key):
    with pytest.raises(ConfigError) as info:
        ImpairmentConfig(**kwargs)
    assert info.value.key_path == key and "\n" not in str(info.value)


def test_proxy_argument_errors(sink):
    forward = sink.getsockname()
    with pytest.raises(ConfigError, match="max_queue"):
        ImpairmentProxy((HOST, 0), forward, ImpairmentConfig(), max_queue=0)
    with pytest.raises(ConfigError, match="stats_every_s"):
        ImpairmentProxy((HOST, 0), forward, ImpairmentConfig(), stats_every_s=0.0)
    with pytest.raises(ConfigError, match="reverse"):
        ImpairmentProxy((HOST, 0), forward, ImpairmentConfig(), reverse={"loss": 0.1})  # type: ignore[arg-type]
    with pytest.raises(NetemError, match="cannot bind the listen socket"):
        ImpairmentProxy(forward, (HOST, 9), ImpairmentConfig())  # the sink's port is taken
    port = free_udp_port()
    with pytest.raises(NetemError, match="forward to itself"):
        ImpairmentProxy((HOST, port), (HOST, port), ImpairmentConfig())
    with pytest.raises(NetemError, match="cannot resolve"):
        ImpairmentProxy((HOST, 0), ("no-such-host.invalid", 9), ImpairmentConfig())


@pytest.mark.parametrize("text", ["127.0.0.1", ":14540", "host:port", "127.0.0.1:65536", "127.0.0.1:-1"])
def test_parse_address_errors(text):
    with pytest.raises(ConfigError, match="--listen: not an address"):
        parse_address(text, "--listen")


def test_parse_address():
    assert parse_address("localhost:0") == ("localhost", 0)
    assert parse_address("10.0.0.2:14540") == ("10.0.0.2", 14540)


# --------------------------------------------------------------------------------------------------------------------
# The command


def test_netem_command_relays_and_exits_cleanly_on_sigterm(sink, client):
    listen = free_udp_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "flightstack.cli", "netem", "--listen", f"{HOST}:{listen}", "--forward",
         f"{HOST}:{sink.getsockname()[1]}", "--delay", "5", "--jitter", "2", "--seed", "4", "--stats-every", "60"],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        sink.settimeout(0.1)
        deadline = time.monotonic() + 30.0
        while True:  # until the process is up
            assert process.poll() is None and time.monotonic() < deadline, "flightstack netem did not start"
            client.sendto(b"first", (HOST, listen))
            try:
                data, upstream = sink.recvfrom(65535)
                break
            except TimeoutError:
                continue
        assert data == b"first"
        for i in range(5):
            client.sendto(_numbered(i), (HOST, listen))
        numbers = [struct.unpack_from("<I", d)[0] for _, d, _ in _receive(sink, 5)]
        assert numbers == list(range(5))
        sink.sendto(b"reply", upstream)
        assert _receive(client, 1)[0][1] == b"reply"
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            _, stderr = process.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()
            raise
    assert process.returncode == 0, stderr
    assert "final counters: forward in" in stderr and "Traceback" not in stderr
