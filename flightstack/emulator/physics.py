"""The emulator's physics: every vehicle's rate loop, motors, rigid body and floor, a batch of plant steps a call.

For each vehicle one generated C function runs :data:`BATCH_STEPS` plant steps in a row. Each step is the
autopilot's rate loop, mixer and thrust curve (:func:`flightstack.emulator.control.rate_loop_expression`), the
first-order motor lag and the rigid body (:func:`flightstack.model.quadrotor.casadi_dynamics`), integrated
together with RK4 like :class:`~flightstack.model.quadrotor.QuadrotorPlant` (the batch simulator's plant; the
tests hold the two against each other), and the floor. The emulator's Python loop therefore runs once per batch
(the flight logic and the outer loops of :meth:`~flightstack.emulator.autopilot.Autopilot.update`, the sockets,
the telemetry), not once per millisecond.

Floor contact: a vehicle at or below the floor height rests on it (height clamped, velocity, tilt and body rates
removed, heading kept) until its thrust lifts it off. Touch-downs faster than :data:`HARD_LANDING_M_S` are
recorded.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from flightstack.config import VehicleConfig
from flightstack.control.codegen import build_function, source_digest
from flightstack.emulator.autopilot import OUTER_LOOP_DIVIDER
from flightstack.emulator.control import (
    INNER_COMMAND_SIZE,
    RATE_LOOP_STATE_SIZE,
    RATE_PARAM_SIZE,
    rate_loop_expression,
    rate_loop_key,
)
from flightstack.model.quadrotor import INPUT_SIZE, STATE_SIZE, casadi_dynamics

if TYPE_CHECKING:
    from flightstack.emulator.autopilot import Autopilot

Array = NDArray[np.float64]

__all__ = ["BATCH_STEPS", "CATCH_UP_STEPS", "HARD_LANDING_M_S", "GroundImpact", "VehiclePhysics", "ground_states",
           "plant_step_expression"]

#: Touch-down speed above which an impact is recorded as a hard landing, m/s.
HARD_LANDING_M_S = 1.0
#: Plant steps per call of the generated physics, and so per pass of the emulator's loop (the outer loops' period:
#: 5 ms at 1 kHz, which every 100 Hz and 50 Hz stream divides).
BATCH_STEPS = OUTER_LOOP_DIVIDER
#: Plant steps of the longer batch a world that fell behind the wall clock runs to catch up (the same 1 ms steps
#: under one outer-loop update: less work per simulated second).
CATCH_UP_STEPS = 4 * BATCH_STEPS

# Rows of one vehicle's physics state: rigid body, motor thrusts (after the lag), rate-loop memory, on the floor.
_X = slice(0, STATE_SIZE)
_THRUST = slice(STATE_SIZE, STATE_SIZE + INPUT_SIZE)
_MEMORY = slice(_THRUST.stop, _THRUST.stop + RATE_LOOP_STATE_SIZE)
_ON_GROUND = _MEMORY.stop
_Z_SIZE = _ON_GROUND + 1
# Rows of the per-step outputs: speed at a touch-down (0 otherwise), tilt then (rad), linear acceleration (ENU).
_OUT_SIZE = 5


@dataclass(frozen=True)
class GroundImpact:
    """A touch-down.

    Attributes
    ----------
    t_s : float
        World time, s.
    vehicle : str
        Vehicle name.
    speed_m_s : float
        Descent speed at contact, m/s.
    tilt_rad : float
        Tilt at contact, rad.
    """

    t_s: float
    vehicle: str
    speed_m_s: float
    tilt_rad: float


def ground_states(world_mission_starts_m: Array, yaws_rad: Array, floor_z_m: float) -> Array:
    """At-rest states on the floor below each start position, shape (n, 13)."""
    n = len(world_mission_starts_m)
    states = np.zeros((n, 13))
    states[:, 0:2] = np.asarray(world_mission_starts_m, dtype=float)[:, 0:2]
    states[:, 2] = floor_z_m
    states[:, 6] = np.cos(np.asarray(yaws_rad) / 2.0)
    states[:, 9] = np.sin(np.asarray(yaws_rad) / 2.0)
    return states


def plant_step_expression(vehicle: VehicleConfig, dt_s: float, x: Any, thrust_n: Any, thrust_cmd_n: Any) -> tuple[
        Any, Any]:
    """One RK4 step of the rigid body and the motor lag under held commands, as CasADi expressions.

    The same plant as :class:`~flightstack.model.quadrotor.QuadrotorPlant`: commands clipped to the motor range,
    ``dT/dt = (T_cmd - T) / tau`` (``tau = 0``: the thrusts are the commands), the quaternion renormalized after the
    step.

    Parameters
    ----------
    vehicle : VehicleConfig
    dt_s : float
        Step, s.
    x : casadi.SX, shape (13,)
        Rigid-body state.
    thrust_n : casadi.SX, shape (4,)
        Motor thrusts now, N.
    thrust_cmd_n : casadi.SX, shape (4,)
        Commanded thrusts, N.

    Returns
    -------
    x_next : casadi.SX, shape (13,)
    thrust_next_n : casadi.SX, shape (4,)
    """
    import casadi as ca

    low, high = vehicle.motor_thrust_min_n, vehicle.motor_thrust_max_n
    cmd = ca.fmin(ca.fmax(thrust_cmd_n, low), high)
    f = casadi_dynamics(vehicle)
    tau = vehicle.motor_time_constant_s

    def rhs(z: Any) -> Any:
        lag = (cmd - z[STATE_SIZE:]) / tau if tau > 0 else ca.DM.zeros(INPUT_SIZE)
        return ca.vertcat(f(z[:STATE_SIZE], z[STATE_SIZE:]), lag)

    z = ca.vertcat(x, thrust_n if tau > 0 else cmd)
    k1 = rhs(z)
    k2 = rhs(z + 0.5 * dt_s * k1)
    k3 = rhs(z + 0.5 * dt_s * k2)
    k4 = rhs(z + dt_s * k3)
    z = z + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    q = z[6:10] / ca.norm_2(z[6:10])
    x_next = ca.vertcat(z[0:6], q, z[10:STATE_SIZE])
    thrust_next = ca.fmin(ca.fmax(z[STATE_SIZE:], low), high) if tau > 0 else cmd
    return x_next, thrust_next


def _floor_contact(x: Any, floor_z_m: float) -> tuple[Any, Any]:
    """The state on the floor where it is at or below it, and whether it is (CasADi expressions)."""
    import casadi as ca

    w, qx, qy, qz = x[6], x[7], x[8], x[9]
    yaw = ca.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    resting = ca.vertcat(x[0], x[1], floor_z_m, 0.0, 0.0, 0.0, ca.cos(yaw / 2), 0.0, 0.0, ca.sin(yaw / 2), 0.0, 0.0,
                         0.0)
    below = x[2] <= floor_z_m
    return ca.if_else(below, resting, x), below


def _step_expression(vehicle: VehicleConfig, dt_s: float, floor_z_m: float, z: Any, command: Any,
                     params: Any) -> tuple[Any, Any]:
    """One plant step of one vehicle: rate loop, motors and rigid body, floor (CasADi expressions)."""
    import casadi as ca

    x, thrust, memory, on_ground = z[_X], z[_THRUST], z[_MEMORY], z[_ON_GROUND]
    thrust_cmd, memory_next = rate_loop_expression(vehicle, dt_s, memory, command, x, params)
    x_free, thrust_next = plant_step_expression(vehicle, dt_s, x, thrust, thrust_cmd)
    x_next, below = _floor_contact(x_free, floor_z_m)
    touch_down = ca.logic_and(below, on_ground < 0.5)
    tilt = ca.acos(ca.fmin(ca.fmax(1 - 2 * (x_free[7] ** 2 + x_free[8] ** 2), -1.0), 1.0))
    out = ca.vertcat(ca.if_else(touch_down, -x_free[5], 0.0), ca.if_else(touch_down, tilt, 0.0),
                     (x_next[3:6] - x[3:6]) / dt_s)
    return ca.vertcat(x_next, thrust_next, memory_next, below), out


@functools.lru_cache(maxsize=16)
def _compiled_batch(vehicle: VehicleConfig, dt_s: float, floor_z_m: float, steps: int,
                    count: int) -> Callable[..., list[Array]]:
    """``f(z (26, c), command (11, c), params (19, c)) -> [Z (26, steps c), out (5, steps c)]`` in generated C.

    One call advances ``count`` (``c``) vehicles of the same airframe; vehicle ``j``'s steps are the columns
    ``j steps .. (j + 1) steps - 1`` of the outputs.
    """
    import casadi as ca

    def make() -> Any:
        z, command = ca.SX.sym("z", _Z_SIZE), ca.SX.sym("command", INNER_COMMAND_SIZE)
        params = ca.SX.sym("params", RATE_PARAM_SIZE)
        step = ca.Function("step", [z, command, params], list(_step_expression(vehicle, dt_s, floor_z_m, z, command,
                                                                                params)))
        batch = step.mapaccum("batch", steps)
        z0, cmd, par = ca.MX.sym("z", _Z_SIZE), ca.MX.sym("command", INNER_COMMAND_SIZE), ca.MX.sym("p",
                                                                                                 RATE_PARAM_SIZE)
        zs, outs = batch(z0, ca.repmat(cmd, 1, steps), ca.repmat(par, 1, steps))
        one = ca.Function("one", [z0, cmd, par], [zs, outs])
        return one.map("fs_emu_physics", "serial", count, [], [])

    here = Path(__file__).resolve()
    key = "|".join([rate_loop_key(vehicle, dt_s), repr((float(floor_z_m), steps, count)),
                    source_digest([here, here.parents[1] / "model" / "quadrotor.py"])])
    fn, _ = build_function(make, key, "fs_emu_physics",
                           [(_Z_SIZE, count), (INNER_COMMAND_SIZE, count), (RATE_PARAM_SIZE, count)],
                           [(_Z_SIZE, steps * count), (_OUT_SIZE, steps * count)])
    return fn


def _selector(indices: Sequence[int]) -> slice | NDArray[np.intp]:
    """``indices`` (increasing) as a slice when they are consecutive (cheaper to index with), else an array."""
    if list(indices) == list(range(indices[0], indices[-1] + 1)):
        return slice(indices[0], indices[-1] + 1)
    return np.array(indices, dtype=np.intp)


class VehiclePhysics:
    """Every vehicle of the emulator, advanced a batch of plant steps at a time under its autopilot's command.

    Parameters
    ----------
    vehicles : sequence of VehicleConfig, length n
        Each vehicle's airframe (mission order).
    names : sequence of str, length n
        Vehicle names, for the impact records.
    initial_states : ndarray, shape (n, 13)
        Initial rigid-body states (on the floor, at rest).
    plant_dt_s : float
        Plant step, s.
    floor_z_m : float
        Floor height (ENU z), m.
    steps : int
        Plant steps per :meth:`advance` (the usual batch).
    catch_up_steps : int
        The other batch length :meth:`advance` can run.

    Attributes
    ----------
    states : ndarray, shape (n, 13)
        Rigid-body states now.
    thrusts_n : ndarray, shape (n, 4)
        Motor thrusts now (after the lag), N.
    on_ground : ndarray of bool, shape (n,)
    dv_enu_m_s : ndarray, shape (n, 3)
        Velocity change integrated over every step so far, floor contacts included, ENU (for the accelerometer:
        its mean acceleration over an interval is the change of this over the interval's length).
    impacts : list of GroundImpact
        Hard landings so far.
    step_count : int
        Plant steps taken so far.
    """

    def __init__(self, vehicles: Sequence[VehicleConfig], names: Sequence[str], initial_states: Array, *,
                 plant_dt_s: float, floor_z_m: float = 0.0, steps: int = BATCH_STEPS,
                 catch_up_steps: int = CATCH_UP_STEPS) -> None:
        self.plant_dt_s = float(plant_dt_s)
        self.steps = int(steps)
        self.catch_up_steps = int(catch_up_steps)
        self.names = tuple(names)
        self.floor_z_m = float(floor_z_m)
        groups: dict[VehicleConfig, list[int]] = {}  # vehicles of one airframe share one call
        for i, v in enumerate(vehicles):
            groups.setdefault(v, []).append(i)
        self._groups = {length: [(_compiled_batch(v, self.plant_dt_s, self.floor_z_m, length, len(idx)),
                                  _selector(idx)) for v, idx in groups.items()]
                        for length in {self.steps, self.catch_up_steps}}
        n = len(vehicles)
        self.states = np.array(initial_states, dtype=float).reshape(n, STATE_SIZE)
        self.thrusts_n = np.array([[v.motor_thrust_min_n] * INPUT_SIZE for v in vehicles], dtype=float)
        self.on_ground = self.states[:, 2] <= self.floor_z_m + 1e-9
        self.dv_enu_m_s = np.zeros((n, 3))
        self.impacts: list[GroundImpact] = []
        self.step_count = 0
        self._z = np.zeros((n, _Z_SIZE))

    def set_state(self, index: int, state: Array) -> None:
        """Put vehicle ``index`` in rigid-body state ``state`` (13,) (tests, fault injection)."""
        self.states[index] = state
        self.on_ground[index] = bool(state[2] <= self.floor_z_m + 1e-9)

    def advance(self, autopilots: Sequence[Autopilot], t0_s: float, steps: int | None = None) -> Array:
        """Run a batch of plant steps of every vehicle under its autopilot's :attr:`~Autopilot.command`.

        Each autopilot's rate-loop memory is read and written back.

        Parameters
        ----------
        autopilots : sequence of Autopilot, length n
            Mission order.
        t0_s : float
            World time at the start of the batch (for the impact records), s.
        steps : int, optional
            :attr:`steps` (the default) or :attr:`catch_up_steps`.

        Returns
        -------
        ndarray, shape (steps, n, 17)
            After each step: the rigid-body state (13) and the motor thrusts (4) of every vehicle.

        Raises
        ------
        ValueError
            If ``steps`` is neither batch length.
        """
        steps = self.steps if steps is None else int(steps)
        if steps not in self._groups:
            raise ValueError(f"batches are {sorted(self._groups)} steps long, not {steps}")
        n = len(autopilots)
        out = np.empty((steps, n, STATE_SIZE + INPUT_SIZE))
        z = self._z
        z[:, _X] = self.states
        z[:, _THRUST] = self.thrusts_n
        z[:, _ON_GROUND] = self.on_ground
        z[:, _MEMORY] = [ap.rate_memory for ap in autopilots]
        commands = np.array([ap.command for ap in autopilots]).T
        params = np.array([ap.rate_params for ap in autopilots]).T
        for fn, sel in self._groups[steps]:
            zs, extra = fn(z[sel].T, commands[:, sel], params[:, sel])
            count = zs.shape[1] // steps
            zs = zs.reshape(_Z_SIZE, steps, count, order="F")  # [row, step, vehicle of the group]
            extra = extra.reshape(_OUT_SIZE, steps, count, order="F")
            out[:, sel, :] = zs[:_MEMORY.start].transpose(1, 2, 0)
            memory = zs[_MEMORY, -1, :].T.tolist()
            names = self.names[sel] if isinstance(sel, slice) else [self.names[i] for i in sel]
            for ap, mem in zip(autopilots[sel] if isinstance(sel, slice) else [autopilots[i] for i in sel], memory,
                               strict=True):
                ap.rate_memory = np.array(mem)
            self.on_ground[sel] = zs[_ON_GROUND, -1, :] > 0.5
            self.dv_enu_m_s[sel] += extra[2:5].sum(axis=1).T * self.plant_dt_s
            if extra[0].max() > HARD_LANDING_M_S:
                for k, j in zip(*np.nonzero(extra[0] > HARD_LANDING_M_S), strict=True):
                    self.impacts.append(GroundImpact(t0_s + (k + 1) * self.plant_dt_s, names[j], float(extra[0, k, j]),
                                                     float(extra[1, k, j])))
        self.states = out[-1, :, _X].copy()
        self.thrusts_n = out[-1, :, _THRUST].copy()
        self.step_count += steps
        return out

