"""The one base of every error flightstack raises on purpose.

Each module raises its own subclass (:class:`flightstack.config.ConfigError`, ``EmulatorError``, ``MavlinkError``,
...), so a caller can catch one kind; ``flightstack.cli.main`` catches :class:`FlightstackError` once and prints
``flightstack <command>: <message>`` with exit code 2. Anything else that escapes is a bug and keeps its traceback.
"""

from __future__ import annotations

__all__ = ["FlightstackError"]


class FlightstackError(Exception):
    """Base of flightstack's errors: bad input, a missing file or tool, a process or peer that cannot be reached."""
