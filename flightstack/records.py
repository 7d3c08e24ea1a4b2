"""The per-vehicle table (``vehicle_<id>.csv``) that a simulation and an onboard process both write.

One column list and one cell format, so that replay, plots, the fault judges and the campaign read a table without
asking which program wrote it. A simulation has no estimator, autopilot link or neighbour channel: it leaves those
columns empty. An empty cell means "not measured" (a non-finite number is written as empty too).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["INTEGER_COLUMNS", "STATE_COLUMNS", "TEXT_COLUMNS", "VEHICLE_COLUMNS", "format_cell", "format_row",
           "vehicle_row"]

_AXES = ("x", "y", "z")

#: The state the controller was given (ENU/FLU): the true state in a simulation, the estimate onboard.
STATE_COLUMNS = (
    *[f"pos_{a}_m" for a in _AXES], *[f"vel_{a}_m_s" for a in _AXES], "q_w", "q_x", "q_y", "q_z",
    *[f"omega_{a}_rad_s" for a in _AXES],
)

#: Every column, in file order. ``t_s`` is mission time; ``unix_s`` the wall clock of an onboard process.
VEHICLE_COLUMNS = (
    "t_s", "unix_s", "phase", "offboard", *STATE_COLUMNS, "health", "mocap_age_s", "pos_std_m",
    *[f"ref_pos_{a}_m" for a in _AXES], *[f"ref_vel_{a}_m_s" for a in _AXES], *[f"thrust_{k}_n" for k in range(4)],
    *[f"rate_sp_{a}_frd_rad_s" for a in _AXES], "collective", *[f"motor_cmd_{k}" for k in range(4)],
    "solve_ms", "status", "sqp_iterations", "n_constraints", "min_h_m2", "min_g", "max_violation", "neighbours",
    "silent", "hazards", "loop_dt_ms", "latency_ms",
)

#: Columns of whole numbers.
INTEGER_COLUMNS = frozenset({"sqp_iterations", "n_constraints", "silent", "hazards"})

#: Columns of text (``unix_s`` is written already formatted, to the microsecond).
TEXT_COLUMNS = frozenset({"unix_s", "phase", "offboard", "health", "status", "neighbours"})

_INDEX = {name: i for i, name in enumerate(VEHICLE_COLUMNS)}
_IS_INTEGER = tuple(name in INTEGER_COLUMNS for name in VEHICLE_COLUMNS)


#: How a float cell is written: 9 significant digits.
_FLOAT_FORMAT = ".9g"


def format_cell(value: Any, integer: bool = False) -> str:
    """One cell: a float with 9 significant digits (``integer``: as a whole number), empty when not finite;
    anything else as its text."""
    if type(value) is float or (isinstance(value, (np.floating, int, np.integer)) and not isinstance(value, bool)):
        number = float(value)
        if number != number or number in (math.inf, -math.inf):
            return ""
        return str(int(number)) if integer else format(number, _FLOAT_FORMAT)
    return str(value)


def format_row(values: Sequence[Any]) -> list[str]:
    """A whole table row from ``values`` in :data:`VEHICLE_COLUMNS` order, formatted (the onboard process fills
    every column at 100 Hz: no name lookups).

    Raises
    ------
    ValueError
        If there are not as many values as columns.
    """
    row = []
    for value, integer in zip(values, _IS_INTEGER, strict=True):
        if type(value) is float and not integer:  # most cells: format_cell's first case, inline
            row.append(format(value, _FLOAT_FORMAT) if value - value == 0.0 else "")  # inf - inf, nan - nan: nan
        else:
            row.append(format_cell(value, integer))
    return row


def vehicle_row(values: Mapping[str, Any]) -> list[str]:
    """The table row of ``values`` (column name -> value), formatted, empty where a column has no value.

    Raises
    ------
    KeyError
        If a name is not a column of the table.
    """
    row = [""] * len(VEHICLE_COLUMNS)
    for name, value in values.items():
        row[_INDEX[name]] = format_cell(value, name in INTEGER_COLUMNS)
    return row
