"""Judging a fault scenario from its ``flightstack fly`` run folder alone.

:class:`Run` reads a run folder back (the orchestrator's ``summary.json``, the emulator's summary and ground truth,
every vehicle's ``onboard.json``, table and ``.tlog`` files). :func:`judge` holds it against an
:class:`Expectation`, written down before the run: the safety outcome (barrier violations and collisions on the
emulator's ground truth), the legs flown, how every process ended (exit code and the onboard process's exit
reason), whether every log is complete (:func:`log_problems`), whether every fault took effect
(:func:`fault_evidence`) and the scenario's own checks (the ``check_*`` factories here). The result is a
:class:`Verdict`: pass or fail, one line of what happened, and the reasons for a failure.

A log is complete when it can be read to its end: every ``.tlog`` record decodes and the records fill the file, every
CSV row has the header's columns, ``onboard.json`` and the summaries parse, ``onboard.log`` ends with the process's
last line. A process the scenario kills (``Expectation.killed``) writes no ``onboard.json`` or summary and may lose
its last, unflushed record or row: for it the files must read up to the kill.
"""

from __future__ import annotations

import csv
import json
import math
import operator
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.comms.mavlink import read_tlog
from flightstack.config import MissionConfig, vehicle_name
from flightstack.faults.spec import FaultSpec
from flightstack.fly import mission_t0_from_table
from flightstack.sim.metrics import SafetyMonitor
from flightstack.sim.world import PairSet

__all__ = [
    "CheckResult",
    "Expectation",
    "Run",
    "Verdict",
    "check_counter",
    "check_emulator_counter",
    "check_emulator_loop",
    "check_ended_within",
    "check_hard_landing",
    "check_mode",
    "check_no_foreign_neighbours",
    "check_phase",
    "check_saw_silent",
    "check_setpoints_finite",
    "check_stopped_commanding",
    "fault_evidence",
    "judge",
    "log_problems",
]

#: Longest ``.tlog`` record (8-byte time stamp + the longest MAVLink 2 packet): what a killed process may lose.
TLOG_RECORD_MAX_BYTES = 8 + 280
_OPS: dict[str, Callable[[float, float], bool]] = {">": operator.gt, ">=": operator.ge, "==": operator.eq,
                                                   "<=": operator.le, "<": operator.lt}
_LAST_LOG_LINE = "onboard process stopped"


@dataclass(frozen=True)
class CheckResult:
    """The outcome of one check: whether it holds and what was seen (a few words)."""

    ok: bool
    text: str


Check = Callable[["Run"], CheckResult]


def _json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _csv_rows(path: Path) -> tuple[list[str], list[list[str]], int]:
    """Header, complete rows and the number of incomplete rows (wrong column count) of a CSV file."""
    with path.open(newline="") as stream:
        reader = csv.reader(stream)
        header = next(reader, [])
        rows, bad = [], 0
        for row in reader:
            if len(row) == len(header):
                rows.append(row)
            else:
                bad += 1
    return header, rows, bad


def _tlog_unread_bytes(path: Path) -> int:
    """Bytes of a ``.tlog`` that are not part of a decodable record (0: complete)."""
    used = sum(8 + len(msg.get_msgbuf()) for _, msg in read_tlog(path))
    return path.stat().st_size - used


