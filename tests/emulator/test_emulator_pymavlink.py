"""A plain pymavlink client (mavutil over real loopback UDP) against the emulator: identity, commands, offboard,
failsafe, the parameter protocol, message requests, vision routing, mocap and tlogs."""

from __future__ import annotations

import dataclasses
import math
import os
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported: a MAVLink 2 client, like MAVSDK

from pymavlink import mavutil

from flightstack.comms.mavlink import decode_mocap_pose, px4_custom_mode, read_tlog
from flightstack.config import load_vehicle
from flightstack.emulator.autopilot import MODE_HOLD, MODE_LAND
from flightstack.emulator.config import EmulatorConfig, line_mission
from flightstack.emulator.mocap import MocapConfig
from flightstack.emulator.testing import running_emulator

VEHICLE_FILE = Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml"
MAV = mavutil.mavlink
HOLD_MODE = px4_custom_mode(4, 3)
OFFBOARD_MODE = px4_custom_mode(6)
RATE_MASK = 128  # SET_ATTITUDE_TARGET: attitude ignored, body rates + thrust used (what MAVSDK sends)


@pytest.fixture(scope="module")
def mission():
    return line_mission(1, load_vehicle(VEHICLE_FILE))


def connect(port: int):
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245, source_component=190)
    hb = conn.wait_heartbeat(timeout=5)
    assert hb is not None, "no heartbeat from the emulator"
    return conn


def wait_for(conn, msg_type: str, predicate=lambda m: True, timeout_s: float = 3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=msg_type, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
        if msg is not None and predicate(msg):
            return msg
    return None


def command(conn, cmd: int, *params: float, target_component: int = 1, target_system: int = 1):
    """COMMAND_LONG with retransmission (confirmation counter incremented), as MAVSDK and QGC do over UDP."""
    values = [float(p) for p in params] + [math.nan] * (7 - len(params))
    attempts = 4 if target_component in (0, 1) else 2
    for confirmation in range(attempts):
        conn.mav.command_long_send(target_system, target_component, cmd, confirmation, *values)
        ack = wait_for(conn, "COMMAND_ACK", lambda m: m.command == cmd, 0.75)
        if ack is not None:
            return ack
    return None


def request(conn, msg_id: int, reply_type: str):
    """MAV_CMD_REQUEST_MESSAGE: the ACK and the requested message (PX4 sends the message, then the ACK)."""
    conn.mav.command_long_send(1, 1, MAV.MAV_CMD_REQUEST_MESSAGE, 0, float(msg_id), *[math.nan] * 6)
    ack = reply = None
    deadline = time.monotonic() + 1.5
    while time.monotonic() < deadline and ack is None:
        msg = conn.recv_match(type=["COMMAND_ACK", reply_type], blocking=True, timeout=0.2)
        if msg is None:
            continue
        if msg.get_type() == "COMMAND_ACK" and msg.command == MAV.MAV_CMD_REQUEST_MESSAGE:
            ack = msg
        elif msg.get_type() == reply_type:
            reply = msg
    return ack, reply


def stream_rates(conn, seconds: float, thrust: float, roll_rate: float = 0.0) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        conn.mav.set_attitude_target_send(0, 1, 0, RATE_MASK, [0.0, 0.0, 0.0, 0.0], roll_rate, 0.0, 0.0, thrust)
        time.sleep(0.02)


def test_heartbeat_identity_mavlink2_and_talks_first(mission, tmp_path):
    with running_emulator(mission, tmp_path) as handle:
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{handle.api_port}", source_system=245)
        hb = wait_for(conn, "HEARTBEAT", timeout_s=3.0)  # we never sent anything: the vehicle talks first
        assert hb is not None
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
        assert hb.type == MAV.MAV_TYPE_QUADROTOR and hb.autopilot == MAV.MAV_AUTOPILOT_PX4
        assert hb.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == HOLD_MODE and hb.system_status == MAV.MAV_STATE_STANDBY
        assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing
        assert mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode) == "LOITER"
        ext = wait_for(conn, "EXTENDED_SYS_STATE", timeout_s=2.0)
        assert ext.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND
        status = wait_for(conn, "SYS_STATUS", timeout_s=2.0)
        for bit in (MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO, MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
                    MAV.MAV_SYS_STATUS_SENSOR_GPS, MAV.MAV_SYS_STATUS_PREARM_CHECK):
            assert status.onboard_control_sensors_health & bit
        assert not status.onboard_control_sensors_present & MAV.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        imu = wait_for(conn, "HIGHRES_IMU", timeout_s=2.0)
        assert imu.zacc == pytest.approx(-9.81, abs=0.3)  # resting on the floor: specific force up = -z FRD
        lpos = wait_for(conn, "LOCAL_POSITION_NED", timeout_s=2.0)
        assert lpos.z == pytest.approx(0.0, abs=1e-6)


