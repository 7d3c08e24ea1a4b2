"""Frame conventions: ENU/FLU inside, NED/FRD on MAVLink (flightstack.frames and what the emulator reports)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack import frames
from flightstack.comms.mavlink import MavlinkCodec, decode_mocap_pose, encode_mocap_pose
from flightstack.emulator import telemetry
from flightstack.emulator.telemetry import ImuNoise

CODEC = MavlinkCodec(1, 1)


def decoded(msg):
    """Encode and decode a message, as a client would see it."""
    return CODEC.decode(CODEC.encode(msg)).messages[0]


@pytest.mark.parametrize(("yaw_enu_deg", "yaw_ned_deg"), [(0.0, 90.0), (30.0, 60.0), (90.0, 0.0), (180.0, -90.0)])
def test_yaw_enu_to_ned_known_rotations(yaw_enu_deg, yaw_ned_deg):
    q_enu = frames.quat_from_euler(0.0, 0.0, math.radians(yaw_enu_deg))
    q_ned = frames.quat_enu_flu_to_ned_frd(q_enu)
    assert math.degrees(frames.quat_to_euler(q_ned)[2]) == pytest.approx(yaw_ned_deg, abs=1e-9)
    assert math.degrees(frames.yaw_enu_to_ned(math.radians(yaw_enu_deg))) == pytest.approx(yaw_ned_deg, abs=1e-9)


def test_vectors_and_rates():
    assert frames.enu_to_ned([1.0, 2.0, 3.0]) == pytest.approx([2.0, 1.0, -3.0])
    assert frames.ned_to_enu([2.0, 1.0, -3.0]) == pytest.approx([1.0, 2.0, 3.0])
    assert frames.flu_to_frd([0.1, 0.2, 0.3]) == pytest.approx([0.1, -0.2, -0.3])
    batch = np.arange(12.0).reshape(4, 3)
    assert frames.ned_to_enu(frames.enu_to_ned(batch)) == pytest.approx(batch)


def test_quaternion_conversion_round_trip_and_consistency():
    rng = np.random.default_rng(3)
    q = frames.quat_normalize(rng.normal(size=(50, 4)))
    back = frames.quat_ned_frd_to_enu_flu(frames.quat_enu_flu_to_ned_frd(q))
    assert back == pytest.approx(q, abs=1e-12)
    # A body vector mapped to the world agrees whichever pair of frames it goes through.
    v_flu = np.array([0.3, -1.2, 0.7])
    for qi in q[:10]:
        world_enu = frames.quat_to_rotmat(qi) @ v_flu
        world_ned = frames.quat_to_rotmat(frames.quat_enu_flu_to_ned_frd(qi)) @ frames.flu_to_frd(v_flu)
        assert world_ned == pytest.approx(frames.enu_to_ned(world_enu), abs=1e-12)


def test_roll_and_pitch_signs():
    # FLU roll +20 deg (right side down) is FRD roll +20 deg; FLU pitch +10 deg (nose down) is FRD pitch -10 deg.
    q = frames.quat_from_euler(math.radians(20.0), math.radians(10.0), 0.0)
    roll, pitch, yaw = np.degrees(frames.quat_to_euler(frames.quat_enu_flu_to_ned_frd(q)))
    assert (roll, pitch, yaw) == pytest.approx((20.0, -10.0, 90.0), abs=1e-9)


def tilted_moving_state():
    """At ENU (1, 2, 3), flying east at 1 m/s and climbing at 0.5 m/s, nose east, pitched 10 deg nose-down, rolled
    5 deg right, body rates FLU (0.1, 0.2, 0.3) rad/s."""
    state = np.zeros(13)
    state[0:3] = [1.0, 2.0, 3.0]
    state[3:6] = [1.0, 0.0, 0.5]
    state[6:10] = frames.quat_from_euler(math.radians(5.0), math.radians(10.0), 0.0)
    state[10:13] = [0.1, 0.2, 0.3]
    return state


def test_emulator_reports_a_tilted_moving_vehicle_in_ned_frd():
    state = tilted_moving_state()
    lpos = decoded(telemetry.local_position_ned_message(CODEC, 1.0, telemetry.px4_view(state)))
    assert (lpos.x, lpos.y, lpos.z) == pytest.approx((2.0, 1.0, -3.0), abs=1e-6)  # north, east, down
    assert (lpos.vx, lpos.vy, lpos.vz) == pytest.approx((0.0, 1.0, -0.5), abs=1e-6)
    att = decoded(telemetry.attitude_message(CODEC, 1.0, telemetry.px4_view(state)))
    assert np.degrees([att.roll, att.pitch, att.yaw]) == pytest.approx([5.0, -10.0, 90.0], abs=1e-4)
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == pytest.approx((0.1, -0.2, -0.3), abs=1e-6)
    attq = decoded(telemetry.attitude_quaternion_message(CODEC, 1.0, telemetry.px4_view(state)))
    q_ned = np.array([attq.q1, attq.q2, attq.q3, attq.q4])
    assert frames.quat_normalize(q_ned) == pytest.approx(frames.quat_enu_flu_to_ned_frd(state[6:10]), abs=1e-6)
    # ODOMETRY velocity is in body FRD: mostly forward (nose east, moving east), the climb shows as up (-z FRD).
    odom = decoded(telemetry.odometry_message(CODEC, 1.0, telemetry.px4_view(state)))
    assert (odom.x, odom.y, odom.z) == pytest.approx((2.0, 1.0, -3.0), abs=1e-6)
    forward_ned = frames.quat_to_rotmat(frames.quat_enu_flu_to_ned_frd(state[6:10]))[:, 0]
    assert odom.vx == pytest.approx(float(forward_ned @ np.array([0.0, 1.0, -0.5])), abs=1e-5)
    assert odom.vx == pytest.approx(math.cos(math.radians(10)) - 0.5 * math.sin(math.radians(10)), abs=1e-3)
    assert odom.vz < -0.3
    assert math.hypot(math.hypot(odom.vx, odom.vy), odom.vz) == pytest.approx(math.hypot(1.0, 0.5), abs=1e-5)


def test_imu_specific_force_frd():
    rng = np.random.default_rng(0)
    quiet = ImuNoise(0.0, 0.0, 0.0, 0.0)
    level = np.zeros(13)
    level[6] = 1.0
    imu = decoded(telemetry.highres_imu_message(CODEC, 0.5, telemetry.px4_view(level), np.zeros(3), 488.0, quiet, rng))
    assert (imu.xacc, imu.yacc, imu.zacc) == pytest.approx((0.0, 0.0, -9.81), abs=1e-5)
    # Accelerating east while nose east: the accelerometer feels it forward (+x FRD).
    east = np.array([2.0, 0.0, 0.0])
    imu = decoded(telemetry.highres_imu_message(CODEC, 0.5, telemetry.px4_view(level), east, 488.0, quiet, rng))
    assert imu.xacc == pytest.approx(2.0, abs=1e-5) and imu.yacc == pytest.approx(0.0, abs=1e-5)
    # Rolled 90 deg right (right side down): the floor-up reaction points to the body left, -y FRD.
    rolled = level.copy()
    rolled[6:10] = frames.quat_from_euler(math.radians(90.0), 0.0, 0.0)
    imu = decoded(telemetry.highres_imu_message(CODEC, 0.5, telemetry.px4_view(rolled), np.zeros(3), 488.0, quiet, rng))
    assert (imu.xacc, imu.yacc, imu.zacc) == pytest.approx((0.0, -9.81, 0.0), abs=1e-4)


def test_mocap_wire_format_is_ned_frd_and_round_trips():
    state = tilted_moving_state()
    packet = encode_mocap_pose(CODEC, 1234567, state[0:3], state[6:10])
    msg = CODEC.decode(packet).messages[0]
    assert msg.get_type() == "ATT_POS_MOCAP" and msg.time_usec == 1234567
    assert (msg.x, msg.y, msg.z) == pytest.approx((2.0, 1.0, -3.0), abs=1e-6)
    assert np.degrees(frames.quat_to_euler(np.array(msg.q))) == pytest.approx([5.0, -10.0, 90.0], abs=1e-4)
    pose = decode_mocap_pose(msg)
    assert pose.pos_enu_m == pytest.approx(state[0:3], abs=1e-6)
    assert frames.quat_normalize(pose.q_enu_flu_wxyz) == pytest.approx(frames.quat_normalize(state[6:10]), abs=1e-6)


@pytest.mark.parametrize("rotvec", [[0.0, 0.0, 0.0], [1e-14, 0.0, -1e-14], [0.3, -0.2, 0.1], [0.0, 0.0, 3.0],
                                    [2.0, 1.0, -1.5]])
def test_rotation_vector_round_trips_through_the_quaternion(rotvec):
    v = np.array(rotvec)
    q = frames.quat_from_rotvec(v)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    angle = np.linalg.norm(v)
    back = frames.quat_to_rotvec(q)
    # Beyond pi the shorter rotation comes back: the same rotation, angle 2 pi - |v| the other way.
    expected = v if angle <= math.pi else v * (1.0 - 2.0 * math.pi / angle)
    assert back == pytest.approx(expected, abs=1e-9)
    assert frames.quat_to_rotvec(-q) == pytest.approx(expected, abs=1e-9)  # q and -q: one rotation
    if angle > 1e-9:
        assert q == pytest.approx(frames.quat_from_axis_angle(v, angle), abs=1e-12)


def test_the_one_state_conversions_agree_with_the_array_ones():
    rng = np.random.default_rng(11)
    for _ in range(20):
        state = rng.standard_normal(13)
        state[6:10] /= np.linalg.norm(state[6:10])
        pos, vel, q, rates = frames.state_enu_flu_to_ned_frd(state)
        np.testing.assert_allclose(pos, frames.enu_to_ned(state[0:3]), atol=1e-15)
        np.testing.assert_allclose(vel, frames.enu_to_ned(state[3:6]), atol=1e-15)
        np.testing.assert_allclose(q, frames.quat_enu_flu_to_ned_frd(state[6:10]), atol=1e-12)
        np.testing.assert_allclose(q, frames.quat_normalize(frames.quat_multiply(
            frames.Q_NED_FROM_ENU, frames.quat_multiply(state[6:10], frames.Q_FLU_FROM_FRD))), atol=1e-12)
        np.testing.assert_allclose(rates, frames.flu_to_frd(state[10:13]), atol=1e-15)
        vec = rng.standard_normal(3)
        np.testing.assert_allclose(frames.quat_rotate_inverse(state[6:10], vec),
                                   frames.quat_to_rotmat(state[6:10]).T @ vec, atol=1e-12)
        np.testing.assert_allclose(frames.euler_of_quat(list(q)), frames.quat_to_euler(np.array(q)), atol=1e-15)


def test_one_quaternion_converts_exactly_as_a_batch_row():
    rng = np.random.default_rng(8)
    q_ned = frames.quat_normalize(rng.normal(size=(200, 4)))
    q_ned = np.vstack([q_ned, [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -0.0, 1.0]]])
    batch = frames.quat_ned_frd_to_enu_flu(q_ned)
    for row, expected in zip(q_ned, batch, strict=True):
        one = frames.quat_ned_frd_to_enu_flu(row)
        np.testing.assert_array_equal(one, expected)
        round_trip = frames.quat_enu_flu_to_ned_frd(one)  # the same rotation (q and -q alike when w = 0)
        np.testing.assert_allclose(frames.quat_to_rotmat(round_trip), frames.quat_to_rotmat(row), atol=1e-12)