class Run:
    """A ``flightstack fly`` run folder, read back.

    Parameters
    ----------
    run_dir : str or Path
    mission : MissionConfig

    Attributes
    ----------
    summary : dict
        The orchestrator's ``summary.json`` (``{}`` if missing).
    emulator : dict or None
        The emulator's ``summary.json`` (``None`` if missing: the emulator was killed).
    onboard : dict of int to (dict or None)
        Each vehicle's ``onboard.json``.
    """

    def __init__(self, run_dir: str | Path, mission: MissionConfig) -> None:
        self.run_dir = Path(run_dir)
        self.mission = mission
        self.summary = _json(self.run_dir / "summary.json") or {}
        self.emulator = _json(self.run_dir / "emulator" / "summary.json")
        self.onboard = {e.id: _json(self.folder(e.id) / "onboard.json") for e in mission.vehicles}
        self._tables: dict[int, list[dict[str, str]]] = {}
        self._truth: tuple[list[str], np.ndarray] | None = None

    def folder(self, vehicle_id: int) -> Path:
        """The vehicle's folder."""
        return self.run_dir / f"vehicle{vehicle_id}"

    def table(self, vehicle_id: int) -> list[dict[str, str]]:
        """The vehicle's table (complete rows), as dicts."""
        if vehicle_id not in self._tables:
            path = self.folder(vehicle_id) / f"vehicle_{vehicle_id}.csv"
            header, rows, _ = _csv_rows(path) if path.exists() else ([], [], 0)
            self._tables[vehicle_id] = [dict(zip(header, row, strict=True)) for row in rows]
        return self._tables[vehicle_id]

    def truth(self) -> tuple[list[str], np.ndarray]:
        """Ground-truth header and rows (complete rows; empty when missing)."""
        if self._truth is None:
            path = self.run_dir / "emulator" / "ground_truth.csv"
            header, rows, _ = _csv_rows(path) if path.exists() else ([], [], 0)
            self._truth = header, np.array(rows, dtype=float).reshape(len(rows), len(header))
        return self._truth

    def mission_t0(self, vehicle_id: int) -> float | None:
        """Unix time the vehicle's mission started (from ``onboard.json``, else its table)."""
        t0 = (self.onboard.get(vehicle_id) or {}).get("mission_t0_unix_s")
        if t0 is not None:
            return float(t0)
        return mission_t0_from_table(self.folder(vehicle_id) / f"vehicle_{vehicle_id}.csv")

    @property
    def fault_report(self) -> dict[str, Any]:
        """The summary's ``faults`` section (events and counters of every layer's injection)."""
        return self.summary.get("faults") or {}

    def safety(self) -> tuple[int | None, int | None, float | None, str]:
        """Violations, collisions and the smallest margin on the ground truth, and where they come from: the
        emulator's summary, or (emulator killed) its ``distances.csv`` up to the kill, sampled at the truth rate."""
        if self.emulator is not None:
            return (self.emulator.get("violations"), self.emulator.get("collisions"),
                    self.emulator.get("min_margin_m"), "")
        path = self.run_dir / "emulator" / "distances.csv"
        if not path.exists():
            return None, None, None, " (no ground truth)"
        _, rows, _ = _csv_rows(path)
        monitor = SafetyMonitor.from_pairs(PairSet.for_mission(self.mission))
        if rows:
            data = np.array(rows, dtype=float)
            monitor.update_series(data[:, 0], data[:, 1:])
        margin = monitor.min_margin_m
        return (monitor.violations, monitor.collisions, margin if math.isfinite(margin) else None,
                " (from distances.csv, up to the kill)")


def log_problems(run: Run, killed: Sequence[str] = ()) -> list[str]:
    """What is missing or unreadable in the run's logs (empty: every log is complete).

    Parameters
    ----------
    run : Run
    killed : sequence of str
        Processes the scenario killed (``"v1"``, ``"emulator"``): their logs need only read up to the kill.

    Returns
    -------
    list of str
    """
    problems: list[str] = []

    def csv_file(path: Path, cut_ok: bool) -> None:
        if not path.exists():
            problems.append(f"{path.relative_to(run.run_dir)} missing")
            return
        bad = _csv_rows(path)[2]
        if bad > (1 if cut_ok else 0):
            problems.append(f"{path.relative_to(run.run_dir)}: {bad} incomplete rows")

    def tlog_file(path: Path, cut_ok: bool) -> None:
        if not path.exists():
            problems.append(f"{path.relative_to(run.run_dir)} missing")
            return
        unread = _tlog_unread_bytes(path)
        if unread > (TLOG_RECORD_MAX_BYTES if cut_ok else 0):
            problems.append(f"{path.relative_to(run.run_dir)}: {unread} of {path.stat().st_size} bytes unreadable")

    team = len(run.mission.vehicles) > 1
    for k, entry in enumerate(run.mission.vehicles):
        name = vehicle_name(entry.id)
        cut = name in killed
        folder = run.folder(entry.id)
        csv_file(folder / f"vehicle_{entry.id}.csv", cut)
        for log_name in ("px4", "neighbours") if team else ("px4",):
            tlog_file(folder / f"{log_name}.tlog", cut)
        if not cut:
            if run.onboard.get(entry.id) is None:
                problems.append(f"{folder.name}/onboard.json missing or unreadable")
            text = (folder / "onboard.log").read_text(errors="replace") if (folder / "onboard.log").exists() else ""
            lines = text.strip().splitlines()
            if not lines or _LAST_LOG_LINE not in lines[-1]:
                problems.append(f"{folder.name}/onboard.log does not end with the process's last line")
        for kind in ("api", "gcs", "mocap"):
            tlog_file(run.run_dir / "emulator" / f"vehicle{k}_{kind}.tlog", "emulator" in killed)
    for name in ("ground_truth.csv", "distances.csv"):
        csv_file(run.run_dir / "emulator" / name, "emulator" in killed)
    if "emulator" not in killed and run.emulator is None:
        problems.append("emulator/summary.json missing or unreadable")
    if not run.summary:
        problems.append("summary.json missing or unreadable")
    return problems