def test_commands_ack_arm_semantics_and_targets(mission, tmp_path):
    with running_emulator(mission, tmp_path) as handle:
        conn = connect(handle.api_port)
        ack = command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 2.0)
        assert ack.result == MAV.MAV_RESULT_DENIED  # param1 must round to 0 or 1
        assert command(conn, 31000, 1.0).result == MAV.MAV_RESULT_UNSUPPORTED
        assert command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_component=5) is None  # not for it
        conn.mav.command_long_send(7, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0, *[math.nan] * 6)
        assert wait_for(conn, "COMMAND_ACK", timeout_s=1.0) is None  # another system's command: silence
        ack = command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_component=0)  # broadcast component
        assert ack.result == MAV.MAV_RESULT_ACCEPTED
        assert (ack.target_system, ack.target_component) == (245, 190)  # the ACK goes back to the requester
        hb = wait_for(conn, "HEARTBEAT", lambda m: m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED, 0.5)
        assert hb is not None and hb.system_status == MAV.MAV_STATE_ACTIVE  # heartbeat sent at once on arming
        # MAVSDK's arm_force() sends param1 = 0 with 21196: on PX4 that is a forced disarm, and so here.
        ack = command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0)
        assert ack.result == MAV.MAV_RESULT_ACCEPTED
        assert not handle.emulator.vehicles[0].autopilot.armed
        # COMMAND_INT is answered too.
        conn.mav.command_int_send(1, 1, 0, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1.0, math.nan, math.nan,
                                  math.nan, 0, 0, math.nan)
        ack = wait_for(conn, "COMMAND_ACK", lambda m: m.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.5)
        assert ack.result == MAV.MAV_RESULT_ACCEPTED and handle.emulator.vehicles[0].autopilot.armed


def test_offboard_needs_a_stream_climbs_and_fails_safe(mission, tmp_path):
    with running_emulator(mission, tmp_path) as handle:
        conn = connect(handle.api_port)
        autopilot = handle.emulator.vehicles[0].autopilot
        assert command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == MAV.MAV_RESULT_ACCEPTED
        ack = command(conn, MAV.MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0)
        assert ack.result == MAV.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoint stream yet
        stream_rates(conn, 0.3, 0.1)  # setpoints act only in OFFBOARD: the vehicle must stay on the floor
        assert handle.emulator.physics.states[0][2] == pytest.approx(0.0, abs=1e-6)
        conn.set_mode("OFFBOARD")  # mavutil's own PX4 mode mapping (param1 = 29, target component 0)
        ack = wait_for(conn, "COMMAND_ACK", lambda m: m.command == MAV.MAV_CMD_DO_SET_MODE, 1.5)
        assert ack.result == MAV.MAV_RESULT_ACCEPTED
        assert wait_for(conn, "HEARTBEAT", lambda m: m.custom_mode == OFFBOARD_MODE, 1.0) is not None
        stream_rates(conn, 1.2, 0.6)
        climbed_m = handle.emulator.physics.states[0][2]
        assert climbed_m > 1.0
        lpos = wait_for(conn, "LOCAL_POSITION_NED", lambda m: m.z < -0.8, timeout_s=1.0)
        assert lpos is not None and lpos.vz < 0.0  # NED: up is negative z
        t_stop = time.monotonic()
        hb = wait_for(conn, "HEARTBEAT", lambda m: m.custom_mode != OFFBOARD_MODE, 3.0)  # stream stopped
        lost_after_s = time.monotonic() - t_stop
        assert hb is not None and hb.custom_mode == HOLD_MODE  # COM_OBL_RC_ACT = 0: hold (no RC)
        assert hb.system_status == MAV.MAV_STATE_CRITICAL  # armed in failsafe
        assert 0.8 < lost_after_s < 1.6  # COM_OF_LOSS_T = 1 s
        assert autopilot.mode == MODE_HOLD and autopilot.failsafe


