"""The PX4 bridge: setpoint conversions (by hand and through the emulated autopilot), vision forwarding, and the
offboard state machine against the emulator over real loopback UDP."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import pytest

from flightstack import frames
from flightstack.bridge.offboard import OffboardConfig, OffboardStateMachine
from flightstack.bridge.px4 import Px4Link
from flightstack.bridge.setpoints import (
    RATE_TYPE_MASK,
    SetpointConverter,
    actuator_message,
    attitude_rate_message,
    body_rates_frd,
    setpoint_thrusts,
    vision_odometry_message,
)
from flightstack.comms.mavlink import MavlinkCodec, MavlinkLink, UdpEndpoint, mav, px4_custom_mode
from flightstack.config import load_vehicle
from flightstack.emulator.autopilot import KIND_ACTUATOR, KIND_BODY_RATE, MODE_OFFBOARD, Autopilot, Setpoint
from flightstack.emulator.config import EmulatorConfig, line_mission
from flightstack.emulator.params import ParameterStore, default_param_specs
from flightstack.emulator.testing import running_emulator
from flightstack.model.quadrotor import hover_state

VEHICLE_FILE = Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml"
T_MAX = 6.13


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle(VEHICLE_FILE)


# ---------------------------------------------------------------------------------------------------------------
# Conversions by hand


def test_collective_is_linear_when_the_curve_parameter_matches(vehicle):
    conv = SetpointConverter(vehicle, vehicle.thrust_model_factor)
    assert conv.collective([2.0, 2.0, 2.0, 2.0]) == pytest.approx(2.0 / T_MAX, abs=1e-12)
    # The collective is the share of the mean thrust, whatever the split between motors.
    assert conv.collective([1.0, 3.0, 2.5, 1.5]) == pytest.approx(2.0 / T_MAX, abs=1e-12)
    assert conv.collective([0.0] * 4) == 0.0
    assert conv.collective([T_MAX] * 4) == pytest.approx(1.0)


def test_collective_compensates_a_mismatched_thr_mdl_fac(vehicle):
    # PX4 with THR_MDL_FAC = 0 passes the relative thrust straight to the ESC (x = rel); the real propulsion has
    # f = 0.3: thrust = T_max (0.3 x^2 + 0.7 x). For 2 N: 0.3 x^2 + 0.7 x = 2 / 6.13, solved by hand:
    rel = 2.0 / T_MAX
    x = (-0.7 + math.sqrt(0.49 + 4 * 0.3 * rel)) / (2 * 0.3)
    conv = SetpointConverter(vehicle, 0.0)
    assert conv.collective([2.0] * 4) == pytest.approx(x, abs=1e-12)
    assert x > rel  # a linear-curve autopilot must be asked for more to get the same thrust from a quadratic prop


def test_collective_of_any_thrusts_is_the_motor_command_of_their_mean(vehicle):
    # The collective is computed in plain floats; the per-motor commands in arrays: both ways agree exactly,
    # with a NaN thrust as 0 N and thrusts outside the motors' range clipped.
    rng = np.random.default_rng(6)
    for factor in (0.0, vehicle.thrust_model_factor, 1.0):
        conv = SetpointConverter(vehicle, factor)
        for thrusts in [*rng.uniform(-1.0, 1.5 * T_MAX, size=(200, 4)), [math.nan, 1.0, 2.0, 3.0], [math.inf] * 4]:
            with np.errstate(over="ignore"):  # four of the largest finite thrusts sum to inf
                mean_n = float(np.mean(np.nan_to_num(np.asarray(thrusts, dtype=float), nan=0.0)))
            assert conv.collective(thrusts) == float(conv.motor_commands([mean_n] * 4)[0])
            assert 0.0 <= conv.collective(thrusts) <= 1.0


def test_motor_commands_keep_px4_motor_order(vehicle):
    conv = SetpointConverter(vehicle, vehicle.thrust_model_factor)
    thrusts = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(conv.motor_commands(thrusts), thrusts / T_MAX, atol=1e-12)
    np.testing.assert_allclose(conv.motor_commands([-1.0, 9.0, np.nan, 0.0]), [0.0, 1.0, 0.0, 0.0])


def test_body_rates_interpolate_the_plan_and_convert_flu_to_frd():
    plan = np.zeros((11, 13))
    plan[0, 10:13] = [0.1, 0.2, 0.3]
    plan[1, 10:13] = [0.5, 0.6, 0.7]
    # 0.025 s into a 0.1 s interval: a quarter of the way; FRD = (p, -q, -r).
    np.testing.assert_allclose(body_rates_frd(plan, 0.1, 0.025), [0.2, -0.3, -0.4], atol=1e-12)
    np.testing.assert_allclose(body_rates_frd(plan, 0.1, 0.0), [0.1, -0.2, -0.3], atol=1e-12)
    np.testing.assert_allclose(body_rates_frd(plan, 0.1, 1.0), [0.5, -0.6, -0.7], atol=1e-12)


def test_setpoint_messages_round_trip(vehicle):
    codec = MavlinkCodec(1, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    rx = MavlinkCodec(1, 1)
    packet = codec.encode(attitude_rate_message(codec, time_boot_ms=1234, target_system=1,
                                                rates_frd_rad_s=[0.1, -0.2, 0.3], thrust=0.4))
    (msg,) = rx.decode(packet).messages
    assert msg.get_type() == "SET_ATTITUDE_TARGET"
    assert msg.type_mask == RATE_TYPE_MASK == 128
    assert (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate) == pytest.approx((0.1, -0.2, 0.3))
    assert msg.thrust == pytest.approx(0.4)
    packet = codec.encode(actuator_message(codec, time_usec=5, target_system=1, motor_commands=[0.1, 0.2, 0.3, 0.4]))
    (msg,) = rx.decode(packet).messages
    assert msg.group_mlx == 0
    np.testing.assert_allclose(msg.controls, [0.1, 0.2, 0.3, 0.4, 0, 0, 0, 0], atol=1e-7)


def test_vision_odometry_is_ned_frd_with_a_vision_estimator_type():
    codec = MavlinkCodec(1, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    q_enu = frames.quat_from_euler(0.0, 0.0, math.radians(30.0))
    packet = codec.encode(vision_odometry_message(codec, time_usec=10, pos_enu_m=[1.0, 2.0, 3.0], q_enu_flu_wxyz=q_enu,
                                                  pos_std_m=0.01, angle_std_rad=0.02))
    (msg,) = MavlinkCodec(1, 1).decode(packet).messages
    assert msg.estimator_type == mav.MAV_ESTIMATOR_TYPE_VISION
    assert msg.frame_id == mav.MAV_FRAME_LOCAL_NED and msg.child_frame_id == mav.MAV_FRAME_BODY_FRD
    assert (msg.x, msg.y, msg.z) == pytest.approx((2.0, 1.0, -3.0))
    assert frames.quat_to_euler(np.array(msg.q))[2] == pytest.approx(math.radians(60.0), abs=1e-6)
    assert msg.pose_covariance[0] == pytest.approx(1e-4) and msg.pose_covariance[15] == pytest.approx(4e-4)


# ---------------------------------------------------------------------------------------------------------------
# Conversions through the emulated autopilot (no sockets): the thrusts PX4 produces are the thrusts asked for


def _autopilot(vehicle, thr_mdl_fac: float, setpoint: Setpoint, legacy_actuator: bool = False) -> Autopilot:
    """An emulated autopilot armed in OFFBOARD (through its own checks) with ``setpoint`` streaming."""
    params = ParameterStore(default_param_specs(system_id=1, thrust_model_factor=vehicle.thrust_model_factor,
                                                hover_thrust=0.4, legacy_actuator=legacy_actuator))
    params.set("THR_MDL_FAC", thr_mdl_fac)
    state = hover_state([0.0, 0.0, 1.0], 0.0)
    ap = Autopilot(vehicle, params, home_enu_m=state[0:3], home_yaw_rad=0.0, plant_dt_s=0.001)
    ap.state = state
    ap.set_setpoint(setpoint)
    assert ap.request_mode(6, 0, 0.0) == mav.MAV_RESULT_ACCEPTED
    assert ap.arm_disarm(1.0, 0.0, 0.0) == mav.MAV_RESULT_ACCEPTED
    assert ap.mode == MODE_OFFBOARD
    return ap


@pytest.mark.parametrize("thr_mdl_fac", [0.3, 0.0, 0.6])
def test_rate_setpoint_gives_the_commanded_total_thrust(vehicle, thr_mdl_fac):
    conv = SetpointConverter(vehicle, thr_mdl_fac)
    thrusts = np.array([2.2, 2.6, 2.4, 2.4])
    ap = _autopilot(vehicle, thr_mdl_fac, Setpoint(KIND_BODY_RATE, 0.0, rates_frd=np.zeros(3),
                                                   thrust=conv.collective(thrusts)))
    motor = ap.step(0.0, hover_state([0.0, 0.0, 1.0], 0.0), on_ground=False)
    assert float(np.sum(motor)) == pytest.approx(float(np.sum(thrusts)), rel=1e-6)


@pytest.mark.parametrize("thr_mdl_fac", [0.3, 0.0])
def test_actuator_setpoint_gives_each_motor_its_thrust(vehicle, thr_mdl_fac):
    conv = SetpointConverter(vehicle, thr_mdl_fac)
    thrusts = np.array([1.5, 2.5, 3.5, 4.5])
    ap = _autopilot(vehicle, thr_mdl_fac, Setpoint(KIND_ACTUATOR, 0.0, rel_thrust=conv.motor_commands(thrusts)),
                    legacy_actuator=True)
    motor = ap.step(0.0, hover_state([0.0, 0.0, 1.0], 0.0), on_ground=False)
    np.testing.assert_allclose(motor, thrusts, rtol=1e-9)


# ---------------------------------------------------------------------------------------------------------------
# Over real UDP against the emulator


class _Companion:
    """Px4Link + OffboardStateMachine on a real socket, stepped by the test."""

    def __init__(self, port: int, config: OffboardConfig | None = None) -> None:
        codec = MavlinkCodec(1, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.px4 = Px4Link(MavlinkLink(f"udpin:127.0.0.1:{port}", codec), target_system=1)
        self.sm = OffboardStateMachine(self.px4, config or OffboardConfig(stream_before_offboard_s=0.3,
                                                                          retry_interval_s=0.3))
        self.thrust = 0.0

    def step(self, *, ready: bool = True) -> None:
        now = time.time()
        self.px4.poll(now)
        self.px4.tick(now)
        self.sm.update(now, ready=ready)
        if self.sm.streaming:
            self.px4.send(attitude_rate_message(self.px4.codec, time_boot_ms=self.px4.time_boot_ms(now),
                                                target_system=1, rates_frd_rad_s=np.zeros(3), thrust=self.thrust))

    def run_until(self, predicate, timeout_s: float = 8.0, **kw) -> bool:
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            self.step(**kw)
            if predicate():
                return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        self.px4.close()


@pytest.fixture
def mission(vehicle):
    return line_mission(1, vehicle)


def _gcs_command(port: int, emulator, command: int, *params: float) -> None:
    """A ground station's COMMAND_LONG on the vehicle's GCS link (another client than the companion)."""
    gcs = UdpEndpoint("127.0.0.1", 0)
    codec = MavlinkCodec(245, 190)
    values = [float(p) for p in params] + [math.nan] * (7 - len(params))
    address = emulator.vehicles[0].links[1].endpoint.address
    for attempt in range(3):
        gcs.send(codec.encode(codec.mav.command_long_encode(1, 1, command, attempt, *values)), address)
        time.sleep(0.05)
    gcs.close()


def test_state_machine_streams_enters_offboard_arms_and_lands(mission, tmp_path):
    with running_emulator(mission, tmp_path) as emu:
        comp = _Companion(emu.api_port)
        try:
            assert comp.run_until(lambda: comp.sm.state == "preflight", ready=False)
            assert comp.px4.status.system_id == 1
            # Not ready (e.g. no state estimate yet): it waits and streams nothing.
            comp.run_until(lambda: False, timeout_s=0.3, ready=False)
            assert comp.sm.state == "preflight" and not comp.sm.streaming
            comp.thrust = 0.0
            assert comp.run_until(lambda: comp.sm.flying)
            states = [b for _, _, b in comp.sm.transitions]
            assert states[:5] == ["preflight", "streaming", "offboard", "arming", "flying"]
            assert comp.px4.status.armed and comp.px4.in_mode(6)
            comp.thrust = 0.6  # climb a little, then hand over to PX4's land mode
            comp.run_until(lambda: False, timeout_s=1.0)
            comp.sm.request_land(time.time())
            assert comp.run_until(lambda: comp.sm.final, timeout_s=20.0)
            assert comp.sm.state == "landed" and not comp.px4.status.armed
        finally:
            comp.close()


def test_a_mode_change_by_someone_else_releases_the_vehicle(mission, tmp_path):
    with running_emulator(mission, tmp_path) as emu:
        comp = _Companion(emu.api_port)
        try:
            comp.thrust = 0.55
            assert comp.run_until(lambda: comp.sm.flying)
            comp.run_until(lambda: False, timeout_s=0.8)
            _gcs_command(emu.gcs_port, emu.emulator, mav.MAV_CMD_DO_SET_MODE, 1, 4, 3)  # a pilot selects Hold
            assert comp.run_until(lambda: comp.sm.state == "released", timeout_s=5.0)
            assert not comp.sm.streaming
            assert "left OFFBOARD" in comp.sm.reason
            # Released means released: the machine never asks for OFFBOARD again.
            comp.run_until(lambda: False, timeout_s=1.5)
            assert comp.sm.state == "released"
            assert emu.emulator.vehicles[0].autopilot.mode != MODE_OFFBOARD
        finally:
            comp.close()


def test_offboard_is_aborted_after_repeated_refusals(mission, tmp_path):
    # COM_OF_LOSS_T = 0: PX4 never sees a live stream, so it refuses OFFBOARD every time.
    cfg = EmulatorConfig(param_overrides={"COM_OF_LOSS_T": 0.0})
    with running_emulator(mission, tmp_path, cfg) as emu:
        comp = _Companion(emu.api_port, OffboardConfig(stream_before_offboard_s=0.2, retry_interval_s=0.2,
                                                       attempts=3))
        try:
            assert comp.run_until(lambda: comp.sm.final, timeout_s=10.0)
            assert comp.sm.state == "aborted" and "refused" in comp.sm.reason
            assert not emu.emulator.vehicles[0].autopilot.armed
        finally:
            comp.close()


def test_link_loss_is_noticed(mission, tmp_path):
    with running_emulator(mission, tmp_path) as emu:
        comp = _Companion(emu.api_port, OffboardConfig(heartbeat_timeout_s=1.5, link_lost_exit_s=1.0))
        try:
            assert comp.run_until(lambda: comp.sm.state == "preflight", ready=False)
        finally:
            emu.emulator.stop()
        try:
            assert comp.run_until(lambda: comp.sm.final, timeout_s=8.0, ready=False)
            assert comp.sm.state == "link_lost_final"
        finally:
            comp.close()


def test_forwarded_vision_is_fused_by_the_emulated_ekf2(mission, tmp_path):
    cfg = dataclasses.replace(EmulatorConfig(), require_vision=True)
    with running_emulator(mission, tmp_path, cfg) as emu:
        ap = emu.emulator.vehicles[0].autopilot
        comp = _Companion(emu.api_port)
        try:
            assert comp.run_until(lambda: comp.px4.status.system_id is not None, ready=False)
            assert not ap.position_valid(emu.emulator.time_s)
            for _ in range(30):
                truth = emu.emulator.physics.states[0]
                comp.px4.send(vision_odometry_message(comp.px4.codec, time_usec=int(time.time() * 1e6),
                                                      pos_enu_m=truth[0:3], q_enu_flu_wxyz=truth[6:10],
                                                      pos_std_m=0.005, angle_std_rad=0.01))
                comp.step(ready=False)
                time.sleep(0.02)
            assert ap.vision.fused >= 25
            assert ap.position_valid(emu.emulator.time_s)
            # The same pose sent as ENU numbers in a NED frame fails the innovation gate, as on PX4.
            before = ap.vision.rejected["innovation"]
            wrong = vision_odometry_message(comp.px4.codec, time_usec=1, pos_enu_m=[3.0, -5.0, 1.0],
                                            q_enu_flu_wxyz=[1, 0, 0, 0], pos_std_m=0.005, angle_std_rad=0.01)
            comp.px4.send(wrong)
            comp.run_until(lambda: ap.vision.rejected["innovation"] > before, timeout_s=2.0, ready=False)
            assert ap.vision.rejected["innovation"] > before
        finally:
            comp.close()


def test_px4_link_never_sends_a_forced_disarm(mission, tmp_path):
    codec = MavlinkCodec(1, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    link = Px4Link(MavlinkLink("udpout:127.0.0.1:9", codec), target_system=1)
    link.status.system_id = 1
    with pytest.raises(ValueError, match="forced disarm"):
        link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0.0, 21196.0, 0, 0, 0, 0, 0], time.time())
    link.close()
    assert px4_custom_mode(6) == 393216


# ---------------------------------------------------------------------------------------------------------------
# Closed loop without sockets: NMPC -> rate setpoint -> emulated PX4 rate loop -> plant


def _fly_through_rate_loop(vehicle, lookahead_s: float, delay_ticks: int) -> tuple[float, float]:
    """Mean and max tracking error (m) of one back-and-forth leg pair flown through PX4's rate loop."""
    from flightstack.config import mission_from_dict
    from flightstack.control.reference import MinimumJerkReference
    from flightstack.mission import make_controller
    from flightstack.model.quadrotor import QuadrotorPlant

    mission = mission_from_dict({
        "name": "rate_loop", "duration_s": 20, "vehicle_file": str(VEHICLE_FILE),
        "arena": {"min_m": [-5, -5, 0], "max_m": [5, 5, 4]},
        "vehicles": [{"id": 0, "start_m": [-1.5, 0.0, 1.2], "goal_m": [1.5, 0.0, 1.2]}]})
    entry = mission.vehicles[0]
    nmpc = make_controller(entry, mission)
    state = hover_state(entry.start_m, 0.0)
    plant = QuadrotorPlant(vehicle, state[None, :])
    conv = SetpointConverter(vehicle, vehicle.thrust_model_factor)
    ap = _autopilot(vehicle, vehicle.thrust_model_factor,
                    Setpoint(KIND_BODY_RATE, 0.0, rates_frd=np.zeros(3), thrust=conv.collective([2.45] * 4)))
    ap.has_taken_off = True
    ref = MinimumJerkReference(entry.start_m, entry.goal_m, peak_speed_m_s=1.0, a_max_m_s2=2.0, legs=2,
                               hover_s=1.0, start_time_s=0.5)
    measured = [state.copy()] * (delay_ticks + 1)
    errors = []
    for k in range(int((ref.end_time_s + 1.0) * 100)):
        t = k * 0.01
        out = nmpc.step(t, measured[0], ref, [])
        ap.set_setpoint(Setpoint(KIND_BODY_RATE, t, rates_frd=body_rates_frd(out.predicted_states, 0.1, lookahead_s),
                                 thrust=conv.collective(out.thrusts_n)))
        for j in range(10):
            plant.step(ap.step(t + j * 0.001, plant.state[0], False)[None, :], 0.001)
        measured = [*measured[1:], plant.state[0].copy()]
        errors.append(float(np.linalg.norm(plant.state[0, 0:3] - ref.sample(t + 0.01)[0][0])))
    return float(np.mean(errors)), float(np.max(errors))