def _proxy_of(spec: FaultSpec, proxy: str) -> bool:
    """Whether the proxy named ``proxy`` (``"px4-link v0"``, ``"neighbours v1->v0"``) carries the links ``spec``
    impairs."""
    kind, _, link = proxy.partition(" v")
    if kind != spec.kind:
        return False
    if kind != "neighbours":
        return link == str(spec.vehicle)
    sender, _, receiver = link.partition("->v")
    return spec.get("from") in (None, int(sender)) and spec.get("to") in (None, int(receiver))


def fault_evidence(run: Run, spec: FaultSpec) -> str | None:
    """How the run shows that ``spec`` was injected (``None``: it was not).

    Emulator faults by their events in the emulator's summary, onboard faults by the steps counted in
    ``onboard.json``, the orchestrator's by its events, proxy counters and attacker counters.
    """
    report = run.fault_report
    if spec.layer == "emulator":
        event = next((e for e in report.get("emulator", []) if e.get("fault") == str(spec)
                      and e.get("event") in ("start", "fired")), None)
        if event is None:
            return None
        if spec.vehicle is None:  # the emulator's own (stall)
            loop = (run.emulator.get("loop") or {}) if run.emulator else {}
            return (f"{spec.kind} at world time {event['t_world_s']:.1f} s; {loop.get('slipped_s', 0.0):.3f} s "
                    f"given up in {loop.get('slips', 0)} slip(s)")
        t0 = run.mission_t0(spec.vehicle)
        if t0 is None or event.get("t_unix_s") is None:
            return f"{spec.kind} at world time {event['t_world_s']:.1f} s (no mission start)"
        return f"{spec.kind} at mission time {float(event['t_unix_s']) - t0:.1f} s"
    if spec.layer == "onboard":
        steps = ((run.onboard.get(spec.vehicle) or {}).get("counters") or {}).get(f"fault_{spec.kind}_steps", 0)
        return f"{spec.kind} for {steps} control steps" if steps else None
    if spec.kind in ("kill", "kill-emulator"):
        event = next((e for e in report.get("events", []) if e.get("fault") == str(spec)), None)
        return None if event is None else f"{spec.kind} at mission time {event['t_mission_s']:.1f} s"
    if spec.kind == "hostile":
        counters = (report.get("attackers") or {}).get(str(spec)) or {}
        sent = {k: v for k, v in counters.items() if k not in ("ticks", "recorded") and v}
        return ", ".join(f"{v} {k}" for k, v in sorted(sent.items())) + " datagrams sent" if sent else None
    totals: dict[str, int] = {}
    for name, counters in (report.get("proxies") or {}).items():
        if _proxy_of(spec, name):
            for key, value in counters.items():
                totals[key] = totals.get(key, 0) + int(value)
    carried = totals.get("forward_in", 0) + totals.get("reverse_in", 0)
    if not carried:
        return None
    effects = [f"{n} {what}" for what in ("dropped", "duplicated", "reordered", "corrupted")
               if (n := sum(totals.get(f"{d}_{what}", 0) for d in ("forward", "reverse")))]
    return f"proxies carried {carried} datagrams" + (": " + ", ".join(effects) if effects else "")


# ---------------------------------------------------------------------------------------------------------- checks


#: Lowest achieved rate of a real-time onboard loop a run passes with, Hz (the loops run at 100 Hz; one busy core
#: beside a flight costs them a few hertz).
MIN_LOOP_HZ = 80.0


def _value(data: Mapping[str, Any] | None, path: Sequence[str]) -> float | None:
    """The number at ``path``, or ``None`` when it is not there (no summary, no such table, no such counter): a
    check of a count that was not reported fails, whatever it compares with."""
    for key in path[:-1]:
        data = data.get(key) if isinstance(data, Mapping) else None
    leaf = data.get(path[-1]) if isinstance(data, Mapping) else None
    return float(leaf) if isinstance(leaf, (int, float)) and not isinstance(leaf, bool) else None


