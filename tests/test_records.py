"""The per-vehicle table's row formatting, and the CPU accounting by part."""

from __future__ import annotations

import csv
import enum
import io
import math

import numpy as np
import pytest

from flightstack.records import INTEGER_COLUMNS, TEXT_COLUMNS, VEHICLE_COLUMNS, format_row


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


def test_a_row_writes_numbers_to_nine_digits_whole_numbers_whole_and_non_finite_values_empty() -> None:
    row = format_row(_row(pos_x_m=math.nan, vel_y_m_s=math.inf, min_h_m2=-math.inf, solve_ms=np.float64("nan"),
                          collective=0, t_s=-12345.678901234, status="a, b"))
    cells = dict(zip(VEHICLE_COLUMNS, row, strict=True))
    assert cells["pos_x_m"] == cells["vel_y_m_s"] == cells["min_h_m2"] == cells["solve_ms"] == ""
    assert cells["t_s"] == "-12345.6789" and cells["collective"] == "0"
    assert cells["phase"] == "cruise" and cells["status"] == "a, b"
    for name in INTEGER_COLUMNS:
        assert cells[name] == str(VEHICLE_COLUMNS.index(name))
    out = io.StringIO()
    csv.writer(out).writerow(row)
    assert next(csv.reader([out.getvalue()])) == row  # text that needs quoting survives the CSV writer


def test_a_row_of_the_wrong_length_is_refused() -> None:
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
