"""The per-vehicle table's row formatting: the one-pass line and the cell-by-cell row agree, cell for cell."""

from __future__ import annotations

import csv
import enum
import io
import math

import numpy as np
import pytest

from flightstack.records import INTEGER_COLUMNS, TEXT_COLUMNS, VEHICLE_COLUMNS, format_line, format_row


class _Phase(enum.Enum):
    CRUISE = "cruise"

    def __str__(self) -> str:
        return self.value


def _row(**overrides: object) -> list[object]:
    values: list[object] = []
    for k, name in enumerate(VEHICLE_COLUMNS):
        if name in TEXT_COLUMNS:
            values.append({"unix_s": "1766373000.123456", "phase": _Phase.CRUISE}.get(name, f"text{k}"))
        elif name in INTEGER_COLUMNS:
            values.append(k)
        else:
            values.append(np.float64(0.1 * k + 1e-7) if k % 2 else 1.0 / (k + 3))
    for name, value in overrides.items():
        values[VEHICLE_COLUMNS.index(name)] = value
    return values


def _csv_line(cells: list[str]) -> str:
    out = io.StringIO()
    csv.writer(out).writerow(cells)
    return out.getvalue().rstrip("\r\n")


@pytest.mark.parametrize("overrides", [
    {},
    {"pos_x_m": math.nan, "vel_y_m_s": math.inf, "min_h_m2": -math.inf, "solve_ms": np.float64("nan")},
    {"status": "infeasible", "neighbours": "v1;v2", "health": "ok"},
    {"collective": 0, "t_s": -12345.678901234},
])
def test_the_line_is_the_row_as_csv(overrides: dict[str, object]) -> None:
    row = _row(**overrides)
    line = format_line(row)
    assert line is not None
    assert line == _csv_line(format_row(row))
    assert next(csv.reader([line])) == format_row(row)


@pytest.mark.parametrize("overrides", [
    {"status": "a, b"},            # needs quoting
    {"neighbours": 'say "hi"'},    # needs quoting
    {"sqp_iterations": math.nan},  # a whole number that is not finite
    {"pos_x_m": "not a number"},   # text in a number column
])
def test_rows_the_line_cannot_write_are_left_to_the_csv_writer(overrides: dict[str, object]) -> None:
    row = _row(**overrides)
    assert format_line(row) is None
    format_row(row)  # the fallback writes it


def test_a_row_of_the_wrong_length_is_refused() -> None:
    assert format_line(_row()[:-1]) is None
    with pytest.raises(ValueError):
        format_row(_row()[:-1])


def test_cpu_by_part_charges_each_part_the_process_time_since_the_previous_mark() -> None:
    import time

    from flightstack.stats import CpuByPart

    def spin(seconds: float) -> None:
        end = time.process_time() + seconds
        while time.process_time() < end:
            pass

    cpu = CpuByPart(["a", "b"])
    spin(0.02)  # before start: nobody's
    cpu.start()
    spin(0.03)
    cpu.mark("a")
    time.sleep(0.05)  # asleep: no CPU
    cpu.mark("b")
    assert 0.03 <= cpu.seconds["a"] < 0.045 and cpu.seconds["b"] < 0.01
    with pytest.raises(KeyError):
        cpu.mark("c")
