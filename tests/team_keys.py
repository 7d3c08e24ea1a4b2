"""One team's keyrings for the tests (vehicles 0..39 and the console), and datagrams its members would send."""

from flightstack.comms.keys import make_team
from flightstack.comms.neighbour_wire import NeighbourState, encode_state, seal
from flightstack.comms.signing import SigningCodec

#: Keyrings by system id: vehicles 0..39 (system ids 1..40) and the console (250).
TEAM = make_team(range(40))
#: The team's MAVLink signing key.
KEY = TEAM[1].link_key
#: The console's system id.
CONSOLE = TEAM[1].console_system_id


def ring(vehicle_id: int):
    """The keyring of a vehicle of :data:`TEAM`."""
    return TEAM[vehicle_id + 1]


def sealed(codec: SigningCodec, state: NeighbourState, now_s: float | None = None) -> bytes:
    """The datagram the team member of ``codec``'s system id sends for ``state``: the state's packets signed by
    ``codec`` and tagged with that member's keyring."""
    return seal(codec, TEAM[codec.system_id], encode_state(codec, state, now_s), now_s)
