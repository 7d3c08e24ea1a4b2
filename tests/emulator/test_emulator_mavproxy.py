"""MAVProxy, the ground station and MAVLink router of many labs, against the emulator over real UDP (extra
``clients``): it finds the vehicle, reads its mode, fetches its whole parameter table, is refused OFFBOARD without
a setpoint stream, arms, switches modes and disarms, each typed on its command line as an operator would."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import pytest

from flightstack.comms.mavlink import PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD
from flightstack.config import load_vehicle
from flightstack.emulator.autopilot import MODE_NAMES
from flightstack.emulator.config import EmulatorConfig, line_mission
from flightstack.emulator.emulator import Emulator
from flightstack.emulator.testing import free_udp_port

pytest.importorskip("MAVProxy")

HOST = "127.0.0.1"
VEHICLE = load_vehicle(Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml")


def _mavproxy() -> list[str]:
    script = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
    return [sys.executable, script]


def _said(text: str) -> Callable[[str], bool]:
    """Whether a console line is ``text`` (after the mode prompt, ``LOITER> ``, that MAVProxy may put before it)."""
    return lambda line: line.rstrip().rsplit("> ", 1)[-1] == text


class _Console:
    """A MAVProxy process on the emulator's ground-station port, read line by line; never waits past its deadline."""

    def __init__(self, proc: subprocess.Popen[str], deadline_s: float) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._watchdog = threading.Timer(deadline_s, proc.kill)  # a MAVProxy that says nothing more is killed
        self._watchdog.start()

    def type(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def until(self, done: Callable[[str], bool]) -> str:
        """Read until a line satisfies ``done``; that line (the test fails with the whole output if none does)."""
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            if done(line):
                return line
        raise AssertionError("MAVProxy ended before the expected line:\n" + "\n".join(self.lines))

    def close(self) -> None:
        self._watchdog.cancel()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:  # its input thread may hold on: the process goes anyway
            self.proc.kill()
            self.proc.wait(timeout=5.0)


def test_mavproxy_connects_fetches_parameters_is_refused_offboard_arms_and_switches_modes(tmp_path):
    gcs = free_udp_port(HOST)
    cfg = EmulatorConfig(host=HOST, api_remote_base_port=free_udp_port(HOST), gcs_remote_port=gcs,
                         api_local_base_port=0, gcs_local_base_port=0, mocap_base_port=0, tlogs=False)
    emulator = Emulator(line_mission(1, VEHICLE), cfg, run_dir=tmp_path / "emu")
    emulator.start()
    expected = len(emulator.vehicles[0].params)
    autopilot = emulator.vehicles[0].autopilot
    try:
        proc = subprocess.Popen([*_mavproxy(), f"--master=udpin:{HOST}:{gcs}"], cwd=tmp_path, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.PIPE,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})  # each line as it is written
        console = _Console(proc, deadline_s=90.0)
        try:
            console.until(lambda line: "Detected vehicle 1:1" in line)
            console.until(_said("Mode LOITER"))  # PX4's hold mode, read from the heartbeat
            console.until(lambda line: line.startswith("Received ") and "parameters" in line)
            # PX4 modes as MAVProxy's COMMAND_LONG: DO_SET_MODE, custom mode flag, main mode, sub mode (MAVProxy's
            # `mode NAME` hands pymavlink's PX4 mode tuple to a float field and fails with these versions).
            console.type(f"long DO_SET_MODE 1 {PX4_MAIN_OFFBOARD}")  # no setpoint stream: PX4 refuses, says why
            refusal = console.until(lambda line: "COMMAND_ACK: DO_SET_MODE" in line)
            assert "TEMPORARILY_REJECTED" in refusal, refusal
            console.until(lambda line: "Offboard denied" in line)
            console.type("arm throttle")
            console.until(_said("ARMED"))
            armed_on_the_ground = autopilot.armed
            console.type(f"long DO_SET_MODE 1 {PX4_MAIN_AUTO} {PX4_AUTO_LAND}")
            assert "ACCEPTED" in console.until(lambda line: "COMMAND_ACK: DO_SET_MODE" in line)
            console.until(_said("Mode LAND"))
            console.until(_said("DISARMED"))  # on the ground already
            console.type(f"long DO_SET_MODE 1 {PX4_MAIN_AUTO} {PX4_AUTO_LOITER}")
            console.until(_said("Mode LOITER"))
        finally:
            console.close()
    finally:
        emulator.stop()
    text = "\n".join(console.lines)
    assert f"Received {expected} parameters" in text, text
    assert armed_on_the_ground and not autopilot.armed and MODE_NAMES[autopilot.mode] == "AUTO.LOITER"
    saved = dict(line.split()[:2] for line in (tmp_path / "mav.parm").read_text().splitlines() if line.strip())
    assert float(saved["MAV_SYS_ID"]) == 1.0 and len(saved) == expected
