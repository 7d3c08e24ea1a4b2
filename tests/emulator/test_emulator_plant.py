"""The emulator's plant against an independent simulator (rotorpy, test extra ``peers``).

Both get the same vehicle parameters, initial state and motor thrust commands and must agree over 1 s of hover,
climb, roll and yaw manoeuvres. Skipped when rotorpy is not installed.

Mapping (checked below, not assumed): rotorpy's world is ENU and its body FLU like ours; its quaternions are
``[x, y, z, w]``; its rotors are listed in its own order with their positions and yaw-torque directions. We give it
the hummingbird-style layout ``r1`` front-left, ``r2`` front-right, ``r3`` rear-right, ``r4`` rear-left with
directions ``(+1, -1, +1, -1)`` (positive: reaction torque about +z) and map our PX4 quad-X motors to them by
position: ours 0 front-right -> r2, 1 rear-left -> r4, 2 front-left -> r1, 3 rear-right -> r3.

Motor lag: rotorpy lags the rotor speed (thrust ~ speed^2), ours the thrust, with the same time constant; after a
thrust step the two responses differ slightly (second order in the step), which the tolerances allow for.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

rotorpy_multirotor = pytest.importorskip("rotorpy.vehicles.multirotor")

from flightstack import frames  # noqa: E402
from flightstack.config import load_vehicle  # noqa: E402
from flightstack.emulator.config import line_mission  # noqa: E402
from flightstack.model.quadrotor import MOTOR_XY_UNIT, MOTOR_YAW_SIGN, allocation_matrix, hover_thrust_n  # noqa: E402
from flightstack.sim.world import World  # noqa: E402

VEHICLE = load_vehicle(Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml")
K_ETA = 1.0e-5  # rotorpy thrust coefficient, N/(rad/s)^2 (any value: thrusts are what we command)
OURS_TO_ROTORPY = np.array([1, 3, 0, 2])  # rotorpy index of our motor k
ROTORPY_DIRECTIONS = np.array([1.0, -1.0, 1.0, -1.0])
DURATION_S = 1.0
STEP_S = 0.01
# Tolerances over 1 s (see the module docstring): position, velocity, attitude angle, body rate.
POS_TOL_M = 0.01
VEL_TOL_M_S = 0.02
ANGLE_TOL_RAD = math.radians(0.5)
RATE_TOL_RAD_S = 0.02


def rotorpy_params():
    a = VEHICLE.arm_length_m / math.sqrt(2.0)
    j = VEHICLE.inertia_kg_m2
    return {
        "mass": VEHICLE.mass_kg, "Ixx": j[0], "Iyy": j[1], "Izz": j[2], "Ixy": 0.0, "Ixz": 0.0, "Iyz": 0.0,
        "c_Dx": 0.0, "c_Dy": 0.0, "c_Dz": 0.0, "num_rotors": 4,
        "rotor_pos": {"r1": np.array([a, a, 0.0]), "r2": np.array([a, -a, 0.0]), "r3": np.array([-a, -a, 0.0]),
                      "r4": np.array([-a, a, 0.0])},
        "rotor_directions": ROTORPY_DIRECTIONS,
        "rI": np.zeros(3), "k_eta": K_ETA, "k_m": VEHICLE.yaw_torque_coefficient_m * K_ETA, "k_d": 0.0, "k_z": 0.0,
        "k_h": 0.0, "k_flap": 0.0, "tau_m": VEHICLE.motor_time_constant_s, "rotor_speed_min": 0.0,
        "rotor_speed_max": math.sqrt(VEHICLE.motor_thrust_max_n / K_ETA), "motor_noise_std": 0.0,
    }


def test_motor_mapping_matches_positions_and_yaw_signs():
    params = rotorpy_params()
    model = rotorpy_multirotor.Multirotor(params, control_abstraction="cmd_motor_thrusts", aero=False)
    ours = allocation_matrix(VEHICLE)  # [T, tau_x, tau_y, tau_z] per motor thrust, our order
    theirs = model.f_to_TM[:, OURS_TO_ROTORPY]  # rotorpy's matrix with columns in our order
    assert theirs == pytest.approx(ours, abs=1e-12)
    positions = np.array(list(params["rotor_pos"].values()))[OURS_TO_ROTORPY, 0:2]
    assert np.sign(positions) == pytest.approx(MOTOR_XY_UNIT)
    assert ROTORPY_DIRECTIONS[OURS_TO_ROTORPY] == pytest.approx(MOTOR_YAW_SIGN)


def _initial_state():
    state = np.zeros(13)
    state[0:3] = [0.5, -1.0, 2.0]
    state[3:6] = [0.2, 0.0, 0.0]
    state[6:10] = frames.quat_from_euler(0.0, 0.0, 0.3)
    return state


def _run_emulator_plant(state0, thrusts_n):
    world = World(line_mission(1, VEHICLE), initial_states=state0[None, :])
    world.set_commands(np.asarray(thrusts_n)[None, :])
    out = []
    steps = round(STEP_S / world.plant_dt_s)
    for _ in range(round(DURATION_S / STEP_S)):
        for _ in range(steps):
            world.step()
        out.append(world.vehicle_states()[0])
    return np.array(out)


def _run_rotorpy(state0, thrusts_n):
    hover_speed = math.sqrt(hover_thrust_n(VEHICLE) / K_ETA)
    q = state0[6:10]
    state = {"x": state0[0:3].copy(), "v": state0[3:6].copy(), "q": np.array([q[1], q[2], q[3], q[0]]),
             "w": state0[10:13].copy(), "wind": np.zeros(3), "rotor_speeds": np.full(4, hover_speed)}
    model = rotorpy_multirotor.Multirotor(rotorpy_params(), initial_state=state,
                                          control_abstraction="cmd_motor_thrusts", aero=False,
                                          integrator_kwargs={"method": "RK45", "rtol": 1e-9, "atol": 1e-11})
    cmd = np.empty(4)
    cmd[OURS_TO_ROTORPY] = thrusts_n
    out = []
    for _ in range(round(DURATION_S / STEP_S)):
        state = model.step(state, {"cmd_motor_thrusts": cmd}, STEP_S)
        qx, qy, qz, qw = state["q"]
        out.append(np.concatenate([state["x"], state["v"], [qw, qx, qy, qz], state["w"]]))
    return np.array(out)


HOVER = hover_thrust_n(VEHICLE)
MANOEUVRES = {
    "hover": [HOVER] * 4,
    "climb": [1.3 * HOVER] * 4,
    "roll": [HOVER - 0.01, HOVER + 0.01, HOVER + 0.01, HOVER - 0.01],  # left motors (1, 2) up: roll right
    "yaw": [HOVER - 0.1, HOVER - 0.1, HOVER + 0.1, HOVER + 0.1],  # clockwise props (2, 3) up: yaw left (+z)
}


@pytest.mark.parametrize("name", list(MANOEUVRES))
def test_plant_agrees_with_rotorpy(name):
    state0 = _initial_state()
    ours = _run_emulator_plant(state0, MANOEUVRES[name])
    theirs = _run_rotorpy(state0, MANOEUVRES[name])
    pos_err = np.max(np.linalg.norm(ours[:, 0:3] - theirs[:, 0:3], axis=1))
    vel_err = np.max(np.linalg.norm(ours[:, 3:6] - theirs[:, 3:6], axis=1))
    dots = np.clip(np.abs(np.sum(ours[:, 6:10] * theirs[:, 6:10], axis=1)), 0.0, 1.0)
    angle_err = np.max(2.0 * np.arccos(dots))
    rate_err = np.max(np.linalg.norm(ours[:, 10:13] - theirs[:, 10:13], axis=1))
    assert pos_err < POS_TOL_M and vel_err < VEL_TOL_M_S, (pos_err, vel_err)
    assert angle_err < ANGLE_TOL_RAD and rate_err < RATE_TOL_RAD_S, (angle_err, rate_err)
    # The manoeuvre did what its name says (so agreement is not trivial).
    final = ours[-1]
    roll, _, yaw = frames.quat_to_euler(final[6:10])
    if name == "climb":
        assert final[2] - state0[2] > 1.0
    if name == "roll":
        assert roll > 0.2
    if name == "yaw":
        assert yaw - 0.3 > 0.1
    if name == "hover":
        assert abs(final[2] - state0[2]) < 1e-3
