"""MAVLink 2 signing: :class:`SigningCodec` signs every packet it encodes, :class:`SignatureVerifier` checks the
signature and timestamp of incoming packets, :func:`split_packets` cuts a datagram into packets by their framing.

Frame of a signed MAVLink 2 packet: header (10 bytes, incompat flag 0x01 set) + payload + CRC (2) + signature block
(13) = link id (1) + timestamp (6, little-endian, 10 us units since 2015-01-01 00:00 UTC) + signature (6) = the first
48 bits of sha256(key + every byte of the packet before the signature). Outgoing packets are signed by pymavlink's
own signing support (``MAVLink.signing``) in :class:`SigningCodec`. Incoming packets are verified here, by
:class:`SignatureVerifier`, and not by pymavlink's ``check_signature``: pymavlink 2.4.50 stores a stream's timestamp
before it compares the signature, so one forged packet with a far-future timestamp locks the real sender out.

What pymavlink does with a signed packet when its parser has no key (``signing.secret_key is None``, as in every
:class:`MavlinkCodec`): it skips the 13-byte signature block when it frames and CRC-checks the packet and returns
the message with ``_signed = False``; the signature is not looked at. So a tampered signature decodes just as well,
and every packet must go through :meth:`SignatureVerifier.verify` first and be decoded only if it is accepted.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from collections import OrderedDict
from typing import Any

from flightstack.comms.mavlink import MavlinkCodec, MavlinkError, mav
from flightstack.enums import TextEnum

__all__ = [
    "SIGNATURE_BLOCK_LEN",
    "SIGNING_EPOCH_UNIX_S",
    "SIGNING_KEY_LEN",
    "SIGNING_TICKS_PER_S",
    "SignatureVerifier",
    "SigningCodec",
    "Verdict",
    "packet_signing_time_s",
    "signing_timestamp",
    "split_packets",
]

#: Length of a MAVLink 2 signing key, bytes.
SIGNING_KEY_LEN = 32
#: Signature block of a signed packet: link id (1) + timestamp (6) + signature (6).
SIGNATURE_BLOCK_LEN = mav.MAVLINK_SIGNATURE_BLOCK_LEN
#: The signing timestamp's epoch, 2015-01-01 00:00:00 UTC, in Unix seconds.
SIGNING_EPOCH_UNIX_S = 1420070400
#: Signing timestamp units per second (10 us units).
SIGNING_TICKS_PER_S = 100_000

_HEADER_LEN_V1 = 6
_HEADER_LEN_V2 = 10
_CRC_LEN = 2
_SIGNATURE_LEN = 6
_IFLAG_SIGNED = mav.MAVLINK_IFLAG_SIGNED
_MAGIC_V1 = mav.PROTOCOL_MARKER_V1
_MAGIC_V2 = mav.PROTOCOL_MARKER_V2


def signing_timestamp(unix_s: float) -> int:
    """The MAVLink signing timestamp of a Unix time: 10 us units since 2015-01-01 00:00 UTC (never negative)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S))


def packet_signing_time_s(packet: bytes) -> float:
    """The signing timestamp of one signed MAVLink 2 packet (already verified), as Unix seconds."""
    block = len(packet) - SIGNATURE_BLOCK_LEN
    return int.from_bytes(packet[block + 1:block + 7], "little") / SIGNING_TICKS_PER_S + SIGNING_EPOCH_UNIX_S


def _check_key(key: bytes) -> bytes:
    key = bytes(key)
    if len(key) != SIGNING_KEY_LEN:
        raise MavlinkError(f"a MAVLink signing key has {SIGNING_KEY_LEN} bytes, got {len(key)}")
    if not any(key):
        raise MavlinkError("an all-zero MAVLink signing key means 'signing disabled'; use a random key")
    return key


