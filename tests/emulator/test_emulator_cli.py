"""``flightstack emulate``: argument handling and the run folder it leaves (ground truth on the floor)."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time

from flightstack.cli import main
from flightstack.emulator.testing import free_udp_port


def test_emulate_count_runs_and_writes_ground_truth(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["emulate", "--count", "2", "--duration", "0.5", "--api-port", str(free_udp_port()),
                 "--gcs-port", str(free_udp_port()), "--api-local-port", "0", "--gcs-local-port", "0",
                 "--mocap-port", "0", "--out", str(out)])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["vehicles"] == 2 and printed["collisions"] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_time_s"] >= 0.5 and summary["loop"]["achieved_rate_hz"] > 0
    assert [p["system_id"] for p in summary["ports"]] == [1, 2]
    with (out / "ground_truth.csv").open() as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) >= 40
    last = rows[-1]
    # Two vehicles 1.5 m apart on a line, resting on the floor, disarmed.
    assert float(last["v1_pos_x_m"]) - float(last["v0_pos_x_m"]) == 1.5
    assert float(last["v0_pos_z_m"]) == 0.0 and float(last["v1_pos_z_m"]) == 0.0
    assert float(last["v0_armed"]) == 0.0 and float(last["v0_landed"]) == 1.0
    assert (out / "vehicle1_api.tlog").exists() and (out / "distances.csv").exists()


def test_emulate_needs_exactly_one_of_mission_and_count(tmp_path, capsys):
    assert main(["emulate"]) == 2
    assert "MISSION" in capsys.readouterr().err


def test_emulate_stops_on_sigint_even_when_started_with_sigint_ignored(tmp_path):
    """A non-interactive shell starts background jobs with SIGINT ignored; Ctrl-C (or ``flightstack fly``'s SIGINT)
    must still stop the emulator and leave its run folder written."""
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "flightstack", "emulate", "--count", "1", "--api-port", str(free_udp_port()),
            "--gcs-port", str(free_udp_port()), "--api-local-port", "0", "--gcs-local-port", "0", "--mocap-port", "0",
            "--out", str(out)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 60.0
        while not (out / "vehicle0_api.tlog").exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == 0, proc.stderr.read().decode() if proc.stderr else ""
    assert json.loads((out / "summary.json").read_text())["vehicles"] == 1