def test_rate_setpoints_fly_the_nmpc_plan_through_the_emulated_rate_loop(vehicle):
    from flightstack.onboard import OnboardConfig

    lookahead = OnboardConfig.__dataclass_fields__["rate_lookahead_s"].default
    mean_m, max_m = _fly_through_rate_loop(vehicle, lookahead, delay_ticks=2)  # 20 ms old state estimates
    assert mean_m < 0.02 and max_m < 0.05, (mean_m, max_m)
    # Rates taken at the plan's start never tilt the vehicle: it does not follow at all.
    mean0, _ = _fly_through_rate_loop(vehicle, 0.0, delay_ticks=0)
    assert mean0 > 0.5


def _recover_from_a_tumble(vehicle, setpoint_mode: str, even_split: bool = False) -> tuple[np.ndarray, float]:
    """Tilt (degrees, every 10 ms) and the final body-rate norm (rad/s) of 1.5 s flown by the NMPC (its braking
    fallback first) through the emulated autopilot's rate or legacy-actuator path, from 60 degrees of roll and
    5 rad/s of body rate."""
    from flightstack.control.reference import MinimumJerkReference
    from flightstack.emulator.autopilot import KIND_ATTITUDE
    from flightstack.mission import make_controller
    from flightstack.model.quadrotor import QuadrotorPlant
    from flightstack.onboard import OnboardConfig

    lookahead_s = OnboardConfig.__dataclass_fields__["rate_lookahead_s"].default  # what the onboard process flies

    mission = line_mission(1, vehicle)
    nmpc = make_controller(mission.vehicles[0], mission)
    state = hover_state([0.0, 0.0, 2.5], 0.0)
    state[6:10] = frames.quat_from_axis_angle([1.0, 0.0, 0.0], math.radians(60.0))
    state[10:13] = [4.0, -3.0, 0.0]
    plant = QuadrotorPlant(vehicle, state[None, :])
    conv = SetpointConverter(vehicle, vehicle.thrust_model_factor)
    ap = _autopilot(vehicle, vehicle.thrust_model_factor, Setpoint(KIND_ATTITUDE, 0.0, q_enu_flu=state[6:10],
                                                                   thrust=conv.collective([2.45] * 4)),
                    legacy_actuator=setpoint_mode == "actuator")
    ap.has_taken_off = True
    ref = MinimumJerkReference(state[0:3], state[0:3], peak_speed_m_s=1.0, a_max_m_s2=2.0)
    tilt_deg = []
    for k in range(150):
        t = k * 0.01
        out = nmpc.step(t, plant.state[0], ref, [])
        thrusts, attitude = setpoint_thrusts(out.thrusts_n, out.attitude_target_wxyz, out.collective_n,
                                             setpoint_mode)
        if even_split:
            thrusts = np.full(4, float(np.mean(out.thrusts_n)))
        if setpoint_mode == "actuator":
            ap.set_setpoint(Setpoint(KIND_ACTUATOR, t, rel_thrust=conv.motor_commands(thrusts)))
        elif attitude is not None:
            ap.set_setpoint(Setpoint(KIND_ATTITUDE, t, q_enu_flu=attitude, thrust=conv.collective(thrusts)))
        else:
            rates = body_rates_frd(out.predicted_states, 0.1, lookahead_s)
            ap.set_setpoint(Setpoint(KIND_BODY_RATE, t, rates_frd=rates, thrust=conv.collective(thrusts)))
        for j in range(10):
            plant.step(ap.step(t + j * 0.001, plant.state[0], False)[None, :], 0.001)
        q = plant.state[0, 6:10]
        tilt_deg.append(math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2))))))
    return np.array(tilt_deg), float(np.linalg.norm(plant.state[0, 10:13]))


