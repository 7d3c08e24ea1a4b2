"""Fuzzing every parser that takes bytes from the network, driven by hypothesis (``flightstack fuzz``).

This package sits at the top of the package, like :mod:`flightstack.onboard`, because its targets wire the emulator,
the PX4 bridge, the neighbour channel and the mocap source together; in :mod:`flightstack.comms` it would import
upwards. It needs ``hypothesis`` (the ``test`` extra).

Targets (:data:`TARGETS`)
-------------------------
``emulator``
    :meth:`EmulatedVehicle.handle_datagram`: the emulated PX4's MAVLink input (API link), called in process, then
    its telemetry (``tick``) and one step of its flight logic.
``px4``
    The onboard process's PX4 link: ``MavlinkLink('udpin:...')`` and :meth:`Px4Link.poll`, datagrams sent over
    real loopback UDP by a fake autopilot.
``neighbours``
    :meth:`NeighbourChannel.poll` (framing, signature and timestamp checks, decoding) and
    :meth:`NeighbourTable.update`, over real loopback UDP.
``mocap``
    :meth:`UdpMocapSource.poll` (``ATT_POS_MOCAP``), over real loopback UDP.

Examples and checks
-------------------
An example is a list of up to 12 inputs, each one of

* *garbage*: random bytes, or valid packets mutated (bytes flipped, cut, extended, the length or message id
  rewritten, the CRC broken, packets glued together, replayed);
* *hostile*: a well-formed packet (correct CRC; signed with the team key, or forged with another key and a
  timestamp up to ~12 days ahead, for the neighbour channel) whose every field is drawn freely: NaN, inf, extreme
  integers, odd names, random target ids; for the emulator also a hostile setpoint followed by a proper request
  for OFFBOARD mode and arming, so that its flight logic flies hostile setpoints;
* *marker*: a valid message the target must deliver, alone in its datagram or followed by garbage.

After every example (a failed check is a *finding*):

* the entry point raised nothing (each documents that it never raises) and counted no handler error;
* every marker was delivered: an IMU sample, a neighbour state (exactly one per marker: replays and forgeries
  add none), a mocap pose, a heartbeat;
* what the target hands on is sane: finite motor commands, finite neighbours for the controller, unit mocap
  quaternions, IMU times not after their arrival;
* its state stays bounded (peers, stream and neighbour tables, parameters, counters). One harness lives for the
  whole run, so growth over many examples shows.

The targets' own logging is muted during a run (their warnings about hostile input would flood the console).
"""

from flightstack.fuzz.harnesses import TARGETS
from flightstack.fuzz.inputs import garbage_datagrams
from flightstack.fuzz.runner import FuzzReport, format_reports, run_target

__all__ = ["TARGETS", "FuzzReport", "format_reports", "garbage_datagrams", "run_target"]
