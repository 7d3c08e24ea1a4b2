"""The base of the package's typed states: enum members that read, print and serialize as their text value.

A phase, an offboard state or a verdict is an enum member in code (compared by identity, misspellings fail at
import) and its plain value in logs, CSV tables and JSON (``str(Phase.MISSION) == "mission"``).
"""

from __future__ import annotations

import enum

__all__ = ["TextEnum"]


class TextEnum(str, enum.Enum):
    """A ``str`` enum whose ``str()`` and ``format()`` give the value, as :class:`enum.StrEnum` does (3.11+)."""

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, spec: str) -> str:
        return format(str(self.value), spec)
