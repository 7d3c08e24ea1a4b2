"""What a fuzz example is made of: hostile MAVLink messages with every field drawn freely (:func:`message`,
:func:`build_message`), mutated or random datagrams (:func:`garbage_datagrams`), and whole examples
(:func:`example_lists`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from hypothesis import strategies as st
from hypothesis.strategies import SearchStrategy

from flightstack.comms.mavlink import (
    mav,
)

__all__ = ["Input", "build_message", "example_lists", "garbage_datagrams", "message"]


_EXAMPLE_SIZE = 12
Input = tuple[Any, ...]


_INTEGER_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
                   "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
                   "int64_t": (-2**63, 2**63 - 1)}
# Floats over their whole range, and the values that mean something: small integers (modes, flags), PX4's
# force-disarm magic number, the extremes.
_FLOAT32 = st.one_of(st.floats(width=32), st.sampled_from([0.0, -0.0, 1.0, -1.0, 2.0, 3.0, 4.0, 6.0, 21196.0,
                                                           1e30, math.nan, math.inf, -math.inf]))
_FLOAT64 = st.one_of(st.floats(), st.sampled_from([0.0, 1e300, math.nan, math.inf, -math.inf]))


def _field(kind: str, length: int) -> SearchStrategy[Any]:
    if kind == "char":
        return st.binary(max_size=max(length, 1))
    if kind == "float":
        element: SearchStrategy[Any] = _FLOAT32
    elif kind == "double":
        element = _FLOAT64
    else:
        low, high = _INTEGER_RANGES[kind]
        element = st.one_of(st.integers(low, high), st.sampled_from([low, high, 0, 1]))
    return st.lists(element, min_size=length, max_size=length) if length else element


def message(name: str, overrides: Mapping[str, SearchStrategy[Any]] | None = None
            ) -> SearchStrategy[tuple[str, tuple[Any, ...]]]:
    """``(name, field values)`` of a MAVLink message of the common dialect, every field drawn over its whole type.

    Parameters
    ----------
    name : str
        Lower-case message name, e.g. ``"odometry"``.
    overrides : mapping, optional
        Strategies for some fields by name (e.g. ``target_system`` biased to the target's id).

    Returns
    -------
    SearchStrategy
        Values in the message's ``fieldnames`` order (see :func:`build_message`).
    """
    cls = getattr(mav, f"MAVLink_{name}_message")
    overrides = overrides or {}
    parts = [overrides[f] if f in overrides else _field(kind, cls.array_lengths[cls.ordered_fieldnames.index(f)])
             for f, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
    return st.tuples(*parts).map(lambda values: (name, values))


def build_message(spec: tuple[str, tuple[Any, ...]], *, time_usec: int = 0) -> Any:
    """The pymavlink message of a :func:`message` draw; a ``time_usec`` drawn as -1 becomes ``time_usec``."""
    name, values = spec
    cls = getattr(mav, f"MAVLink_{name}_message")
    if "time_usec" in cls.fieldnames:
        i = cls.fieldnames.index("time_usec")
        if values[i] == -1:
            values = (*values[:i], time_usec, *values[i + 1:])
    return cls(*values)


@st.composite
def _mutation(draw: Callable[[SearchStrategy[Any]], Any], valid: Sequence[bytes]) -> bytes:
    packet = bytearray(draw(st.sampled_from(valid)))
    how = draw(st.sampled_from(("flip", "cut", "extend", "length", "msgid", "crc", "glue", "magic", "replay")))
    if how == "flip":
        for _ in range(draw(st.integers(1, 4))):
            packet[draw(st.integers(0, len(packet) - 1))] ^= draw(st.integers(1, 255))
    elif how == "cut":
        packet = packet[:draw(st.integers(0, len(packet) - 1))]
    elif how == "extend":
        packet += draw(st.binary(min_size=1, max_size=64))
    elif how == "length":
        packet[1] = draw(st.integers(0, 255))
    elif how == "msgid" and packet[0] == 0xFD:
        packet[7:10] = draw(st.binary(min_size=3, max_size=3))
    elif how == "crc":
        packet[-1] ^= 0xFF
    elif how == "glue":
        other = draw(st.sampled_from(valid))
        packet = packet + bytearray(other[:draw(st.integers(1, len(other)))]) + packet
    elif how == "magic":
        packet[0] = draw(st.sampled_from([0xFD, 0xFE, 0x00, 0x55]))
    return bytes(packet)  # "replay": the valid packet as it was


def garbage_datagrams(valid: Sequence[bytes]) -> SearchStrategy[bytes]:
    """Datagrams that must be dropped and counted: random bytes, and ``valid`` MAVLink packets mutated (bits flipped,
    cut, extended, a wrong length, message id, CRC or magic, glued to parts of others) or replayed, alone or several
    in one datagram.

    Parameters
    ----------
    valid : sequence of bytes
        Well-formed packets to start from.

    Returns
    -------
    hypothesis SearchStrategy of bytes
    """
    return st.one_of(st.binary(max_size=300), _mutation(valid),
                     st.lists(_mutation(valid), min_size=2, max_size=4).map(b"".join))


_TAIL = st.one_of(st.just(b""), st.binary(min_size=1, max_size=40))


def example_lists(garbage: SearchStrategy[bytes], hostile: SearchStrategy[Input]) -> SearchStrategy[list[Input]]:
    """Examples of up to ``_EXAMPLE_SIZE`` inputs: garbage datagrams, hostile messages and markers (a valid
    message, alone or followed by a few garbage bytes)."""
    item = st.one_of(garbage.map(lambda data: ("garbage", data)), hostile,
                     _TAIL.map(lambda tail: ("marker", tail)))
    return st.lists(item, max_size=_EXAMPLE_SIZE)