def check_counter(vehicle_id: int, path: Sequence[str], op: str, value: float, label: str) -> Check:
    """A number in the vehicle's ``onboard.json`` (``path`` of keys) compared with ``value``; fails when it was not
    reported (a comparison with nothing reported cannot pass)."""
    def check(run: Run) -> CheckResult:
        seen = _value(run.onboard.get(vehicle_id), path)
        if seen is None:
            return CheckResult(False, f"{vehicle_name(vehicle_id)} {label}: not reported")
        return CheckResult(_OPS[op](seen, value), f"{vehicle_name(vehicle_id)} {label} {seen:g}")
    return check


def check_emulator_counter(vehicle_id: int, key: str, op: str, value: float, label: str) -> Check:
    """A counter of the vehicle in the emulator's summary compared with ``value``."""
    def check(run: Run) -> CheckResult:
        seen = _value(run.emulator, ("vehicle_counters", vehicle_name(vehicle_id), key))
        if seen is None:
            return CheckResult(False, f"{vehicle_name(vehicle_id)} {label}: not reported")
        return CheckResult(_OPS[op](seen, value), f"{vehicle_name(vehicle_id)} {label} {seen:g}")
    return check


def check_counter_covers_emulator(vehicle_id: int, path: Sequence[str], emulator_key: str, label: str) -> Check:
    """The vehicle's ``onboard.json`` counter at ``path`` is at least the emulator's counter ``emulator_key`` of
    the vehicle, which must be positive: e.g. every frame the emulator displaced was gated (how many frames a fault
    window holds depends on where the frames fall in it)."""
    def check(run: Run) -> CheckResult:
        name = vehicle_name(vehicle_id)
        seen = _value(run.onboard.get(vehicle_id), path)
        made = _value(run.emulator, ("vehicle_counters", name, emulator_key))
        if seen is None or made is None:
            return CheckResult(False, f"{name} {label}: not reported")
        return CheckResult(made > 0 and seen >= made, f"{name} {label} {seen:g} of {made:g}")
    return check


def check_counter_covers_attacker(vehicle_id: int, path: Sequence[str], attack: str, sent: Sequence[str],
                                  fraction: float, label: str, unit: str = "datagrams") -> Check:
    """The vehicle's ``onboard.json`` counter at ``path`` is at least ``fraction`` of the datagrams of kinds
    ``sent`` that the attacker of fault ``attack`` (a fault specification string) sent, which must be some: the
    receiver's own count of what it dropped, against the attacker's (datagrams sent before the receiver was up or
    after it ended are not received, hence the fraction). ``unit``: what the receiver's counter counts
    (``"packets"`` for the signature verdicts, several per datagram)."""
    def check(run: Run) -> CheckResult:
        name = vehicle_name(vehicle_id)
        counters = (run.fault_report.get("attackers") or {}).get(str(FaultSpec.parse(attack)))
        seen = _value(run.onboard.get(vehicle_id), path)
        if seen is None or not isinstance(counters, Mapping):
            return CheckResult(False, f"{name} {label}: not reported")
        made = sum(int(counters.get(kind, 0)) for kind in sent)
        return CheckResult(made > 0 and seen >= fraction * made,
                           f"{name} {label}: {seen:g} {unit} of {made:g} datagrams sent")
    return check


#: How far a measured clock lead may exceed the offset, s: a receiver reads its clock at the start of its tick and
#: the channel a few milliseconds later, so a packet signed in between arrives "early" by up to that much.
_TICK_READ_DELAY_S = 0.005


def check_clock_lead(vehicle_id: int, other_id: int, expected_s: float, tolerance_s: float) -> Check:
    """The largest lead of ``other_id``'s signing times over the vehicle's clock (``onboard.json``
    ``neighbour_clock_lead_ms``: the other's clock offset less the shortest delivery time) is within
    ``[expected_s - tolerance_s, expected_s + 5 ms]`` (see ``_TICK_READ_DELAY_S``)."""
    def check(run: Run) -> CheckResult:
        name = vehicle_name(vehicle_id)
        leads = (run.onboard.get(vehicle_id) or {}).get("neighbour_clock_lead_ms")
        lead_ms = leads.get(str(other_id)) if isinstance(leads, Mapping) else None
        if not isinstance(lead_ms, (int, float)):
            return CheckResult(False, f"{name}: no clock lead of {vehicle_name(other_id)} reported")
        ok = (expected_s - tolerance_s) * 1e3 <= lead_ms <= (expected_s + _TICK_READ_DELAY_S) * 1e3
        return CheckResult(ok, f"{name} sees {vehicle_name(other_id)}'s clock {lead_ms:+.1f} ms ahead")
    return check