class SigningCodec(MavlinkCodec):
    """A :class:`MavlinkCodec` whose encoded packets are all signed.

    Parameters
    ----------
    system_id, component_id : int
        Source ids.
    key : bytes
        The 32-byte secret key.
    link_id : int, optional
        The signing link id (0..255); one stream is ``(link_id, system_id, component_id)``.

    Notes
    -----
    Signing is pymavlink's (``MAVLink.signing`` with ``sign_outgoing``); the codec only keeps the timestamp right:
    before each packet it is raised to the wall clock, ``max(now, last + 1)``, so it follows the clock, increases
    strictly even when packets are sent within one 10 us tick, and a restarted process starts above every
    timestamp it sent before (unless the wall clock stepped backwards meanwhile: receivers then drop its packets
    as replays until the clock has caught up). :meth:`decode` is the plain, unverifying decoder (see
    :class:`SignatureVerifier`).
    """

    def __init__(self, system_id: int, component_id: int, key: bytes, link_id: int = 0) -> None:
        super().__init__(system_id, component_id)
        if not 0 <= link_id < 256:
            raise MavlinkError(f"invalid MAVLink signing link id {link_id} (0..255)")
        signing = self.mav.signing
        signing.secret_key = _check_key(key)
        signing.link_id = int(link_id)
        signing.sign_outgoing = True
        signing.timestamp = 0

    @property
    def timestamp(self) -> int:
        """The signing timestamp the next packet gets at the latest (10 us units since 2015)."""
        return int(self.mav.signing.timestamp)

    def encode(self, msg: Any, now_s: float | None = None) -> bytes:
        """Pack and sign ``msg``.

        Parameters
        ----------
        msg : MAVLink message
            From ``codec.mav.<name>_encode(...)``.
        now_s : float, optional
            Wall-clock Unix time for the signing timestamp; default now.

        Returns
        -------
        bytes
            The signed packet.
        """
        signing = self.mav.signing
        signing.timestamp = max(signing.timestamp, signing_timestamp(time.time() if now_s is None else now_s))
        return super().encode(msg)


def split_packets(datagram: bytes) -> tuple[list[bytes], bool]:
    """Cut a datagram into MAVLink packets by their framing (no CRC or signature check).

    Parameters
    ----------
    datagram : bytes
        One UDP datagram.

    Returns
    -------
    packets : list of bytes
        The complete MAVLink 1 and 2 frames found from the start, in order.
    malformed : bool
        Whether bytes were left that are not a complete frame (garbage or a truncated packet); framing stops there.
    """
    packets: list[bytes] = []
    i, n = 0, len(datagram)
    while i < n:
        magic = datagram[i]
        if magic == _MAGIC_V2 and i + 3 <= n:
            length = _HEADER_LEN_V2 + datagram[i + 1] + _CRC_LEN
            if datagram[i + 2] & _IFLAG_SIGNED:
                length += SIGNATURE_BLOCK_LEN
        elif magic == _MAGIC_V1 and i + 2 <= n:
            length = _HEADER_LEN_V1 + datagram[i + 1] + _CRC_LEN
        else:
            return packets, True
        if i + length > n:
            return packets, True
        packets.append(bytes(datagram[i:i + length]))
        i += length
    return packets, False


class Verdict(TextEnum):
    """What :meth:`SignatureVerifier.verify` decided about a packet (the values double as counter names)."""

    ACCEPTED = "accepted"
    #: A MAVLink 1 packet or a MAVLink 2 packet without the signed flag.
    UNSIGNED = "unsigned"
    #: Signed, but not with our key (or altered).
    BAD_SIGNATURE = "bad_signature"
    #: Correctly signed, but not newer than the last accepted packet of its stream (replay or reordering).
    REPLAYED = "replayed"
    #: Correctly signed, first packet of a stream, more than ``max_behind_s`` behind the local clock.
    TOO_OLD = "too_old"
    #: Correctly signed, more than ``max_ahead_s`` ahead of the local clock.
    FUTURE = "future"
    #: Not one well-framed MAVLink 2 packet.
    MALFORMED = "malformed"


