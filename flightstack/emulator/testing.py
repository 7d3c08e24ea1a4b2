"""Helpers for tests that talk to a running emulator over real loopback sockets.

:func:`running_emulator` starts an :class:`~flightstack.emulator.emulator.Emulator` in a background thread on free
UDP ports (so tests can run side by side) and stops it afterwards; the returned :class:`EmulatorHandle` says where
a client must listen.
"""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from flightstack.config import MissionConfig
from flightstack.emulator.config import EmulatorConfig
from flightstack.emulator.emulator import Emulator

HOST = "127.0.0.1"


def free_udp_port(host: str = HOST) -> int:
    """A UDP port that is free now on ``host``."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


@dataclass
class EmulatorHandle:
    """A running emulator and the ports its first vehicle talks to.

    Attributes
    ----------
    emulator : Emulator
    api_port : int
        Vehicle 0's API link sends here (vehicle ``k``: ``api_port + k``); a client listens (``udpin``) on it.
    gcs_port : int
        The ground-station links send here.
    mocap_port : int
        Vehicle 0's mocap frames go here (0: no mocap).
    summary : dict
        Filled with the emulator's summary when it has stopped.
    """

    emulator: Emulator
    api_port: int
    gcs_port: int
    mocap_port: int
    summary: dict[str, Any] | None = None

    @property
    def vehicle_address(self) -> tuple[str, int]:
        """Vehicle 0's API link socket (where it receives)."""
        return self.emulator.vehicles[0].links[0].endpoint.address


@contextmanager
def running_emulator(mission: MissionConfig, run_dir: str | Path, config: EmulatorConfig | None = None,
                     *, mocap: bool = False) -> Iterator[EmulatorHandle]:
    """Run an emulator in a background thread on free ports for the duration of a ``with`` block.

    Parameters
    ----------
    mission : MissionConfig
    run_dir : str or Path
        Its run folder.
    config : EmulatorConfig, optional
        Other settings; the ports are replaced by free ones (consecutive vehicles get consecutive API ports, so use
        one vehicle unless the ports after ``api_port`` are known to be free).
    mocap : bool
        Also stream mocap frames (to a free port).

    Yields
    ------
    EmulatorHandle
    """
    api, gcs = free_udp_port(), free_udp_port()
    mocap_port = free_udp_port() if mocap else 0
    cfg = replace(config or EmulatorConfig(), host=HOST, api_remote_base_port=api, gcs_remote_port=gcs,
                  api_local_base_port=0, gcs_local_base_port=0, mocap_base_port=mocap_port)
    emulator = Emulator(mission, cfg, run_dir=run_dir)
    handle = EmulatorHandle(emulator, api, gcs, mocap_port)
    emulator.start()
    try:
        yield handle
    finally:
        handle.summary = emulator.stop()