def check_emulator_loop(key: str, op: str, value: float, label: str) -> Check:
    """A figure of the emulator's loop (its summary's ``loop``) compared with ``value``; fails when it was not
    reported."""
    def check(run: Run) -> CheckResult:
        seen = _value(run.emulator, ("loop", key))
        if seen is None:
            return CheckResult(False, f"emulator {label}: not reported")
        return CheckResult(_OPS[op](seen, value), f"emulator {label} {seen:g}")
    return check


def check_phase(vehicle_id: int, phase: str, present: bool = True) -> Check:
    """Whether the vehicle's onboard process went through ``phase`` (``present=False``: never did)."""
    def check(run: Run) -> CheckResult:
        phases = [p.get("phase") for p in (run.onboard.get(vehicle_id) or {}).get("phases", [])]
        seen = phase in phases
        return CheckResult(seen == present, f"{vehicle_name(vehicle_id)} {'went' if seen else 'never went'} "
                                            f"{phase}")
    return check


def check_mode(vehicle_id: int, main_mode: int, sub_mode: int, label: str) -> Check:
    """Whether the vehicle's autopilot was in PX4 mode ``(main_mode, sub_mode)`` at some point (ground truth)."""
    def check(run: Run) -> CheckResult:
        header, truth = run.truth()
        name = vehicle_name(vehicle_id)
        if not truth.size or f"{name}_main_mode" not in header:
            return CheckResult(False, f"{name}: no ground truth")
        main = truth[:, header.index(f"{name}_main_mode")]
        sub = truth[:, header.index(f"{name}_sub_mode")]
        seen = bool(np.any((main == main_mode) & (sub == sub_mode)))
        return CheckResult(seen, f"{name}'s autopilot {'went' if seen else 'never went'} to {label}")
    return check


def check_hard_landing(vehicle_id: int, expected: bool) -> Check:
    """Whether the emulator recorded a hard landing of the vehicle (as ``expected``)."""
    def check(run: Run) -> CheckResult:
        name = vehicle_name(vehicle_id)
        hits = [h for h in (run.emulator or {}).get("hard_landings", []) if h.get("vehicle") == name]
        speed = max((abs(float(h.get("speed_m_s", 0.0))) for h in hits), default=0.0)
        text = f"{name} hit the floor at {speed:.1f} m/s" if hits else f"no hard landing of {name}"
        return CheckResult(bool(hits) == expected, text)
    return check


def _first_unix(rows: Sequence[Mapping[str, str]], column: str, values: Sequence[str]) -> float | None:
    return next((float(r["unix_s"]) for r in rows if r.get(column) in values), None)


def check_stopped_commanding(vehicle_id: int, states: Sequence[str], within_s: float = 0.1) -> Check:
    """Whether the vehicle's onboard process sent no setpoint later than ``within_s`` after its offboard state
    machine first reached one of ``states`` (from its table and its ``px4.tlog``)."""
    def check(run: Run) -> CheckResult:
        name = vehicle_name(vehicle_id)
        since = _first_unix(run.table(vehicle_id), "offboard", states)
        if since is None:
            return CheckResult(False, f"{name} never reached {'/'.join(states)}")
        sent = [t for t, m in read_tlog(run.folder(vehicle_id) / "px4.tlog") if m.get_srcSystem() == vehicle_id + 1
                and m.get_type() in ("SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET")]
        late = [t for t in sent if t * 1e-6 > since + within_s]
        return CheckResult(not late, f"{name} {len(late)} setpoints after {states[0]}")
    return check


def check_setpoints_finite(vehicle_id: int) -> Check:
    """Whether every setpoint the vehicle's onboard process sent to PX4 was finite (from its ``px4.tlog``)."""
    def check(run: Run) -> CheckResult:
        bad = 0
        for _, m in read_tlog(run.folder(vehicle_id) / "px4.tlog"):
            if m.get_srcSystem() != vehicle_id + 1 or m.get_type() != "SET_ATTITUDE_TARGET":
                continue
            values = [*m.q, m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust]
            bad += int(not all(math.isfinite(float(v)) for v in values))
        return CheckResult(bad == 0, f"{vehicle_name(vehicle_id)} {bad} non-finite setpoints")
    return check