def test_parameter_protocol_bytewise_and_effect(mission, tmp_path):
    with running_emulator(mission, tmp_path) as handle:
        conn = connect(handle.api_port)
        conn.mav.param_request_list_send(1, 1)
        values = {}
        count = None
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and (count is None or len(values) < count):
            msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if msg is not None:
                count = msg.param_count
                values[msg.param_index] = msg
        assert count == len(handle.emulator.vehicles[0].params) and sorted(values) == list(range(count))
        by_name = {m.param_id: m for m in values.values()}
        for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "THR_MDL_FAC", "MAV_SYS_ID", "MC_ROLLRATE_P"):
            assert name in by_name
        sys_id = by_name["MAV_SYS_ID"]
        assert sys_id.param_type == MAV.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", sys_id.param_value))[0] == 1  # byte-wise, not a cast
        assert by_name["THR_MDL_FAC"].param_value == pytest.approx(0.3)
        conn.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
        msg = wait_for(conn, "PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T", 1.0)
        assert msg.param_value == pytest.approx(1.0)
        conn.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
        error = wait_for(conn, "PARAM_ERROR", timeout_s=1.0)
        assert error is not None and error.error == MAV.MAV_PARAM_ERROR_DOES_NOT_EXIST
        land = struct.unpack("<f", struct.pack("<i", 4))[0]
        conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", land, MAV.MAV_PARAM_TYPE_INT32)
        echo = wait_for(conn, "PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT", 1.0)
        assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 4
        conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.5, MAV.MAV_PARAM_TYPE_REAL32)
        assert wait_for(conn, "PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T", 1.0).param_value == 0.5
        conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 1000.0, MAV.MAV_PARAM_TYPE_REAL32)  # out of range
        assert wait_for(conn, "PARAM_ERROR", timeout_s=1.0).error == MAV.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
        # The new loss action and timeout take effect: offboard, stop the stream, the vehicle lands.
        command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        stream_rates(conn, 0.2, 0.55)
        assert command(conn, MAV.MAV_CMD_DO_SET_MODE, 1.0, 6.0).result == MAV.MAV_RESULT_ACCEPTED
        stream_rates(conn, 0.6, 0.55)
        t_stop = time.monotonic()
        hb = wait_for(conn, "HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 6), 2.0)
        assert hb is not None and time.monotonic() - t_stop < 1.0  # land after 0.5 s, not 1 s
        assert handle.emulator.vehicles[0].autopilot.mode == MODE_LAND


def test_request_message_and_message_interval(mission, tmp_path):
    with running_emulator(mission, tmp_path) as handle:
        conn = connect(handle.api_port)
        ack, version = request(conn, MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION, "AUTOPILOT_VERSION")
        assert ack.result == MAV.MAV_RESULT_ACCEPTED
        assert version.capabilities & MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        assert version.capabilities & MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        ack, home = request(conn, MAV.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION")
        assert ack.result == MAV.MAV_RESULT_ACCEPTED
        assert (home.x, home.y, home.z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
        assert request(conn, 9999, "HEARTBEAT")[0].result == MAV.MAV_RESULT_DENIED
        ack = command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_ATTITUDE, 1e5)  # 10 Hz
        assert ack.result == MAV.MAV_RESULT_ACCEPTED
        time.sleep(0.2)
        while conn.recv_match(blocking=False) is not None:
            pass
        start = time.monotonic()
        n = 0
        while time.monotonic() - start < 1.0:
            if conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.1) is not None:
                n += 1
        assert 7 <= n <= 13  # default onboard rate is 100 Hz
        conn.mav.timesync_send(0, 123456789)
        ts = wait_for(conn, "TIMESYNC", lambda m: m.ts1 == 123456789 and m.tc1 != 0, 1.0)
        assert ts is not None


def test_vision_routing_like_ekf2(tmp_path):
    """With --require-vision the vehicle arms only while fused vision arrives; ATT_POS_MOCAP, MOCAP-typed
    ODOMETRY, an unsupported frame and ENU positions sent as NED are not fused."""
    base = line_mission(1, load_vehicle(VEHICLE_FILE))
    entry = dataclasses.replace(base.vehicles[0], start_m=(1.0, 0.0, 0.0))  # ENU x = 1 m: NED north 0, east 1
    mission = dataclasses.replace(base, vehicles=(entry,))
    true_ned = (0.0, 1.0, 0.0)
    config = EmulatorConfig(require_vision=True)
    nan_cov = [math.nan] + [0.0] * 20
    with running_emulator(mission, tmp_path, config) as handle:
        conn = connect(handle.api_port)
        vision = handle.emulator.vehicles[0].autopilot.vision
        assert command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == MAV.MAV_RESULT_TEMPORARILY_REJECTED

        def send_for(seconds, send):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                send(int(time.monotonic() * 1e6))
                time.sleep(0.02)

        send_for(0.3, lambda t: conn.mav.att_pos_mocap_send(t, [1, 0, 0, 0], *true_ned))
        send_for(0.3, lambda t: conn.mav.odometry_send(t, MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_BODY_FRD, *true_ned,
                                                       [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, nan_cov, nan_cov, 0,
                                                       MAV.MAV_ESTIMATOR_TYPE_MOCAP))
        send_for(0.3, lambda t: conn.mav.odometry_send(t, MAV.MAV_FRAME_BODY_FRD, MAV.MAV_FRAME_BODY_FRD, *true_ned,
                                                       [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, nan_cov, nan_cov, 0,
                                                       MAV.MAV_ESTIMATOR_TYPE_VISION))
        send_for(0.3, lambda t: conn.mav.vision_position_estimate_send(t, 1.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2))
        assert vision.fused == 0
        assert vision.rejected["mocap_topic"] > 0 and vision.rejected["frame"] > 0
        assert vision.rejected["innovation"] > 0  # the ENU position sent as NED
        assert command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == MAV.MAV_RESULT_TEMPORARILY_REJECTED
        # The right frame: NED position, heading north-east-down (ENU yaw 0 = east = NED yaw 90 deg).
        send_for(0.3, lambda t: conn.mav.vision_position_estimate_send(t, *true_ned, 0.0, 0.0, math.pi / 2))
        assert vision.fused > 0
        status = wait_for(conn, "SYS_STATUS", lambda m: m.onboard_control_sensors_health
                          & MAV.MAV_SYS_STATUS_SENSOR_VISION_POSITION, 1.0)
        assert status is not None
        assert command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == MAV.MAV_RESULT_ACCEPTED
        send_for(0.2, lambda t: conn.mav.odometry_send(t, MAV.MAV_FRAME_LOCAL_FRD, MAV.MAV_FRAME_BODY_FRD, *true_ned,
                                                       [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], 0, 0, 0, 0, 0, 0,
                                                       nan_cov, nan_cov, 0, MAV.MAV_ESTIMATOR_TYPE_VISION))
        assert vision.rejected["estimator_type"] == 0 and vision.fused > 15


def test_mocap_stream_and_tlogs(mission, tmp_path):
    config = EmulatorConfig(mocap=MocapConfig(rate_hz=50.0, latency_s=0.01, pos_noise_m=0.001, dropout=0.2))
    with running_emulator(mission, tmp_path, config, mocap=True) as handle:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", handle.mocap_port))
        sock.settimeout(0.5)
        codec_conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{handle.api_port}")
        poses = []
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            try:
                data = sock.recv(65535)
            except TimeoutError:
                continue
            for msg in codec_conn.mav.parse_buffer(data) or []:
                pose = decode_mocap_pose(msg)
                if pose is not None:
                    poses.append((time.time(), pose))
        sock.close()
        epoch_us = handle.emulator.epoch_us
    assert 25 <= len(poses) <= 48  # 50 Hz with 20 % dropouts over 1 s
    truth = np.array([0.0, 0.0, 0.0])
    for wall, pose in poses:
        assert np.linalg.norm(pose.pos_enu_m - truth) < 0.01
        assert pose.q_enu_flu_wxyz == pytest.approx([1, 0, 0, 0], abs=0.02)
        assert abs(pose.time_usec / 1e6 - wall) < 0.2  # capture time on the mocap clock (Unix-based)
    assert pose.time_usec > epoch_us
    assert handle.summary["vehicle_counters"]["v0"].get("rx_bad", 0) == 0
    logged = read_tlog(tmp_path / "vehicle0_api.tlog")
    assert any(msg.get_type() == "HEARTBEAT" for _, msg in logged)
    assert all(t > 1.6e15 for t, _ in logged)  # Unix microseconds
    mocap_logged = read_tlog(tmp_path / "vehicle0_mocap.tlog")
    assert len(mocap_logged) >= len(poses)
