"""Who may speak as whom on the neighbour channel: one keyring per vehicle and one for the ground console.

MAVLink signing (:mod:`flightstack.comms.signing`) uses one key for the whole team, so it says "a team member sent
this", never which one. Every member therefore also holds a **pair key** with each other member, known to those two
only, and every datagram it sends carries one short tag per receiver (:func:`pair_tag`), computed with the pair
key shared with that receiver. A receiver checks the tag made for it with the key it shares with the claimed
sender (the packets' system id): a member that holds its own keys only cannot produce a tag that another member
takes as a third one's. Tags cost a few microseconds per packet (an HMAC-SHA256 of about 300 bytes), against
100-200 us for an Ed25519 verification, which at 9 neighbours and 100 Hz would take 10-20 % of a core.

Keyring files (:func:`write_keyring`, :func:`load_keyring`), one per member, JSON, mode 0600::

    {"format": "flightstack-keyring/1", "system_id": 1, "console_system_id": 250,
     "link_key": "<64 hex digits>", "pair_keys": {"2": "<64 hex digits>", "250": "<64 hex digits>"}}

``system_id`` is the member's MAVLink system id (vehicle id + 1; the console's ``console_system_id``),
``link_key`` the team's MAVLink signing key, ``pair_keys`` the key shared with each other member by its system id.
:func:`make_team` draws a team's keyrings from the operating system's random source (``flightstack keys make``);
whoever runs it holds every key, the console afterwards only its own keyring.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from flightstack.comms.signing import SIGNING_KEY_LEN
from flightstack.config import ConfigError

__all__ = [
    "CONSOLE_KEYRING",
    "DEFAULT_CONSOLE_SYSTEM_ID",
    "KEYRING_FORMAT",
    "TAG_LEN",
    "Keyring",
    "key_fingerprint",
    "keyring_file",
    "load_keyring",
    "make_team",
    "pair_tag",
    "write_keyring",
    "write_team",
]

log = logging.getLogger(__name__)

#: Value of a keyring file's ``format`` key.
KEYRING_FORMAT = "flightstack-keyring/1"
#: Length of one pair tag, bytes (64 bits: a forger's chance per packet is 2**-64).
TAG_LEN = 8
#: The ground console's MAVLink system id unless a team is made with another.
DEFAULT_CONSOLE_SYSTEM_ID = 250
#: File name of the console's keyring in a key folder.
CONSOLE_KEYRING = "console.keys"


def pair_tag(pair_key: bytes, sender_system_id: int, receiver_system_id: int, data: bytes) -> bytes:
    """The tag that ``sender`` attaches to ``data`` for ``receiver``.

    Parameters
    ----------
    pair_key : bytes
        The 32-byte key the two share.
    sender_system_id, receiver_system_id : int
        MAVLink system ids, 1..255 (the direction is part of the tag).
    data : bytes
        The packets tagged.

    Returns
    -------
    bytes
        ``TAG_LEN`` bytes: the first of HMAC-SHA256(pair_key, sender id, receiver id, data).
    """
    return hmac.digest(pair_key, bytes((sender_system_id, receiver_system_id)) + data, "sha256")[:TAG_LEN]


def key_fingerprint(key: bytes) -> str:
    """A short public name of a key (the first 8 hex digits of its SHA-256): shows which key, never the key."""
    return hashlib.sha256(key).hexdigest()[:8]


def _check_system_id(value: object, key_path: str) -> int:
    if not (isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= 255):
        raise ConfigError("not a MAVLink system id", key_path=key_path, value=value, allowed="an integer 1..255")
    return value


def _check_key(value: object, key_path: str) -> bytes:
    if not (isinstance(value, bytes) and len(value) == SIGNING_KEY_LEN and any(value)):
        raise ConfigError("not a key", key_path=key_path, allowed=f"{SIGNING_KEY_LEN} random bytes")
    return value


@dataclass(frozen=True)
class Keyring:
    """One team member's keys.

    Attributes
    ----------
    system_id : int
        The member's MAVLink system id (a vehicle's id + 1, or ``console_system_id``).
    console_system_id : int
        The team's ground console: the only member whose commands (the team start) a vehicle takes.
    link_key : bytes
        The team's 32-byte MAVLink signing key.
    pair_keys : Mapping[int, bytes]
        The 32-byte key shared with each other member, by system id.

    Raises
    ------
    ConfigError
        On an invalid id or key, or a pair key with itself.
    """

    system_id: int
    console_system_id: int
    link_key: bytes
    pair_keys: Mapping[int, bytes]

    def __post_init__(self) -> None:
        _check_system_id(self.system_id, "system_id")
        _check_system_id(self.console_system_id, "console_system_id")
        _check_key(self.link_key, "link_key")
        pairs = {_check_system_id(peer, "pair_keys"): _check_key(key, f"pair_keys.{peer}")
                 for peer, key in dict(self.pair_keys).items()}
        if self.system_id in pairs:
            raise ConfigError("a member has no pair key with itself", key_path=f"pair_keys.{self.system_id}")
        object.__setattr__(self, "pair_keys", MappingProxyType(dict(sorted(pairs.items()))))

    @property
    def peers(self) -> tuple[int, ...]:
        """The other members' system ids, ascending."""
        return tuple(self.pair_keys)

    def tags(self, data: bytes) -> list[tuple[int, bytes]]:
        """One ``(receiver system id, tag)`` per other member for ``data`` sent by this one."""
        return [(peer, pair_tag(key, self.system_id, peer, data)) for peer, key in self.pair_keys.items()]

    def check(self, sender_system_id: int, data: bytes, tag: bytes) -> bool:
        """Whether ``tag`` is the one ``sender`` makes for this member over ``data`` (constant-time compare);
        false for a sender with no pair key."""
        key = self.pair_keys.get(sender_system_id)
        return key is not None and hmac.compare_digest(pair_tag(key, sender_system_id, self.system_id, data), tag)