def check_saw_silent(vehicle_id: int, other_id: int, present: bool = True) -> Check:
    """Whether the vehicle held ``other_id`` as a silent or hazard neighbour at some point (its table);
    ``present=False``: never during its mission (the rows of phase ``mission``, of which there must be some)."""
    def check(run: Run) -> CheckResult:
        rows = run.table(vehicle_id) if present else [r for r in run.table(vehicle_id) if r.get("phase") == "mission"]
        seen = any(int(r.get("silent") or 0) + int(r.get("hazards") or 0) > 0 for r in rows)
        during = "" if present else " during its mission"
        return CheckResult(seen == present and bool(rows), f"{vehicle_name(vehicle_id)} "
                           f"{'held' if seen else 'never held'} {vehicle_name(other_id)} as silent{during}")
    return check


def check_no_foreign_neighbours(vehicle_id: int) -> Check:
    """Whether the vehicle's neighbour table holds team members only (``onboard.json``)."""
    def check(run: Run) -> CheckResult:
        team = {e.id for e in run.mission.vehicles}
        ids = {int(n.get("vehicle_id", -1)) for n in (run.onboard.get(vehicle_id) or {}).get("neighbours", [])}
        foreign = sorted(ids - team)
        return CheckResult(not foreign, f"{vehicle_name(vehicle_id)} neighbour table "
                                        f"{'holds ' + str(foreign) if foreign else 'team only'}")
    return check


def check_ended_within(vehicle_id: int, after_fault: str, within_s: float) -> Check:
    """Whether the vehicle's onboard process ended (last table row) within ``within_s`` of the orchestrator's fault
    ``after_fault`` (a fault specification string)."""
    def check(run: Run) -> CheckResult:
        name = vehicle_name(vehicle_id)
        wanted = str(FaultSpec.parse(after_fault))
        event = next((e for e in run.fault_report.get("events", []) if e.get("fault") == wanted), None)
        rows = run.table(vehicle_id)
        if event is None or not rows:
            return CheckResult(False, f"{name}: no fault event or no table")
        took = float(rows[-1]["unix_s"]) - float(event["t_unix_s"])
        return CheckResult(took <= within_s, f"{name} stopped {took:.1f} s after it")
    return check


# ---------------------------------------------------------------------------------------------------------- verdict


@dataclass(frozen=True)
class Expectation:
    """What a scenario must show (see the module notes).

    Attributes
    ----------
    exits : mapping of str to int
        Exit code per process (``"v0"``, ``"emulator"``); 0 for those not named. A killed process exits -9.
    reasons : mapping of str to tuple of str
        Allowed onboard exit reasons per vehicle; ``("landed",)`` for those not named (killed ones: none).
    legs : mapping of str to int
        Legs each vehicle must complete at least; every leg of the mission for those not named.
    killed : tuple of str
        Processes the scenario kills.
    max_violations : int or None
        Most barrier violations allowed (``None``: reported, not judged).
    max_collisions : int
    hard_landings : tuple of str
        Vehicles that may hit the floor faster than a landing should (``HARD_LANDING_M_S``); any other's hard
        landing fails the run.
    min_loop_hz : float or None
        Lowest achieved rate of every onboard loop in a real-time run that was not killed, Hz (``None``: not
        judged); lockstep runs tick on the world's clock and are not judged on it.
    checks : tuple of callables
        The scenario's own checks.
    """

    exits: Mapping[str, int] = field(default_factory=dict)
    reasons: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    legs: Mapping[str, int] = field(default_factory=dict)
    killed: tuple[str, ...] = ()
    max_violations: int | None = 0
    max_collisions: int = 0
    hard_landings: tuple[str, ...] = ()
    min_loop_hz: float | None = MIN_LOOP_HZ
    checks: tuple[Check, ...] = ()


@dataclass(frozen=True)
class Verdict:
    """A judged scenario run.

    Attributes
    ----------
    passed : bool
    happened : str
        What happened, one line (violations, collisions, legs, how each process ended, logs, the faults'
        evidence, the checks).
    failures : list of str
        Why it failed (empty when it passed).
    details : dict
        The numbers behind it (JSON-ready).
    """

    passed: bool
    happened: str
    failures: list[str]
    details: dict[str, Any]


