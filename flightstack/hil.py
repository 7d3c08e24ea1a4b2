"""The HIL budget benchmark (``flightstack bench hil``): one ``fly`` run, its CPU use per process and its timing.

It flies a mission through :func:`flightstack.fly.fly` (the emulator and one onboard process per vehicle, each a
separate OS process on loopback MAVLink), optionally with ``background_load`` busy processes beside it, each in a
session of its own as a user's other work would be, and reports from the run folder:

- each process's CPU share of one core over its loop (CPU seconds per wall second, from the process's own
  accounting: the emulator's ``summary.json`` and each ``onboard.json``);
- the emulator's real-time factor and the world time it gave up (slips);
- each onboard loop's achieved rate and mocap-to-setpoint latency p50 / p99;
- the verdict on the ground truth (violations, collisions, legs) and every process's exit code.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from flightstack.fly import FlyConfig, fly

__all__ = ["DEFAULT_HIL_MISSION", "bench_hil", "format_hil_report"]

#: The README's demo mission.
DEFAULT_HIL_MISSION = Path(__file__).resolve().parents[1] / "missions" / "lab_demo.yaml"

_BUSY_LOOP = "while True:\n    pass\n"


@contextlib.contextmanager
def background_load(processes: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    """``processes`` busy-looping Python processes, each in its own session, stopped on exit."""
    procs = [subprocess.Popen([sys.executable, "-c", _BUSY_LOOP], stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
             for _ in range(processes)]
    try:
        yield procs
    finally:
        for proc in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def bench_hil(mission_path: Path = DEFAULT_HIL_MISSION, *, background: int = 0, setpoint_mode: str = "rate",
              out_dir: Path | None = None, seed: int = 0) -> dict[str, Any]:
    """Fly ``mission_path`` through ``fly`` and report the HIL budget figures.

    Parameters
    ----------
    mission_path : Path
        Mission file (default the README's demo).
    background : int
        Busy processes run beside the flight (0: none).
    setpoint_mode : str
        ``"rate"`` or ``"actuator"``.
    out_dir : Path, optional
        Run folder (default a new temporary folder, kept and named in the report).
    seed : int
        Emulator noise seed.

    Returns
    -------
    dict
        ``{"mission", "background_load", "processes": {"emulator": {"cpu_share", "cpu_share_by_part", "exit"},
        "v<id>": {"cpu_share", "cpu_share_by_part", "loop_hz", "latency_p50_ms", "latency_p99_ms", "exit",
        "exit_reason"}}, "total_cpu_share",
        "real_time_factor", "slipped_s", "violations", "collisions", "all_legs_completed", "legs_completed",
        "all_exit_zero", "run_dir"}``.
    """
    run_dir = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="flightstack-bench-hil-"))
    with background_load(background):
        summary = fly(FlyConfig(mission_path=Path(mission_path), out_dir=run_dir, setpoint_mode=setpoint_mode,
                                seed=seed))
    loop = summary.get("emulator_loop") or {}
    exits = summary.get("processes") or {}
    processes: dict[str, dict[str, Any]] = {"emulator": {"cpu_share": loop.get("cpu_share"),
                                                         "cpu_share_by_part": loop.get("cpu_share_by_part"),
                                                         "exit": exits.get("emulator")}}
    for name, o in (summary.get("onboard") or {}).items():
        latency = o.get("latency_ms") or {}
        processes[name] = {"cpu_share": o.get("cpu_share"), "cpu_share_by_part": o.get("cpu_share_by_part"),
                           "loop_hz": o.get("achieved_rate_hz"), "latency_p50_ms": latency.get("median"),
                           "latency_p99_ms": latency.get("p99"), "exit": exits.get(name),
                           "exit_reason": o.get("exit_reason")}
    shares = [p["cpu_share"] for p in processes.values()]
    return {
        "mission": summary.get("mission"),
        "background_load": background,
        "processes": processes,
        "total_cpu_share": sum(shares) if all(s is not None for s in shares) else None,
        "real_time_factor": loop.get("real_time_factor"),
        "slipped_s": loop.get("slipped_s"),
        "violations": summary.get("violations"),
        "collisions": summary.get("collisions"),
        "all_legs_completed": summary.get("all_legs_completed"),
        "legs_completed": summary.get("legs_completed"),
        "all_exit_zero": bool(exits) and all(code == 0 for code in exits.values()),
        "run_dir": str(run_dir),
    }


def format_hil_report(report: dict[str, Any]) -> str:
    """The report of :func:`bench_hil` as a table and a verdict line."""

    def num(value: Any, fmt: str) -> str:
        return "-" if value is None else format(value, fmt)

    lines = [f"bench hil: {report['mission']}, {report['background_load']} busy process(es) beside it",
             f"{'process':<10} {'CPU share':>9} {'loop Hz':>8} {'lat p50 ms':>10} {'lat p99 ms':>10} {'exit':>5}"]
    for name, p in report["processes"].items():
        lines.append(f"{name:<10} {num(p.get('cpu_share'), '.3f'):>9} {num(p.get('loop_hz'), '.1f'):>8} "
                     f"{num(p.get('latency_p50_ms'), '.1f'):>10} {num(p.get('latency_p99_ms'), '.1f'):>10} "
                     f"{num(p.get('exit'), 'd'):>5}")
    lines.append(f"{'total':<10} {num(report['total_cpu_share'], '.3f'):>9}")
    emulator_parts = report["processes"].get("emulator", {}).get("cpu_share_by_part")
    if emulator_parts:
        lines.append("emulator CPU share by part of the loop: " + "  ".join(
            f"{part} {share:.3f}" for part, share in emulator_parts.items()))
    parts = [p["cpu_share_by_part"] for name, p in report["processes"].items()
             if name != "emulator" and p.get("cpu_share_by_part")]
    if parts:
        spans = {part: (min(p.get(part, 0.0) for p in parts), max(p.get(part, 0.0) for p in parts))
                 for part in parts[0]}
        lines.append("onboard CPU share by part of the tick (min-max over the vehicles): " + "  ".join(
            f"{part} {low:.3f}-{high:.3f}" for part, (low, high) in spans.items()))
    lines.append(f"real-time factor {num(report['real_time_factor'], '.4f')}, slipped {num(report['slipped_s'], '.3f')}"
                 f" s; violations {report['violations']}, collisions {report['collisions']}, legs "
                 f"{report['legs_completed']}, all processes exit 0: {report['all_exit_zero']}")
    lines.append(f"run folder: {report['run_dir']}")
    return "\n".join(lines)
