"""MAVSDK 4.x (an independent MAVLink client) against the emulator over real loopback UDP sockets.

Skipped when the ``mavsdk`` package (test extra ``clients``) is not installed.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    ActuatorControl,
    ActuatorControlGroup,
    AttitudeRate,
    OffboardAsync,
    OffboardError,
    OffboardResult,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

from flightstack.config import load_vehicle  # noqa: E402
from flightstack.emulator.autopilot import MODE_HOLD, MODE_OFFBOARD  # noqa: E402
from flightstack.emulator.config import line_mission  # noqa: E402
from flightstack.emulator.testing import running_emulator  # noqa: E402

VEHICLE_FILE = Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml"
HOVER_PLUS_THRUST = 0.6  # collective above the vehicle's hover value (0.40): it climbs at about 4.9 m/s^2


@pytest.fixture(scope="module")
def mission():
    return line_mission(1, load_vehicle(VEHICLE_FILE))


async def _first(stream, predicate, timeout_s: float):
    """First item of an async stream for which ``predicate`` holds, or raise TimeoutError."""
    async def scan():
        async for item in stream:
            if predicate(item):
                return item
        raise AssertionError("stream ended")
    return await asyncio.wait_for(scan(), timeout_s)


async def _connect(port: int) -> tuple[Mavsdk, object]:
    drone_sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await drone_sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await drone_sdk.first_autopilot(timeout_s=8.0)
    assert system is not None, "MAVSDK did not see the emulated autopilot"
    return drone_sdk, system


async def _arm_and_start_rate_offboard(system, thrust: float):
    """Arm (and see it armed), stream a level rate setpoint first, as PX4 requires, then enter OFFBOARD."""
    tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
    await act.arm()
    assert await _first(tel.subscribe_armed(), bool, 3.0)
    await off.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, thrust))
    await off.start()
    await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 3.0)  # raises on timeout
    return tel, off


def test_mavsdk_connects_arms_and_climbs_with_rate_setpoints(mission, tmp_path):
    async def scenario(handle):
        sdk, system = await _connect(handle.api_port)
        try:
            tel, off = await _arm_and_start_rate_offboard(system, HOVER_PLUS_THRUST)
            pv = await _first(tel.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -1.0, 4.0)
            assert pv.velocity.down_m_s < -1.0  # climbing (NED: down is negative)
            await off.stop()
            await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 3.0)
        finally:
            sdk.destroy()

    with running_emulator(mission, tmp_path) as handle:
        asyncio.run(scenario(handle))
        truth = handle.emulator.physics.states[0]
    assert truth[2] > 1.0, f"ground truth altitude {truth[2]:.2f} m: the vehicle did not climb"
    assert abs(truth[0]) < 0.5 and abs(truth[1]) < 0.5  # zero rates: straight up
    assert (tmp_path / "ground_truth.csv").stat().st_size > 0
    assert (tmp_path / "vehicle0_api.tlog").stat().st_size > 0


def test_mavsdk_offboard_refused_without_a_counted_setpoint_stream(mission, tmp_path):
    """``start()`` with nothing streamed fails; a SET_ACTUATOR_CONTROL_TARGET stream (ignored by current PX4, and
    by the emulator by default) is no proof of life either, so the emulator itself refuses OFFBOARD."""

    async def scenario(handle):
        sdk, system = await _connect(handle.api_port)
        try:
            act, off = ActionAsync(system), OffboardAsync(system)
            await act.arm()
            with pytest.raises(OffboardError) as no_setpoint:
                await off.start()
            assert no_setpoint.value.result == OffboardResult.NO_SETPOINT_SET
            controls = ActuatorControl([ActuatorControlGroup([0.5, 0.5, 0.5, 0.5] + [math.nan] * 4)])
            await off.set_actuator_control(controls)
            await asyncio.sleep(0.3)
            with pytest.raises(OffboardError) as denied:
                await off.start()
            assert denied.value.result == OffboardResult.COMMAND_DENIED  # the emulator's TEMPORARILY_REJECTED
        finally:
            sdk.destroy()

    with running_emulator(mission, tmp_path) as handle:
        asyncio.run(scenario(handle))
        autopilot = handle.emulator.vehicles[0].autopilot
        assert autopilot.mode == MODE_HOLD
        assert autopilot.setpoint is None
    counters = handle.summary["vehicle_counters"]["v0"]
    assert counters["actuator_targets_ignored"] > 0
    assert handle.emulator.physics.states[0][2] == pytest.approx(0.0, abs=1e-6)  # still on the floor


def test_mavsdk_sees_the_failsafe_when_its_stream_stops(mission, tmp_path):
    async def scenario(handle):
        sdk, system = await _connect(handle.api_port)
        try:
            tel, off = await _arm_and_start_rate_offboard(system, 0.45)
            await asyncio.sleep(0.8)
            # Stop MAVSDK's 20 Hz resend loop without it commanding a mode: drop the offboard plugin.
            off.destroy()
            mode = await _first(tel.subscribe_flight_mode(), lambda m: m != FlightMode.OFFBOARD, 4.0)
            assert mode == FlightMode.HOLD
        finally:
            sdk.destroy()

    with running_emulator(mission, tmp_path) as handle:
        asyncio.run(scenario(handle))
        autopilot = handle.emulator.vehicles[0].autopilot
        assert autopilot.failsafe and autopilot.mode == MODE_HOLD and autopilot.mode != MODE_OFFBOARD
        assert autopilot.armed
