"""The emulated autopilot and its controllers without sockets: thrust curve, mixer, rate loop signs, takeoff,
hold, land and auto-disarm on the floor, legacy actuator setpoints; the emulator's generated physics against the
batch simulator's plant."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flightstack import frames
from flightstack.config import load_vehicle
from flightstack.emulator.autopilot import (
    KIND_ACTUATOR,
    KIND_BODY_RATE,
    MODE_HOLD,
    MODE_LAND,
    RESULT_ACCEPTED,
    Autopilot,
    Setpoint,
)
from flightstack.emulator.config import line_mission
from flightstack.emulator.control import Mixer, MotorModel
from flightstack.emulator.params import ParameterStore, default_param_specs, hover_collective
from flightstack.emulator.physics import (
    BATCH_STEPS,
    CATCH_UP_STEPS,
    HARD_LANDING_M_S,
    VehiclePhysics,
    ground_states,
    plant_step_expression,
)
from flightstack.model.motors import output_from_rel_thrust, rel_thrust_from_output
from flightstack.model.quadrotor import QuadrotorPlant, hover_state

VEHICLE = load_vehicle(Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml")


class Rig:
    """One autopilot flying one vehicle of the emulator's physics (floor included), on simulated time, a batch of
    plant steps at a time as in the emulator."""

    def __init__(self, **overrides: float) -> None:
        mission = line_mission(1, VEHICLE)
        self.physics = VehiclePhysics([VEHICLE], ["v0"], ground_states(np.zeros((1, 3)), [0.3], 0.0),
                                      plant_dt_s=mission.plant_dt_s)
        self.params = ParameterStore(default_param_specs(
            system_id=1, thrust_model_factor=VEHICLE.thrust_model_factor,
            hover_thrust=hover_collective(VEHICLE.mass_kg, VEHICLE.motor_thrust_max_n)))
        for name, value in overrides.items():
            self.params.set(name, value)
        self.ap = Autopilot(VEHICLE, self.params, home_enu_m=np.zeros(3), home_yaw_rad=0.3, plant_dt_s=0.001)

    @property
    def t(self) -> float:
        return self.physics.step_count * self.physics.plant_dt_s

    @property
    def state(self) -> np.ndarray:
        return self.physics.states[0]

    def run(self, seconds: float, keep_alive: Setpoint | None = None) -> None:
        for _ in range(round(seconds / (self.physics.plant_dt_s * BATCH_STEPS))):
            if keep_alive is not None:
                keep_alive.t_s = self.t
            self.ap.update(self.t, self.state, bool(self.physics.on_ground[0]))
            self.physics.advance([self.ap], self.t)


def test_thrust_curve_and_its_inverse():
    x = np.linspace(0.0, 1.0, 11)
    for f in (0.0, 0.3, 1.0):
        assert output_from_rel_thrust(rel_thrust_from_output(x, f), f) == pytest.approx(x, abs=1e-12)
    assert rel_thrust_from_output(0.5, 0.3) == pytest.approx(0.3 * 0.25 + 0.7 * 0.5)
    motors = MotorModel.for_vehicle(VEHICLE)
    assert motors.thrust_n(np.full(4, 0.4), VEHICLE.thrust_model_factor) == pytest.approx(0.4 * 6.13)
    # A wrong THR_MDL_FAC (0: linear assumed) on a curved propulsion gives less thrust at mid throttle.
    assert np.all(motors.thrust_n(np.full(4, 0.4), 0.0) < 0.4 * 6.13 - 0.05)


def test_mixer_directions_and_saturation():
    mixer = Mixer(VEHICLE)
    rel, saturated = mixer.allocate(0.5, [0.2, 0.0, 0.0])  # roll right (FRD +x): left motors (1, 2) up
    assert rel[1] > 0.5 and rel[2] > 0.5 and rel[0] < 0.5 and rel[3] < 0.5 and not saturated
    rel, _ = mixer.allocate(0.5, [0.0, 0.2, 0.0])  # pitch up (FRD +y): front motors (0, 2) up
    assert rel[0] > 0.5 and rel[2] > 0.5
    rel, _ = mixer.allocate(0.5, [0.0, 0.0, 0.2])  # yaw right (FRD +z, clockwise from above): CCW props (0, 1) up
    assert rel[0] > 0.5 and rel[1] > 0.5
    rel, saturated = mixer.allocate(0.95, [1.0, 0.0, 1.0])
    assert saturated and np.all((rel >= 0.0) & (rel <= 1.0))
    assert rel[1] - rel[0] > 0.5  # roll kept priority over yaw


def test_body_rate_setpoints_are_frd():
    rig = Rig()
    assert rig.ap.arm_disarm(1.0, math.nan, rig.t) == RESULT_ACCEPTED
    sp = Setpoint(KIND_BODY_RATE, rig.t, rates_frd=np.array([0.0, 0.0, 1.0]), thrust=0.5)
    rig.ap.set_setpoint(sp)
    assert rig.ap.request_mode(6, 0, rig.t) == RESULT_ACCEPTED
    rig.run(0.6, keep_alive=sp)
    assert rig.state[12] == pytest.approx(-1.0, abs=0.1)  # FRD yaw rate +1 = clockwise = FLU -1
    sp.rates_frd = np.array([0.5, 0.0, 0.0])
    rig.run(0.3, keep_alive=sp)
    assert rig.state[10] == pytest.approx(0.5, abs=0.1)  # roll axes agree


def test_a_catch_up_batch_is_the_same_plant_steps_as_the_short_batches_it_replaces():
    """Under one body-rate setpoint the rate loop's command is the same at every outer-loop update, so one
    CATCH_UP_STEPS batch must give exactly the states of the BATCH_STEPS batches it stands for, step by step."""
    rigs = [Rig(), Rig()]
    sp = Setpoint(KIND_BODY_RATE, 0.0, rates_frd=np.array([0.4, -0.2, 0.3]), thrust=0.62)
    for rig in rigs:
        rig.ap.arm_disarm(1.0, math.nan, rig.t)
        rig.ap.set_setpoint(sp)
        rig.ap.request_mode(6, 0, rig.t)
        rig.run(0.2, keep_alive=sp)  # airborne, turning
    short, long = rigs
    steps = []
    for _ in range(CATCH_UP_STEPS // BATCH_STEPS):
        short.ap.update(short.t, short.state, bool(short.physics.on_ground[0]))
        steps.append(short.physics.advance([short.ap], short.t))
    long.ap.update(long.t, long.state, bool(long.physics.on_ground[0]))
    catch_up = long.physics.advance([long.ap], long.t, CATCH_UP_STEPS)
    assert catch_up.shape == (CATCH_UP_STEPS, 1, 17)
    np.testing.assert_allclose(catch_up, np.concatenate(steps), rtol=0, atol=1e-12)
    assert long.physics.step_count == short.physics.step_count
    np.testing.assert_allclose(long.ap.rate_memory, short.ap.rate_memory, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="steps long"):
        long.physics.advance([long.ap], long.t, 7)


def test_takeoff_hold_land_and_auto_disarm():
    rig = Rig(MIS_TAKEOFF_ALT=1.5)
    rig.run(0.1)
    assert rig.ap.landed and rig.state[2] == 0.0
    assert rig.ap.arm_disarm(1.0, math.nan, rig.t) == RESULT_ACCEPTED
    assert rig.ap.takeoff(math.nan, 488.0, rig.t) == RESULT_ACCEPTED
    rig.run(3.0)
    assert rig.ap.mode == MODE_HOLD and not rig.ap.landed
    assert rig.state[2] == pytest.approx(1.5, abs=0.1)
    rig.run(1.0)
    assert np.linalg.norm(rig.state[3:6]) < 0.05
    assert frames.quat_to_euler(rig.state[6:10])[2] == pytest.approx(0.3, abs=0.02)  # heading held
    assert rig.ap.arm_disarm(0.0, math.nan, rig.t) != RESULT_ACCEPTED  # no disarm in the air without force
    assert rig.ap.land(rig.t) == RESULT_ACCEPTED and rig.ap.mode == MODE_LAND
    rig.run(4.5)
    assert rig.ap.landed and rig.state[2] == 0.0
    assert not rig.ap.armed  # COM_DISARM_LAND = 2 s after touch-down
    assert rig.physics.impacts == []  # a soft landing


def test_actuator_setpoints_drive_the_motors_directly():
    rig = Rig(EMU_LEGACY_ACT=1)
    rig.ap.arm_disarm(1.0, math.nan, rig.t)
    sp = Setpoint(KIND_ACTUATOR, rig.t, rel_thrust=np.full(4, 0.55))
    rig.ap.set_setpoint(sp)
    assert rig.ap.request_mode(6, 0, rig.t) == RESULT_ACCEPTED
    rig.run(1.0, keep_alive=sp)
    assert rig.state[2] > 0.5  # 0.55 relative thrust per motor > hover (0.40)


def test_the_emulator_plant_step_is_the_batch_simulators_plant():
    """The generated plant step (rigid body, motor lag, RK4) against :class:`QuadrotorPlant`, from random states
    and commands (thrusts outside the motor range included)."""
    import casadi as ca

    x, thrust, cmd = ca.SX.sym("x", 13), ca.SX.sym("t", 4), ca.SX.sym("c", 4)
    step = ca.Function("step", [x, thrust, cmd], list(plant_step_expression(VEHICLE, 1e-3, x, thrust, cmd)))
    rng = np.random.default_rng(4)
    for _ in range(20):
        state = hover_state(rng.uniform(-2, 2, 3), rng.uniform(-3, 3))
        state[3:6] = rng.normal(0, 1, 3)
        state[6:10] = frames.quat_normalize(state[6:10] + rng.normal(0, 0.3, 4))
        state[10:13] = rng.normal(0, 2, 3)
        thrusts, command = rng.uniform(0, 6, 4), rng.uniform(-1, 8, 4)
        plant = QuadrotorPlant(VEHICLE, state[None, :], thrusts[None, :])
        plant.step(command[None, :], 1e-3)
        x_next, t_next = step(state, thrusts, command)
        np.testing.assert_allclose(np.asarray(x_next).reshape(-1), plant.state[0], atol=1e-9)
        np.testing.assert_allclose(np.asarray(t_next).reshape(-1), plant.thrusts_n[0], atol=1e-9)


def test_a_drop_onto_the_floor_is_a_hard_landing_and_the_vehicle_rests_level():
    rig = Rig()
    dropped = hover_state([0.0, 0.0, 2.0], 0.3)
    dropped[6:10] = frames.quat_multiply(dropped[6:10], frames.quat_from_axis_angle([1.0, 0.0, 0.0], 0.2))
    rig.physics.set_state(0, dropped)
    rig.run(1.0)  # disarmed: the motors at their minimum, the vehicle falls 2 m
    assert len(rig.physics.impacts) == 1
    impact = rig.physics.impacts[0]
    assert impact.speed_m_s > HARD_LANDING_M_S and impact.tilt_rad == pytest.approx(0.2, abs=0.05)
    assert impact.t_s == pytest.approx(math.sqrt(2 * 2.0 / 9.81), abs=0.02)
    assert rig.state[2] == 0.0 and np.all(rig.state[3:6] == 0.0) and np.all(rig.state[10:13] == 0.0)
    assert frames.quat_to_euler(rig.state[6:10]) == pytest.approx([0.0, 0.0, 0.3], abs=1e-9)  # level, heading kept


def test_the_accelerometer_integral_holds_the_touchdown_however_seldom_it_is_sampled():
    """``dv_enu_m_s`` integrates every plant step, the floor's stop included: between any two batches its change is
    the true velocity change, so an IMU sample's mean acceleration over its interval sees the touchdown (an
    instantaneous sample every 20 ms would miss it and the estimator would fall through the floor)."""
    rig = Rig()
    dropped = hover_state([0.0, 0.0, 0.3], 0.3)
    rig.physics.set_state(0, dropped)
    v0, dv0 = rig.state[3:6].copy(), rig.physics.dv_enu_m_s[0].copy()
    rig.run(0.5)  # falls 0.3 m (0.25 s), then rests
    assert len(rig.physics.impacts) == 1 and np.all(rig.state[3:6] == 0.0)
    dv = rig.physics.dv_enu_m_s[0] - dv0
    np.testing.assert_allclose(dv, rig.state[3:6] - v0, atol=1e-9)  # = 0: fell, stopped
    t0, dv_rest = rig.t, rig.physics.dv_enu_m_s[0].copy()
    rig.run(0.2)  # resting: no acceleration at all, the accelerometer feels only the floor holding it up
    np.testing.assert_allclose((rig.physics.dv_enu_m_s[0] - dv_rest) / (rig.t - t0), 0.0, atol=1e-9)


def test_a_stream_that_missed_instants_resumes_on_its_grid():
    from flightstack.emulator.telemetry import next_due_s

    assert next_due_s(0.010, 0.010, 0.010) == pytest.approx(0.020)  # on time: the next instant
    assert next_due_s(0.020, 0.010, 0.040) == pytest.approx(0.050)  # a 20 ms batch skipped 0.03 and 0.04
    assert next_due_s(0.020, 0.010, 0.035) == pytest.approx(0.040)  # never at 0.035 + 0.01: off the grid
    assert next_due_s(1.0 / 30.0, 1.0 / 30.0, 0.05) == pytest.approx(2.0 / 30.0)
    assert next_due_s(0.0, math.inf, 5.0) == math.inf  # switched off