@pytest.mark.parametrize("setpoint_mode", ["rate", "actuator"])
def test_the_braking_fallback_rights_a_tumbling_vehicle_in_both_setpoint_modes(vehicle, setpoint_mode):
    tilt_deg, rate = _recover_from_a_tumble(vehicle, setpoint_mode)
    # Level within half a second, then the NMPC flies back to the reference inside its tilt limit.
    assert np.min(tilt_deg[:50]) < 15.0, tilt_deg[:50]
    assert np.max(tilt_deg[-50:]) < math.degrees(vehicle.max_tilt_rad) and rate < 3.0, (tilt_deg[-50:], rate)


def test_an_even_split_of_the_fallback_thrust_cannot_right_a_tumbling_vehicle(vehicle):
    # What actuator mode sent before setpoint_thrusts: the fallback's collective, evenly split, without its torques.
    tilt_deg, _ = _recover_from_a_tumble(vehicle, "actuator", even_split=True)
    assert np.min(tilt_deg[:50]) > 30.0, tilt_deg[:50]


def test_setpoint_thrusts_splits_the_collective_only_for_an_attitude_setpoint():
    motors = np.array([1.0, 2.0, 3.0, 0.0])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    thrusts, attitude = setpoint_thrusts(motors, q, 7.0, "rate")
    np.testing.assert_allclose(thrusts, [1.75] * 4)
    np.testing.assert_allclose(attitude, q)
    for mode, target in (("actuator", q), ("rate", None)):
        thrusts, attitude = setpoint_thrusts(motors, target, 7.0 if target is not None else None, mode)
        np.testing.assert_allclose(thrusts, motors)
        assert attitude is None


