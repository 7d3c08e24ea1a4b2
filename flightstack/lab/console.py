"""The ground console's text: the fleet as a fixed-width table, command reports, and the live console
(``flightstack fleet``) that redraws the table and sends the operator's keys as fleet commands."""

from __future__ import annotations

import select
import time
from collections.abc import Callable, Sequence
from typing import TextIO

from flightstack.lab.fleet import CommandReport, Fleet, VehicleRow

__all__ = ["format_reports", "format_table", "run_console"]


def _cell(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def format_table(rows: Sequence[VehicleRow]) -> str:
    """The rows as a fixed-width text table (one header line, one line per vehicle)."""
    header = f"{'id':>3} {'link':<5} {'mode':<10} {'armed':<6} {'landed':<8} {'battery':<12} {'est':<9} " \
             f"{'phase':<9} {'rate Hz':>7} {'closest m':>9} {'margin m':>8}"
    lines = [header]
    for r in rows:
        battery = " ".join(p for p in (_cell(r.battery_pct, ".0f") + "%" if r.battery_pct is not None else "",
                                       _cell(r.battery_v, ".1f") + "V" if r.battery_v is not None else "") if p)
        est = "-" if r.position_ok is None else ("ok" if r.position_ok else "BAD")
        if r.quality is not None:
            est += f" q{r.quality}"
        lines.append(f"{r.vehicle_id:>3} {'ok' if r.connected else 'LOST':<5} {r.mode:<10} "
                     f"{'ARMED' if r.armed else 'no':<6} {r.landed_name:<8} "
                     f"{battery or '-':<12} {est:<9} {r.phase or '-':<9} {_cell(r.rate_hz, '.0f'):>7} "
                     f"{_cell(r.closest_m, '.2f'):>9} {_cell(r.margin_m, '+.2f'):>8}")
    return "\n".join(lines)


def format_reports(reports: Sequence[CommandReport]) -> str:
    """One line per vehicle: ``land vehicle 0: accepted``."""
    return "\n".join(f"{r.action} vehicle {r.vehicle_id}: {r.message}" for r in reports)


_KEYS = {"s": "start", "h": "hold", "l": "land", "d": "disarm"}
_HELP = "keys: s start mission | h hold all | l land all | d disarm landed | q or Ctrl-C: EMERGENCY LAND ALL and quit"


def run_console(fleet: Fleet, out: TextIO, *, refresh_hz: float = 4.0, keys: TextIO | None = None) -> int:
    """The live table until ``q`` or Ctrl-C, which land every armed vehicle before returning.

    Parameters
    ----------
    fleet : Fleet
    out : text stream
        Where the table is drawn (ANSI clear-screen between refreshes).
    refresh_hz : float
        Redraws per second.
    keys : text stream, optional
        Where key presses come from (a terminal is put in cbreak mode meanwhile); default none (only Ctrl-C).

    Returns
    -------
    int
        0 when every land command was accepted, 1 otherwise.
    """
    last: list[CommandReport] = []
    period = 1.0 / refresh_hz
    restore = _cbreak(keys)
    try:
        while True:
            fleet.poll()
            out.write("\x1b[H\x1b[2J" + format_table(fleet.rows()) + "\n\n" + _HELP + "\n")
            if last:
                out.write(format_reports(last) + "\n")
            out.flush()
            key = _read_key(keys, period)
            if key == "q":
                break
            if key in _KEYS:
                last = fleet.command(_KEYS[key])
    except KeyboardInterrupt:
        pass
    finally:
        restore()
    out.write("emergency: landing every armed vehicle\n")
    reports = fleet.land_all()
    out.write(format_reports(reports) + "\n")
    out.flush()
    return 0 if all(r.accepted or not r.sent for r in reports) else 1


def _cbreak(keys: TextIO | None) -> Callable[[], None]:
    """Put a terminal in cbreak mode (keys arrive without Enter); returns what restores it."""
    if keys is None or not keys.isatty():
        return lambda: None
    import termios
    import tty

    saved = termios.tcgetattr(keys.fileno())
    tty.setcbreak(keys.fileno())
    return lambda: termios.tcsetattr(keys.fileno(), termios.TCSADRAIN, saved)


def _read_key(keys: TextIO | None, timeout_s: float) -> str | None:
    if keys is None:
        time.sleep(timeout_s)
        return None
    ready, _, _ = select.select([keys], [], [], timeout_s)
    return keys.read(1).lower() if ready else None