class SignatureVerifier:
    """Checks the signature and timestamp of incoming signed MAVLink 2 packets, one stream table per link.

    Parameters
    ----------
    key : bytes
        The shared 32-byte secret key.
    max_streams : int, optional
        Size of the stream table (least recently accepted streams are forgotten first).
    max_behind_s : float, optional
        How far behind the local clock the first packet of a stream may be (MAVLink: one minute).
    max_ahead_s : float, optional
        How far ahead of the local clock any packet may be.

    Notes
    -----
    Rules, in order, for each packet (:meth:`verify`); nothing is changed before the signature has been checked:

    1. A MAVLink 2 frame whose length matches its header, else ``MALFORMED``; the signed flag must be set, else
       ``UNSIGNED`` (MAVLink 1 packets cannot be signed).
    2. ``sha256(key + packet[:-6])[:6] == packet[-6:]``, compared in constant time (``hmac.compare_digest``),
       else ``BAD_SIGNATURE``.
    3. Timestamp at most ``max_ahead_s`` ahead of the local clock, else ``FUTURE``. Without this bound a stolen key
       is not needed for harm, but a key holder with a wrong clock would lock its own stream for the future.
    4. Stream ``(link_id, system_id, component_id)`` known: timestamp strictly greater than its last one, else
       ``REPLAYED``. New stream: timestamp at most ``max_behind_s`` behind the local clock, else ``TOO_OLD``, and
       greater than every timestamp of a stream forgotten by the bounded table, else ``REPLAYED`` (so evicting a
       stream does not reopen it to replays of its old packets).
    5. Accepted: the stream's timestamp is stored and the stream becomes the most recently used, unless the
       caller asks to commit it later (:meth:`commit`, once it has checked more than the signature).

    Only correctly signed packets can create streams, so without the key a flood cannot fill or churn the table;
    with the key, the table stays at ``max_streams`` entries.
    """

    def __init__(self, key: bytes, *, max_streams: int = 256, max_behind_s: float = 60.0,
                 max_ahead_s: float = 5.0) -> None:
        if max_streams < 1:
            raise MavlinkError(f"the stream table needs at least one entry, got max_streams={max_streams}")
        if not (max_behind_s >= 0.0 and max_ahead_s >= 0.0):
            raise MavlinkError(f"signing time tolerances must be >= 0 s, got {max_behind_s}, {max_ahead_s}")
        self._key = _check_key(key)
        self.max_streams = int(max_streams)
        self._max_behind = int(max_behind_s * SIGNING_TICKS_PER_S)
        self._max_ahead = int(max_ahead_s * SIGNING_TICKS_PER_S)
        self._streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self._evicted_max = -1
        #: Streams forgotten because the table was full.
        self.evicted = 0

    @property
    def stream_count(self) -> int:
        """Number of streams in the table (at most ``max_streams``)."""
        return len(self._streams)

    def stream_timestamp(self, link_id: int, system_id: int, component_id: int) -> int | None:
        """Last accepted timestamp of a stream, or ``None`` if it is not in the table."""
        return self._streams.get((link_id, system_id, component_id))

    def verify(self, packet: bytes, now_s: float, *, commit: bool = True) -> Verdict:
        """Check one packet (see the class notes for the rules).

        Parameters
        ----------
        packet : bytes
            Exactly one MAVLink frame (see :func:`split_packets`).
        now_s : float
            The local wall clock, Unix seconds.
        commit : bool, optional
            Store an accepted packet's timestamp now; if false, the stream table is left as it is until
            :meth:`commit` is called with the packet.

        Returns
        -------
        Verdict
        """
        n = len(packet)
        if n < 1 or packet[0] not in (_MAGIC_V1, _MAGIC_V2):
            return Verdict.MALFORMED
        if packet[0] == _MAGIC_V1:
            return Verdict.UNSIGNED
        if n < _HEADER_LEN_V2:
            return Verdict.MALFORMED
        if not packet[2] & _IFLAG_SIGNED:
            return Verdict.UNSIGNED
        if n != _HEADER_LEN_V2 + packet[1] + _CRC_LEN + SIGNATURE_BLOCK_LEN:
            return Verdict.MALFORMED
        digest = hashlib.sha256(self._key + packet[:-_SIGNATURE_LEN]).digest()[:_SIGNATURE_LEN]
        if not hmac.compare_digest(digest, packet[-_SIGNATURE_LEN:]):
            return Verdict.BAD_SIGNATURE
        block = n - SIGNATURE_BLOCK_LEN
        timestamp = int.from_bytes(packet[block + 1:block + 7], "little")
        now = signing_timestamp(now_s)
        if timestamp > now + self._max_ahead:
            return Verdict.FUTURE
        stream = (packet[block], packet[5], packet[6])
        last = self._streams.get(stream)
        if last is not None:
            if timestamp <= last:
                return Verdict.REPLAYED
        elif timestamp + self._max_behind < now:
            return Verdict.TOO_OLD
        elif timestamp <= self._evicted_max:
            return Verdict.REPLAYED
        if commit:
            self._store(stream, timestamp)
        return Verdict.ACCEPTED

    def commit(self, packet: bytes) -> None:
        """Store the timestamp of a packet that :meth:`verify` accepted with ``commit=False`` (a stream keeps the
        newest of its committed timestamps)."""
        block = len(packet) - SIGNATURE_BLOCK_LEN
        stream = (packet[block], packet[5], packet[6])
        timestamp = int.from_bytes(packet[block + 1:block + 7], "little")
        self._store(stream, max(timestamp, self._streams.get(stream, -1)))

    def _store(self, stream: tuple[int, int, int], timestamp: int) -> None:
        self._streams[stream] = timestamp
        self._streams.move_to_end(stream)
        while len(self._streams) > self.max_streams:
            _, forgotten = self._streams.popitem(last=False)
            self._evicted_max = max(self._evicted_max, forgotten)
            self.evicted += 1