def test_lost_heartbeats_with_telemetry_flowing_are_not_a_lost_link():
    """On a lossy link a few heartbeats in a row may be lost while the autopilot's telemetry keeps arriving: the
    link is alive. Only silence of every message is a lost link."""
    import socket

    from flightstack.emulator.testing import free_udp_port

    port = free_udp_port()
    companion = Px4Link(MavlinkLink(f"udpin:127.0.0.1:{port}", MavlinkCodec(1, mav.MAV_COMP_ID_ONBOARD_COMPUTER)),
                        target_system=1)
    machine = OffboardStateMachine(companion, OffboardConfig(heartbeat_timeout_s=0.5, link_lost_exit_s=5.0))
    autopilot = MavlinkCodec(1, mav.MAV_COMP_ID_AUTOPILOT1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    heartbeat = autopilot.encode(autopilot.mav.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0,
                                                                 mav.MAV_STATE_STANDBY))

    def run_for(seconds: float, telemetry: bool) -> set[str]:
        seen = set()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if telemetry:
                sock.sendto(autopilot.encode(autopilot.mav.attitude_encode(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
                            ("127.0.0.1", port))
            time.sleep(0.02)
            now = time.time()
            companion.poll(now)
            machine.update(now, ready=False)
            seen.add(str(machine.state))
        return seen

    try:
        sock.sendto(heartbeat, ("127.0.0.1", port))
        assert "preflight" in run_for(0.3, telemetry=True)
        assert run_for(1.5, telemetry=True) == {"preflight"}  # three timeouts' worth of heartbeats lost, telemetry on
        assert "link_lost" in run_for(1.0, telemetry=False)  # then silence: lost
        assert run_for(0.2, telemetry=True) == {"preflight"}  # heard again
    finally:
        sock.close()
        companion.close()
