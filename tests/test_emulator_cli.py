"""``flightstack emulate``: argument handling and the run folder it leaves (ground truth on the floor)."""

from __future__ import annotations

import csv
import json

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
