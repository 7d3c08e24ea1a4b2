"""MAVProxy, the ground station and MAVLink router of many labs, against the emulator over real UDP (extra
``clients``): it finds the vehicle, reads its mode and fetches its whole parameter table."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from flightstack.config import load_vehicle
from flightstack.emulator.config import EmulatorConfig, line_mission
from flightstack.emulator.emulator import Emulator
from flightstack.emulator.testing import free_udp_port

pytest.importorskip("MAVProxy")

HOST = "127.0.0.1"
VEHICLE = load_vehicle(Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml")


def _mavproxy() -> list[str]:
    script = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
    return [sys.executable, script]


def test_mavproxy_finds_the_vehicle_and_fetches_every_parameter(tmp_path):
    gcs = free_udp_port(HOST)
    cfg = EmulatorConfig(host=HOST, api_remote_base_port=free_udp_port(HOST), gcs_remote_port=gcs,
                         api_local_base_port=0, gcs_local_base_port=0, mocap_base_port=0, tlogs=False)
    emulator = Emulator(line_mission(1, VEHICLE), cfg, run_dir=tmp_path / "emu")
    emulator.start()
    lines: list[str] = []
    expected = len(emulator.vehicles[0].params)
    try:
        with subprocess.Popen([*_mavproxy(), f"--master=udpin:{HOST}:{gcs}", "--non-interactive"], cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                              text=True) as proc:
            watchdog = threading.Timer(60.0, proc.kill)  # never hang on a MAVProxy that says nothing more
            watchdog.start()
            assert proc.stdout is not None
            for line in proc.stdout:
                lines.append(line.rstrip())
                if line.startswith("Received ") and "parameters" in line:
                    break
            watchdog.cancel()
            proc.terminate()
    finally:
        emulator.stop()
    text = "\n".join(lines)
    assert "Detected vehicle 1:1" in text and "LOITER" in text, text  # PX4's hold mode, read from the heartbeat
    assert f"Received {expected} parameters" in text, text
    saved = dict(line.split()[:2] for line in (tmp_path / "mav.parm").read_text().splitlines() if line.strip())
    assert float(saved["MAV_SYS_ID"]) == 1.0 and len(saved) == expected
