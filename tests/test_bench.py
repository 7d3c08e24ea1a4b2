"""``flightstack bench nmpc``: the squeeze-scene benchmark, with a variant timed side by side."""

from __future__ import annotations

import contextlib
import json
import subprocess
from pathlib import Path

import pytest

from flightstack import hil
from flightstack.cli import main


def test_bench_nmpc_times_an_override_beside_the_mission_controller(capsys):
    code = main(["bench", "nmpc", "--steps", "5", "--constraints", "0", "3", "--set", "relative_velocity=exact",
                 "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["variants"] == ["mission", "relative_velocity=exact"]
    rows = [(r["variant"], r["constraints"]) for r in report["results"]]
    # Interleaved per constraint count, so both see the same machine state.
    assert rows == [("mission", 0), ("relative_velocity=exact", 0), ("mission", 3), ("relative_velocity=exact", 3)]
    assert all(r["steps"] == 5 and r["median_ms"] > 0.0 for r in report["results"])
    assert all(r["min_margin_m"] is not None for r in report["results"] if r["constraints"] == 3)


def test_bench_nmpc_table_has_a_variant_column_only_with_variants(capsys):
    assert main(["bench", "nmpc", "--steps", "3", "--constraints", "0"]) == 0
    single = capsys.readouterr().out
    assert "variant" not in single and "constraints" in single
    assert main(["bench", "nmpc", "--steps", "3", "--constraints", "0", "--set", "deadlock=right_hand"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].startswith("variant") and any(line.startswith("deadlock=right_hand") for line in lines)


def test_bench_nmpc_rejects_an_unknown_override(capsys):
    assert main(["bench", "nmpc", "--steps", "3", "--constraints", "0", "--set", "relative_velocity=sideways"]) != 0
    assert "relative_velocity" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_hil_reports_every_process_with_a_busy_process_beside_the_flight(tmp_path, capsys, monkeypatch):
    """``bench hil`` flies through ``fly`` (separate processes over UDP) with one busy process beside it and
    reports each process's CPU share, the loops and the verdict; the busy process is gone afterwards."""
    mission = tmp_path / "hop.yaml"
    vehicle = Path(__file__).resolve().parents[1] / "vehicles" / "voxl2_quad.yaml"
    mission.write_text(f"name: hop\nduration_s: 30\nvehicle_file: {vehicle}\n"
                       "arena: {min_m: [-4, -3, 0], max_m: [4, 3, 3]}\n"
                       "reference: {legs: 1, hover_s: 1.0, peak_speed_m_s: 0.6}\n"
                       "vehicles:\n  - {id: 0, start_m: [0.0, 0.0, 1.0], goal_m: [1.5, 0.5, 1.3]}\n")
    started: list[subprocess.Popen[bytes]] = []
    real_load = hil.background_load

    @contextlib.contextmanager
    def recorded_load(processes: int):
        with real_load(processes) as procs:
            started.extend(procs)
            yield procs

    monkeypatch.setattr(hil, "background_load", recorded_load)
    code = main(["bench", "hil", str(mission), "--background-load", "1", "--out", str(tmp_path / "run"), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0, report
    assert report["mission"] == "hop" and report["background_load"] == 1
    assert set(report["processes"]) == {"emulator", "v0"}
    for name, process in report["processes"].items():
        assert 0.0 < process["cpu_share"] < 2.0 and process["exit"] == 0, (name, process)
    assert report["processes"]["v0"]["loop_hz"] > 50.0 and report["processes"]["v0"]["latency_p99_ms"] > 0.0
    # The tick's parts: each took some CPU, and together no more than the whole process.
    parts = report["processes"]["v0"]["cpu_share_by_part"]
    assert list(parts) == ["autopilot", "mocap", "neighbours", "estimate", "control", "setpoint", "broadcast", "log"]
    assert all(share > 0.0 for share in parts.values()), parts
    assert sum(parts.values()) <= report["processes"]["v0"]["cpu_share"] + 1e-9
    assert report["total_cpu_share"] == pytest.approx(sum(p["cpu_share"] for p in report["processes"].values()))
    assert report["violations"] == 0 and report["all_legs_completed"] and report["all_exit_zero"]
    assert 0.9 < report["real_time_factor"] < 1.1
    # The busy process it started ran beside the flight and was stopped and reaped afterwards.
    assert len(started) == 1 and started[0].returncode is not None
