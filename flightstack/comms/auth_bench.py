"""``flightstack bench auth``: what authenticating the neighbour channel costs, beside Ed25519 signatures.

For a team of ``neighbours + 1`` vehicles and the console, every member broadcasting at ``rate_hz``, one member
signs and tags one datagram per period and checks ``neighbours`` datagrams. Timed on this machine, median of
``datagrams`` distinct datagrams each:

``send``
    The signing of the state's two packets (a :class:`~flightstack.comms.signing.SigningCodec` encode less a plain
    one) and :func:`~flightstack.comms.neighbour_wire.seal`: one pair tag per other member, their ``TUNNEL``
    packets encoded and signed.
``receive``
    :meth:`~flightstack.comms.signing.SignatureVerifier.verify` of every packet, the ``TUNNEL``'s decoding, the
    tag's lookup and check (:meth:`~flightstack.comms.keys.Keyring.check`) and the stream times' commit: what
    :class:`~flightstack.comms.neighbours.NeighbourChannel` does for a datagram before it decodes the state.

The baseline, one Ed25519 signature per datagram (``cryptography``, when installed: ``pip install
flightstack[bench]``), is timed in the same run over the same bytes: one signing per broadcast, one verification
per datagram received. The share of a core is ``rate_hz * (send + neighbours * receive)``.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from flightstack.comms.keys import make_team
from flightstack.comms.mavlink import MavlinkCodec
from flightstack.comms.neighbour_wire import COMPONENT_ID, NeighbourState, encode_state, is_tag_packet, seal, tag_for
from flightstack.comms.signing import SignatureVerifier, SigningCodec, split_packets

__all__ = ["bench_auth", "format_auth_report"]


def _median_us(samples_ns: list[int]) -> float:
    return statistics.median(samples_ns) / 1e3


def _timed(work: Callable[[int], Any], count: int) -> list[int]:
    samples = []
    for i in range(count):
        start = time.perf_counter_ns()
        work(i)
        samples.append(time.perf_counter_ns() - start)
    return samples


def _ed25519(payloads: list[bytes]) -> dict[str, float] | None:
    try:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    except ImportError:
        return None
    private = Ed25519PrivateKey.generate()
    public = private.public_key()
    signatures = [private.sign(p) for p in payloads]
    sign = _timed(lambda i: private.sign(payloads[i]), len(payloads))
    verify = _timed(lambda i: public.verify(signatures[i], payloads[i]), len(payloads))
    return {"send_us": _median_us(sign), "receive_us": _median_us(verify)}


def bench_auth(neighbours: int = 9, rate_hz: float = 100.0, datagrams: int = 2000) -> dict[str, Any]:
    """Time the neighbour channel's authentication (see the module notes).

    Parameters
    ----------
    neighbours : int
        Other vehicles each member hears (the team is ``neighbours + 1`` vehicles and the console).
    rate_hz : float
        Broadcast rate of every member, Hz.
    datagrams : int
        Distinct datagrams timed per figure.

    Returns
    -------
    dict
        ``{"neighbours", "rate_hz", "datagram_bytes", "tags_per_datagram", "pair_tags": {"send_us", "receive_us",
        "core_share"}, "ed25519": {...} or None}``; times are medians in microseconds.
    """
    team = make_team(range(neighbours + 1))
    sender, receiver = team[2], team[1]  # vehicle 1 sends, vehicle 0 receives
    codec = SigningCodec(sender.system_id, COMPONENT_ID, sender.link_key)
    plain = MavlinkCodec(sender.system_id, COMPONENT_ID)
    t0 = time.time()
    states = [NeighbourState(sender.system_id - 1, t0 + 0.01 * i, np.array([1.0, 2.0, 1.5]), np.zeros(3), 0.2)
              for i in range(datagrams)]
    bodies = [encode_state(codec, s, s.t_s) for s in states]
    sealed = [seal(codec, sender, body, s.t_s) for body, s in zip(bodies, states, strict=True)]
    messages = codec.decode(bodies[0]).messages

    def sign_state(i: int) -> None:  # the two state packets signed, less the same two unsigned
        for msg in messages:
            codec.encode(msg, t0 + 0.01 * i)

    def pack_state(i: int) -> None:
        for msg in messages:
            plain.encode(msg)

    def tag(i: int) -> None:
        seal(codec, sender, bodies[i], states[i].t_s)

    verifier = SignatureVerifier(receiver.link_key, max_behind_s=1e9, max_ahead_s=1e9)
    split = [split_packets(d)[0] for d in sealed]

    def check(i: int) -> None:
        packets = split[i]
        for packet in packets:
            verifier.verify(packet, t0, commit=False)
        covered = next(k for k, p in enumerate(packets) if is_tag_packet(p))
        found = tag_for(codec.decode(packets[covered]).messages, receiver.system_id)
        assert found is not None and receiver.check(sender.system_id, b"".join(packets[:covered]), found)
        for packet in packets:
            verifier.commit(packet)

    signing_us = max(0.0, _median_us(_timed(sign_state, datagrams)) - _median_us(_timed(pack_state, datagrams)))
    send_us = signing_us + _median_us(_timed(tag, datagrams))
    receive_us = _median_us(_timed(check, datagrams))
    ed = _ed25519(bodies)
    if ed is not None:
        ed["send_us"] += signing_us  # the link's signing stays
        ed["core_share"] = rate_hz * (ed["send_us"] + neighbours * ed["receive_us"]) * 1e-6
    return {"neighbours": neighbours, "rate_hz": rate_hz, "datagram_bytes": len(sealed[0]),
            "tags_per_datagram": len(sender.peers),
            "pair_tags": {"send_us": send_us, "receive_us": receive_us,
                          "core_share": rate_hz * (send_us + neighbours * receive_us) * 1e-6},
            "ed25519": ed}


def format_auth_report(report: dict[str, Any]) -> str:
    """The report of :func:`bench_auth` as a few lines of text."""
    lines = [f"neighbour-channel authentication: {report['neighbours']} neighbours at {report['rate_hz']:g} Hz "
             f"({report['tags_per_datagram']} pair tags per datagram, {report['datagram_bytes']} bytes)",
             f"{'scheme':<28} {'send us':>9} {'receive us':>11} {'share of a core':>16}"]
    rows = [("pair tags (flightstack)", report["pair_tags"]), ("Ed25519 (cryptography)", report["ed25519"])]
    for name, figures in rows:
        if figures is None:
            lines.append(f"{name:<28} not installed (pip install 'flightstack[bench]')")
        else:
            lines.append(f"{name:<28} {figures['send_us']:9.1f} {figures['receive_us']:11.1f} "
                         f"{figures['core_share']:16.4f}")
    return "\n".join(lines)