def judge(run: Run, expect: Expectation, faults: Sequence[FaultSpec]) -> Verdict:
    """Judge a run against what was expected of it.

    Parameters
    ----------
    run : Run
    expect : Expectation
    faults : sequence of FaultSpec
        The faults the run was given.

    Returns
    -------
    Verdict
    """
    failures: list[str] = []
    parts: list[str] = []
    violations, collisions, margin, source = run.safety()
    margin_text = f", min margin {margin:.2f} m" if margin is not None else ""
    parts.append(f"violations {violations}, collisions {collisions}{margin_text}{source}")
    if collisions is None or collisions > expect.max_collisions:
        failures.append(f"collisions {collisions} (allowed {expect.max_collisions})")
    if expect.max_violations is not None and (violations is None or violations > expect.max_violations):
        failures.append(f"violations {violations} (allowed {expect.max_violations})")
    legs = run.summary.get("legs_completed") or {}
    total = int(run.summary.get("legs_total") or run.mission.reference.legs)
    parts.append("legs " + ", ".join(f"{name} {legs.get(name, 0)}/{total}" for name in
                                     (vehicle_name(e.id) for e in run.mission.vehicles)))
    for entry in run.mission.vehicles:
        name = vehicle_name(entry.id)
        need = expect.legs.get(name, total)
        if int(legs.get(name, 0)) < need:
            failures.append(f"{name} flew {legs.get(name, 0)} legs (expected at least {need})")
    processes = run.summary.get("processes") or {}
    ended = []
    for name in [vehicle_name(e.id) for e in run.mission.vehicles] + ["emulator"]:
        code = processes.get(name)
        want = expect.exits.get(name, 0)
        reason = None
        if name != "emulator":
            vid = next(e.id for e in run.mission.vehicles if vehicle_name(e.id) == name)
            reason = (run.onboard.get(vid) or {}).get("exit_reason")
        ended.append(f"{name} exit {code}" + (f" ({reason})" if reason else ""))
        if code != want:
            failures.append(f"{name} exited {code} (expected {want})")
        if name != "emulator" and name not in expect.killed:
            allowed = expect.reasons.get(name, ("landed",))
            if reason not in allowed:
                failures.append(f"{name} ended '{reason}' (expected {' or '.join(allowed)})")
    parts.append(", ".join(ended))
    for impact in (run.emulator or {}).get("hard_landings", []):
        if impact.get("vehicle") not in expect.hard_landings:
            failures.append(f"{impact.get('vehicle')} hit the floor at {abs(float(impact.get('speed_m_s', 0.0))):.1f} "
                            "m/s (no hard landing expected)")
    if expect.min_loop_hz is not None:
        for entry in run.mission.vehicles:
            name, onboard = vehicle_name(entry.id), run.onboard.get(entry.id) or {}
            rate = onboard.get("achieved_rate_hz")
            if name not in expect.killed and not onboard.get("lockstep") and rate is not None \
                    and rate < expect.min_loop_hz:
                failures.append(f"{name} loop {rate:.0f} Hz (expected at least {expect.min_loop_hz:g})")
    problems = log_problems(run, expect.killed)
    parts.append("logs complete" if not problems else "logs: " + "; ".join(problems))
    failures += problems
    evidence = []
    for spec in faults:
        seen = fault_evidence(run, spec)
        if seen is None:
            failures.append(f"no sign that {spec} was injected")
        else:
            evidence.append(seen)
    if evidence:
        parts.append("injected: " + "; ".join(evidence))
    for check in expect.checks:
        try:
            result = check(run)
        except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
            result = CheckResult(False, f"check could not run: {exc}")
        parts.append(result.text)
        if not result.ok:
            failures.append(result.text)
    loop = (run.emulator or {}).get("loop") or {}
    rtf = loop.get("real_time_factor")
    lockstep = bool(((run.emulator or {}).get("config") or {}).get("lockstep"))
    if rtf is not None and rtf < 0.98 and not lockstep:
        parts.append(f"emulator real-time factor {rtf:.2f} ({loop.get('slips', 0)} slips: the machine was loaded)")
    details = {"violations": violations, "collisions": collisions, "min_margin_m": margin, "legs": legs,
               "processes": processes, "log_problems": problems, "real_time_factor": rtf}
    return Verdict(not failures, "; ".join(parts), failures, details)
