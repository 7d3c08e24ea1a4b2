"""The quadrotor model: allocation, NumPy plant vs CasADi expression, hand-checked manoeuvres."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flightstack import frames
from flightstack.config import load_vehicle
from flightstack.model import quadrotor
from flightstack.model.flatness import attitude_and_thrust
from flightstack.model.quadrotor import GRAVITY_M_S2, QuadrotorPlant, allocation_matrix, hover_state, numpy_xdot

VEHICLE = load_vehicle(Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml")


def test_hover_thrust_balances_gravity() -> None:
    thrusts = np.full(4, quadrotor.hover_thrust_n(VEHICLE))
    xdot = numpy_xdot(VEHICLE, hover_state([1.0, 2.0, 3.0], yaw_rad=0.4), thrusts)
    np.testing.assert_allclose(xdot, 0.0, atol=1e-12)


def test_allocation_signs_follow_px4_quad_x() -> None:
    a = allocation_matrix(VEHICLE)
    arm = VEHICLE.arm_length_m / np.sqrt(2.0)
    # Motor 0 (PX4 motor 1) is front right: its thrust lifts the right side (negative torque about +x, FLU) and the
    # nose (negative torque about +y); spinning counter-clockwise, its drag yaws the body clockwise (-z).
    np.testing.assert_allclose(a[:, 0], [1.0, -arm, -arm, -VEHICLE.yaw_torque_coefficient_m])
    # Motor 2 (PX4 motor 3) is front left, clockwise.
    np.testing.assert_allclose(a[:, 2], [1.0, arm, -arm, VEHICLE.yaw_torque_coefficient_m])
    assert np.linalg.matrix_rank(a) == 4


def test_pure_yaw_torque_spins_up_without_force() -> None:
    hover = quadrotor.hover_thrust_n(VEHICLE)
    delta = 0.2
    thrusts = np.array([hover - delta, hover - delta, hover + delta, hover + delta])  # CW motors faster
    xdot = numpy_xdot(VEHICLE, hover_state([0, 0, 1]), thrusts)
    expected = 4 * delta * VEHICLE.yaw_torque_coefficient_m / VEHICLE.inertia_kg_m2[2]
    np.testing.assert_allclose(xdot[10:13], [0.0, 0.0, expected], atol=1e-12)
    np.testing.assert_allclose(xdot[3:6], 0.0, atol=1e-12)


def test_pure_roll_torque_from_the_right_motors() -> None:
    hover = quadrotor.hover_thrust_n(VEHICLE)
    delta = 0.1
    # Motors 0 and 3 sit on the right (y < 0): more thrust there rolls the vehicle to the left, +x torque negative.
    thrusts = np.array([hover + delta, hover - delta, hover - delta, hover + delta])
    xdot = numpy_xdot(VEHICLE, hover_state([0, 0, 1]), thrusts)
    arm = VEHICLE.arm_length_m / np.sqrt(2.0)
    np.testing.assert_allclose(xdot[10:13], [-4 * delta * arm / VEHICLE.inertia_kg_m2[0], 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(xdot[5], 0.0, atol=1e-12)


def test_tilted_vehicle_accelerates_along_its_body_z() -> None:
    q = frames.quat_from_euler(0.3, 0.0, 0.0)
    state = hover_state([0, 0, 1])
    state[6:10] = q
    thrusts = np.full(4, 3.0)
    xdot = numpy_xdot(VEHICLE, state, thrusts)
    body_z = frames.quat_to_rotmat(q)[:, 2]
    np.testing.assert_allclose(xdot[3:6], body_z * 12.0 / VEHICLE.mass_kg - [0, 0, GRAVITY_M_S2], atol=1e-12)


def test_casadi_and_numpy_dynamics_agree() -> None:
    f = quadrotor.casadi_dynamics(VEHICLE)
    rng = np.random.default_rng(3)
    for _ in range(20):
        state = np.concatenate([rng.normal(size=6), frames.quat_normalize(rng.normal(size=4)), rng.normal(size=3)])
        thrusts = rng.uniform(0.0, VEHICLE.motor_thrust_max_n, 4)
        expected = numpy_xdot(VEHICLE, state, thrusts)
        got = np.asarray(f(state, thrusts)).ravel()
        np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-10)


def test_plant_motor_lag_is_first_order() -> None:
    plant = QuadrotorPlant(VEHICLE, hover_state([0, 0, 5])[None, :], thrusts_n=np.zeros((1, 4)))
    tau = VEHICLE.motor_time_constant_s
    for _ in range(round(tau / 1e-3)):
        plant.step(np.full((1, 4), 4.0), 1e-3)
    np.testing.assert_allclose(plant.thrusts_n, 4.0 * (1 - np.exp(-1.0)), rtol=1e-3)


def test_plant_clips_and_sanitizes_commands() -> None:
    plant = QuadrotorPlant(replace(VEHICLE, motor_time_constant_s=0.0), hover_state([0, 0, 5])[None, :])
    plant.step(np.array([[np.nan, -3.0, 100.0, 2.0]]), 1e-3)
    np.testing.assert_allclose(plant.thrusts_n, [[0.0, 0.0, VEHICLE.motor_thrust_max_n, 2.0]])


def test_plant_hover_holds_for_a_second() -> None:
    plant = QuadrotorPlant(VEHICLE, np.stack([hover_state([0, 0, 1]), hover_state([3, 0, 2], 1.0)]))
    hover = np.full((2, 4), quadrotor.hover_thrust_n(VEHICLE))
    for _ in range(1000):
        plant.step(hover, 1e-3)
    np.testing.assert_allclose(plant.state[:, 0:3], [[0, 0, 1], [3, 0, 2]], atol=1e-9)


@pytest.mark.parametrize("yaw", [0.0, 1.2, -2.5])
def test_flat_attitude_points_thrust_along_the_acceleration(yaw: float) -> None:
    acc = np.array([[1.0, -0.5, 0.3], [0.0, 0.0, 0.0], [-2.0, 1.0, -1.0]])
    q, thrust = attitude_and_thrust(acc, yaw, VEHICLE.mass_kg)
    for qq, a, t in zip(q, acc, thrust, strict=True):
        force = a + np.array([0.0, 0.0, GRAVITY_M_S2])
        np.testing.assert_allclose(frames.quat_to_rotmat(qq)[:, 2] * t, VEHICLE.mass_kg * force, atol=1e-9)
        # Heading: the body x axis projected on the ground points along the yaw.
        x_axis = frames.quat_to_rotmat(qq)[:, 0]
        assert abs(np.arctan2(np.sin(np.arctan2(x_axis[1], x_axis[0]) - yaw),
                              np.cos(np.arctan2(x_axis[1], x_axis[0]) - yaw))) < 0.2