def make_team(vehicle_ids: Iterable[int], console_system_id: int = DEFAULT_CONSOLE_SYSTEM_ID) -> dict[int, Keyring]:
    """Fresh keyrings for a team: the vehicles and the console, one new key per pair and one link key.

    Parameters
    ----------
    vehicle_ids : iterable of int
        Mission vehicle ids (system ids are id + 1).
    console_system_id : int, optional
        The console's system id; not a vehicle's.

    Returns
    -------
    dict of int to Keyring
        By system id: every vehicle's and the console's.

    Raises
    ------
    ConfigError
        On repeated ids, an id out of range or the console's id taken by a vehicle.
    """
    members = [int(vid) + 1 for vid in vehicle_ids]
    for sid in members:
        _check_system_id(sid, "vehicle_ids")
    if len(set(members)) != len(members) or console_system_id in members:
        raise ConfigError("team members need distinct system ids", key_path="vehicle_ids",
                          value=sorted([*members, console_system_id]))
    members.append(_check_system_id(console_system_id, "console_system_id"))
    link_key = secrets.token_bytes(SIGNING_KEY_LEN)
    pair = {frozenset((a, b)): secrets.token_bytes(SIGNING_KEY_LEN) for a in members for b in members if a < b}
    return {sid: Keyring(sid, console_system_id, link_key,
                         {peer: pair[frozenset((sid, peer))] for peer in members if peer != sid})
            for sid in members}


def keyring_file(key_dir: Path, vehicle_id: int | None) -> Path:
    """Where a key folder keeps a vehicle's keyring (``v<id>.keys``), or the console's (``vehicle_id=None``)."""
    return Path(key_dir) / (CONSOLE_KEYRING if vehicle_id is None else f"v{int(vehicle_id)}.keys")


def write_keyring(path: Path, keyring: Keyring) -> None:
    """Write ``keyring`` to ``path`` (created with mode 0600, replaced if it exists)."""
    text = json.dumps({
        "format": KEYRING_FORMAT, "system_id": keyring.system_id, "console_system_id": keyring.console_system_id,
        "link_key": keyring.link_key.hex(), "pair_keys": {str(p): k.hex() for p, k in keyring.pair_keys.items()},
    }, indent=1)
    path = Path(path)
    if path.exists():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as stream:
        stream.write(text + "\n")


def write_team(key_dir: Path, team: Mapping[int, Keyring]) -> list[Path]:
    """Write every keyring of ``team`` (:func:`make_team`) into ``key_dir`` under its :func:`keyring_file` name.

    Returns
    -------
    list of Path
        The files written, in the order of ``team``.
    """
    paths = []
    for keyring in team.values():
        vehicle_id = None if keyring.system_id == keyring.console_system_id else keyring.system_id - 1
        paths.append(keyring_file(key_dir, vehicle_id))
        write_keyring(paths[-1], keyring)
    return paths


def _hex_key(value: object, key_path: str, path: Path) -> bytes:
    try:
        key = bytes.fromhex(value) if isinstance(value, str) else None
    except ValueError:
        key = None
    if key is None or len(key) != SIGNING_KEY_LEN:
        raise ConfigError("not a key", file=path, key_path=key_path, allowed=f"{2 * SIGNING_KEY_LEN} hex digits")
    return key


def load_keyring(path: str | os.PathLike[str]) -> Keyring:
    """Read one member's keyring (see the module notes for the format).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Keyring

    Raises
    ------
    ConfigError
        If the file cannot be read or is not a keyring; the message names the file and the key.

    Notes
    -----
    A keyring that other users can read is accepted with a warning.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        mode = path.stat().st_mode
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read the keyring: {getattr(exc, 'strerror', None) or exc}", file=path) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        data = None
    if not isinstance(data, dict) or data.get("format") != KEYRING_FORMAT:
        raise ConfigError("not a flightstack keyring", file=path,
                          allowed=f"a file of `flightstack keys make` (format {KEYRING_FORMAT})")
    unknown = set(data) - {"format", "system_id", "console_system_id", "link_key", "pair_keys"}
    if unknown:
        raise ConfigError("unknown key", file=path, key_path=sorted(unknown)[0])
    pairs = data.get("pair_keys")
    if not isinstance(pairs, dict) or not all(isinstance(p, str) and p.isdigit() for p in pairs):
        raise ConfigError("not a table of pair keys by system id", file=path, key_path="pair_keys")
    try:
        keyring = Keyring(data.get("system_id"), data.get("console_system_id"),  # type: ignore[arg-type]
                          _hex_key(data.get("link_key"), "link_key", path),
                          {int(p): _hex_key(k, f"pair_keys.{p}", path) for p, k in pairs.items()})
    except ConfigError as exc:
        raise exc._in_file(path) from None
    if mode & 0o077:
        log.warning("keyring %s can be read by other users (mode %03o); chmod 600 it", path, mode & 0o777)
    return keyring
