"""PX4-like flight control of the emulated autopilot: thrust curve, allocation, rate, attitude and position loops.

These are small stand-ins for PX4's ``mc_rate_control``, ``control_allocator``, ``mc_att_control`` and
``mc_pos_control``, with PX4's parameter names and units, written for the emulator (not ports of PX4 code):

- :class:`MotorModel`: PX4's relative thrust -> newtons through the curves of :mod:`flightstack.model.motors`.
- :class:`Mixer`: normalized collective + FRD torque -> per-motor relative thrust, PX4 quad-X order, with
  roll/pitch-before-yaw desaturation and motor saturation.
- :func:`rate_loop_expression`: the attitude loop (quaternion error -> body-rate setpoint, ``MC_*_P``,
  ``MC_*RATE_MAX``), the rate PID per FRD axis (``MC_*RATE_P/I/D/FF/K``, integrator limits), the mixer and the
  thrust curve, one plant step, as CasADi expressions; :func:`compiled_rate_loop` is it in generated C (the
  emulator's physics runs the same expressions fused with the plant, :mod:`flightstack.emulator.physics`).
- :func:`position_control`: position/velocity -> collective and attitude setpoint (``MPC_*``).

Inside, world vectors are ENU and body vectors FLU, except the rate loop, which works in FRD like PX4.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack import frames
from flightstack.config import VehicleConfig
from flightstack.control.codegen import build_function, source_digest
from flightstack.model.motors import thrust_for_rel_thrust, thrust_on_curve
from flightstack.model.quadrotor import GRAVITY_M_S2, allocation_matrix

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MotorModel:
    """The physical ESC + motor + propeller: output ``x`` -> thrust, with the vehicle's true curve factor.

    Attributes
    ----------
    thrust_min_n, thrust_max_n : float
        Thrust at ``x = 0`` and ``x = 1``, N.
    true_factor : float
        The real curve factor of the propulsion (``VehicleConfig.thrust_model_factor``); PX4's ``THR_MDL_FAC``
        may differ from it, which is what a mis-set parameter does on a real vehicle.
    """

    thrust_min_n: float
    thrust_max_n: float
    true_factor: float

    @classmethod
    def for_vehicle(cls, vehicle: VehicleConfig) -> MotorModel:
        """The motors of ``vehicle``."""
        return cls(vehicle.motor_thrust_min_n, vehicle.motor_thrust_max_n, vehicle.thrust_model_factor)

    def thrust_n(self, rel_thrust_cmd: ArrayLike, param_factor: float) -> Array:
        """Thrust each motor produces for the relative thrusts PX4 commands, N, shape (4,).

        Parameters
        ----------
        rel_thrust_cmd : array_like, shape (4,)
            Relative thrust commands in [0, 1] (after allocation).
        param_factor : float
            ``THR_MDL_FAC``: PX4 inverts this curve to get the outputs.
        """
        return thrust_for_rel_thrust(rel_thrust_cmd, param_factor=param_factor, true_factor=self.true_factor,
                                     thrust_min_n=self.thrust_min_n, thrust_max_n=self.thrust_max_n)


class Mixer:
    """Control allocation for the PX4 quad X: collective and normalized FRD torques -> motor relative thrusts.

    Parameters
    ----------
    vehicle : VehicleConfig
        Geometry and thrust range.

    Notes
    -----
    The torque columns are the pseudo-inverse of the FRD torque effectiveness, normalized so that a unit roll or
    pitch command moves each motor by ``1/sqrt(2)`` and a unit yaw command by 1 (PX4's normalization of a
    symmetric quad). Roll and pitch have priority: their spread is scaled into [0, 1] and the collective shifted to
    fit; yaw then gets what headroom remains. The allocation is a CasADi expression (:meth:`expression`), the one
    the emulator's generated rate loop runs; :meth:`allocate` evaluates it for one command.
    """

    def __init__(self, vehicle: VehicleConfig) -> None:
        span = vehicle.motor_thrust_max_n - vehicle.motor_thrust_min_n
        effectiveness = frames.FLU_TO_FRD_SIGNS[:, None] * allocation_matrix(vehicle)[1:4] * span  # (3, 4)
        mix = np.linalg.pinv(effectiveness)  # (4, 3)
        n = mix.shape[0]
        scale = np.array([
            math.sqrt(float(np.sum(mix[:, 0] ** 2)) / (n / 2.0)),
            math.sqrt(float(np.sum(mix[:, 1] ** 2)) / (n / 2.0)),
            math.sqrt(float(np.sum(mix[:, 2] ** 2)) / n),
        ])
        self.mix = mix / scale  # (4, 3): relative thrust per unit normalized torque
        #: Physical FRD torque (N m) per unit normalized torque command, for reference and tests.
        self.torque_per_unit_n_m = np.diag(effectiveness @ self.mix)
        self._allocate_fn: Any = None

    def expression(self, collective: Any, torque_frd: Any) -> tuple[Any, Any]:
        """The allocation as CasADi expressions.

        Parameters
        ----------
        collective : casadi.SX, scalar
            Normalized collective thrust (clipped to [0, 1] here).
        torque_frd : casadi.SX, shape (3,)
            Normalized roll, pitch, yaw torque commands (FRD), clipped to [-1, 1] here.

        Returns
        -------
        rel_thrust : casadi.SX, shape (4,)
            Relative thrust of each motor in [0, 1], PX4 motor order.
        saturated : casadi.SX, scalar
            1 where the torque could not be delivered in full (the rate integrators freeze), else 0.
        """
        import casadi as ca

        tau = ca.fmin(ca.fmax(torque_frd, -1.0), 1.0)
        c = ca.fmin(ca.fmax(collective, 0.0), 1.0)
        rp = ca.mtimes(ca.DM(self.mix[:, :2]), tau[0:2])
        spread = ca.mmax(rp) - ca.mmin(rp)
        rp = ca.if_else(spread > 1.0, rp / spread, rp)
        u = c + rp
        high, low = ca.mmax(u) - 1.0, ca.mmin(u)
        u = ca.if_else(high > 0.0, u - high, ca.if_else(low < 0.0, u - low, u))
        yaw = ca.DM(self.mix[:, 2]) * tau[2]
        k = ca.SX(1.0)
        for i in range(4):
            room = ca.if_else(yaw[i] > 1e-12, (1.0 - u[i]) / yaw[i],
                              ca.if_else(yaw[i] < -1e-12, -u[i] / yaw[i], 1.0))
            k = ca.fmin(k, room)
        k = ca.fmax(k, 0.0)
        saturated = ca.logic_or(ca.logic_or(spread > 1.0, ca.logic_or(high > 0.0, low < 0.0)), k < 1.0)
        return ca.fmin(ca.fmax(u + k * yaw, 0.0), 1.0), saturated

    def allocate(self, collective: float, torque_frd: ArrayLike) -> tuple[Array, bool]:
        """Relative thrust of each motor for one command (evaluates :meth:`expression`).

        Parameters
        ----------
        collective : float
            Normalized collective thrust in [0, 1] (non-finite: 0).
        torque_frd : array_like, shape (3,)
            Normalized roll, pitch, yaw torque commands (FRD), nominally in [-1, 1] (non-finite: 0).

        Returns
        -------
        rel_thrust : ndarray, shape (4,)
            In [0, 1], PX4 motor order.
        saturated : bool
            Whether the torque could not be delivered in full.
        """
        if self._allocate_fn is None:
            import casadi as ca

            c, tau = ca.SX.sym("c"), ca.SX.sym("tau", 3)
            self._allocate_fn = ca.Function("mix", [c, tau], list(self.expression(c, tau)))
        c = float(collective) if math.isfinite(collective) else 0.0
        rel, saturated = self._allocate_fn(c, np.nan_to_num(np.asarray(torque_frd, dtype=float)))
        return np.asarray(rel, dtype=float).reshape(4), bool(float(saturated))


#: The rate loop's memory, one vehicle: the integrator (3, FRD), the previous body rate (3, FRD), whether that is
#: set (1) and whether the mixer saturated in the previous step (1).
RATE_LOOP_STATE_SIZE = 8
#: The command the flight logic hands the rate loop (:func:`inner_command`).
INNER_COMMAND_SIZE = 17
#: The rate loop's parameters (:func:`rate_loop_params`): ``THR_MDL_FAC``, then ``P, I, D, FF, K`` and the
#: integrator limit, each per FRD axis, then the attitude gains ``MC_*_P`` and the rate limits (rad/s).
RATE_PARAM_SIZE = 25
_RATE_PARAM_NAMES = (("MC_ROLLRATE_P", "MC_PITCHRATE_P", "MC_YAWRATE_P"),
                     ("MC_ROLLRATE_I", "MC_PITCHRATE_I", "MC_YAWRATE_I"),
                     ("MC_ROLLRATE_D", "MC_PITCHRATE_D", "MC_YAWRATE_D"),
                     ("MC_ROLLRATE_FF", "MC_PITCHRATE_FF", "MC_YAWRATE_FF"),
                     ("MC_ROLLRATE_K", "MC_PITCHRATE_K", "MC_YAWRATE_K"),
                     ("MC_RR_INT_LIM", "MC_PR_INT_LIM", "MC_YR_INT_LIM"))


def rate_loop_params(params: Mapping[str, float]) -> Array:
    """The rate loop's parameter vector from the autopilot's parameters, shape (RATE_PARAM_SIZE,)."""
    attitude = [params["MC_ROLL_P"], params["MC_PITCH_P"], params["MC_YAW_P"]]
    rate_max = np.radians([params["MC_ROLLRATE_MAX"], params["MC_PITCHRATE_MAX"], params["MC_YAWRATE_MAX"]])
    return np.array([params["THR_MDL_FAC"], *(params[name] for group in _RATE_PARAM_NAMES for name in group),
                     *attitude, *rate_max])


def inner_command(*, armed: bool, actuator: bool, rate_sp_frd: ArrayLike, collective: float,
                  rel_thrust: ArrayLike, landed: bool, q_sp_enu_flu: ArrayLike | None = None,
                  yaw_rate_ff_frd: float = 0.0) -> Array:
    """The command vector of the rate loop, shape (INNER_COMMAND_SIZE,); non-finite entries become 0.

    Parameters
    ----------
    armed : bool
        Motors spin; disarmed, they get their minimum thrust and the loop's memory is cleared.
    actuator : bool
        ``rel_thrust`` goes to the motors as it is (legacy actuator setpoints); the rate loop is bypassed.
    rate_sp_frd : array_like, shape (3,)
        Body-rate setpoint, FRD, rad/s.
    collective : float
        Normalized collective thrust, [0, 1].
    rel_thrust : array_like, shape (4,)
        Relative thrust per motor for ``actuator``.
    landed : bool
        The integrators are frozen on the ground.
    q_sp_enu_flu : array_like, shape (4,), optional
        An attitude setpoint (FLU -> ENU): the attitude loop turns it into the rate setpoint at every plant step,
        plus ``yaw_rate_ff_frd`` (rad/s) about the FRD z axis; ``rate_sp_frd`` is then not used.
    """
    q_sp = [1.0, 0.0, 0.0, 0.0] if q_sp_enu_flu is None else np.asarray(q_sp_enu_flu, dtype=float).reshape(4).tolist()
    values = [float(armed), float(actuator), *np.asarray(rate_sp_frd, dtype=float).reshape(3).tolist(),
              float(collective), *np.asarray(rel_thrust, dtype=float).reshape(4).tolist(), float(landed),
              float(q_sp_enu_flu is not None), *q_sp, float(yaw_rate_ff_frd)]
    return np.array([v if math.isfinite(v) else 0.0 for v in values])


def _attitude_rates_frd(q_enu_flu: Any, q_sp_enu_flu: Any, gains: Any, rate_max: Any, yaw_rate_ff: Any,
                        signs: Any) -> Any:
    """Body-rate setpoint (FRD) that turns ``q`` towards ``q_sp``: P control on the body-frame quaternion error."""
    import casadi as ca

    w, x, y, z = q_enu_flu[0], q_enu_flu[1], q_enu_flu[2], q_enu_flu[3]
    sw, sx, sy, sz = q_sp_enu_flu[0], q_sp_enu_flu[1], q_sp_enu_flu[2], q_sp_enu_flu[3]
    # conj(q) ⊗ q_sp
    ew = w * sw + x * sx + y * sy + z * sz
    err = ca.vertcat(w * sx - x * sw - y * sz + z * sy, w * sy + x * sz - y * sw - z * sx,
                     w * sz - x * sy + y * sx - z * sw)
    err = ca.if_else(ew < 0.0, -err, err)
    rates = signs * (2.0 * gains * err) + ca.vertcat(0.0, 0.0, yaw_rate_ff)
    return ca.fmin(ca.fmax(rates, -rate_max), rate_max)


def rate_loop_expression(vehicle: VehicleConfig, plant_dt_s: float, memory: Any, command: Any, state: Any,
                         params: Any) -> tuple[Any, Any]:
    """One step of PX4's rate loop, mixer and thrust curve as CasADi expressions.

    With an attitude setpoint, the rate setpoint is ``2 MC_*_P q_err[1:4]`` (the body-frame quaternion error, on
    its short side), in FRD, plus the yaw-rate feed-forward, clipped to the rate limits. Then
    ``torque = K (P e + I_int - D d(omega)/dt) + FF omega_sp`` per FRD axis; the integral of ``K I e`` is bounded
    by the integrator limit and frozen while the mixer saturated in the previous step or the vehicle is landed.
    Disarmed, the motors get their minimum thrust and the memory is cleared; with actuator setpoints the relative
    thrusts bypass the loop (its memory is kept).

    Parameters
    ----------
    vehicle : VehicleConfig
        Mixer geometry and motor curve.
    plant_dt_s : float
        Step, s.
    memory : casadi.SX, shape (RATE_LOOP_STATE_SIZE,)
    command : casadi.SX, shape (INNER_COMMAND_SIZE,)
    state : casadi.SX, shape (13,)
        Rigid-body state (the attitude and the body rates, FLU, are used).
    params : casadi.SX, shape (RATE_PARAM_SIZE,)

    Returns
    -------
    motor_thrust_n : casadi.SX, shape (4,)
        Commanded thrust of each motor, N.
    memory : casadi.SX, shape (RATE_LOOP_STATE_SIZE,)
        The memory after the step.
    """
    import casadi as ca

    motors = MotorModel.for_vehicle(vehicle)
    armed, actuator, collective = command[0], command[1], command[5]
    rel_direct, landed, attitude_mode, q_sp, yaw_ff = command[6:10], command[10], command[11], command[12:16], \
        command[16]
    integral, prev_rate, has_prev, saturated = memory[0:3], memory[3:6], memory[6], memory[7]
    p_gain, i_gain, d_gain, ff_gain, k_gain, int_lim, att_gain, rate_max = (params[1 + 3 * j:4 + 3 * j]
                                                                            for j in range(8))
    signs = ca.DM(frames.FLU_TO_FRD_SIGNS)
    rate_sp = ca.if_else(attitude_mode > 0.5,
                         _attitude_rates_frd(state[6:10], q_sp, att_gain, rate_max, yaw_ff, signs),
                         command[2:5])
    rate = signs * state[10:13]
    err = rate_sp - rate
    rate_dot = ca.if_else(has_prev > 0.5, (rate - prev_rate) / plant_dt_s, ca.DM.zeros(3))
    torque = k_gain * (p_gain * err - d_gain * rate_dot) + integral + ff_gain * rate_sp
    stepped = ca.fmin(ca.fmax(integral + k_gain * i_gain * err * plant_dt_s, -int_lim), int_lim)
    freeze = ca.logic_or(saturated > 0.5, landed > 0.5)
    mixed, mixer_saturated = Mixer(vehicle).expression(collective, torque)
    looped = ca.vertcat(ca.if_else(freeze, integral, stepped), rate, 1.0, mixer_saturated)
    memory_next = ca.if_else(armed > 0.5, ca.if_else(actuator > 0.5, memory, looped), ca.DM.zeros(8))
    rel = ca.if_else(actuator > 0.5, ca.fmin(ca.fmax(rel_direct, 0.0), 1.0), mixed)
    thrust = thrust_on_curve(rel, params[0], motors.true_factor, motors.thrust_min_n, motors.thrust_max_n)
    motor_thrust = ca.if_else(armed > 0.5, thrust, ca.DM.ones(4) * motors.thrust_min_n)
    return motor_thrust, memory_next


def rate_loop_key(vehicle: VehicleConfig, plant_dt_s: float) -> str:
    """What the generated rate loop of ``vehicle`` depends on (a :func:`build_function` key part)."""
    here = Path(__file__).resolve()
    return "|".join([repr(vehicle), repr(float(plant_dt_s)),
                     source_digest([here, here.parents[1] / "model" / "motors.py", here.parents[1] / "frames.py"])])


@functools.lru_cache(maxsize=16)
def compiled_rate_loop(vehicle: VehicleConfig, plant_dt_s: float) -> Callable[..., list[Array]]:
    """One step of :func:`rate_loop_expression` as generated C (built once per vehicle and step, cached on disk).

    Returns
    -------
    callable
        ``f(memory (8,), command (17,), state (13,), params (25,)) -> [motor_thrust_n (4, 1), memory (8, 1)]``;
        the outputs are buffers overwritten by the next call.
    """
    import casadi as ca

    def make() -> Any:
        memory, command = ca.SX.sym("memory", RATE_LOOP_STATE_SIZE), ca.SX.sym("command", INNER_COMMAND_SIZE)
        state, params = ca.SX.sym("state", 13), ca.SX.sym("params", RATE_PARAM_SIZE)
        thrust, memory_next = rate_loop_expression(vehicle, plant_dt_s, memory, command, state, params)
        return ca.Function("fs_emu_rate_loop", [memory, command, state, params], [thrust, memory_next])

    fn, _ = build_function(make, rate_loop_key(vehicle, plant_dt_s), "fs_emu_rate_loop",
                           [(RATE_LOOP_STATE_SIZE, 1), (INNER_COMMAND_SIZE, 1), (13, 1), (RATE_PARAM_SIZE, 1)],
                           [(4, 1), (RATE_LOOP_STATE_SIZE, 1)])
    return fn


@dataclass(frozen=True)
class PositionGains:
    """Position-loop settings (PX4 ``MPC_*`` in SI units)."""

    pos_p: Array  # (3,) 1/s, [xy, xy, z]
    vel_p: Array  # (3,) 1/s
    vel_max_xy_m_s: float
    vel_max_up_m_s: float
    vel_max_down_m_s: float
    tilt_max_rad: float
    hover_thrust: float


def position_control(pos_enu_m: Array, vel_enu_m_s: Array, pos_sp_enu_m: Array | None,
                     vel_ff_enu_m_s: Array | None, acc_ff_enu_m_s2: Array | None, yaw_sp_enu_rad: float,
                     gains: PositionGains) -> tuple[float, Array]:
    """Cascaded P position / P velocity control to a collective and an attitude setpoint.

    Parameters
    ----------
    pos_enu_m, vel_enu_m_s : ndarray, shape (3,)
        Estimated position and velocity, ENU.
    pos_sp_enu_m : ndarray, shape (3,) or None
        Position setpoint (``None``: velocity control only).
    vel_ff_enu_m_s, acc_ff_enu_m_s2 : ndarray, shape (3,) or None
        Velocity setpoint / feed-forward and acceleration feed-forward, ENU.
    yaw_sp_enu_rad : float
        Heading setpoint, ENU (about +z from east).
    gains : PositionGains

    Returns
    -------
    collective : float
        Normalized collective in [0, 1].
    q_sp_enu_flu : ndarray, shape (4,)
        Attitude setpoint, FLU -> ENU.
    """
    vel_sp = np.zeros(3) if vel_ff_enu_m_s is None else np.array(vel_ff_enu_m_s, dtype=float)
    if pos_sp_enu_m is not None:
        vel_sp = vel_sp + gains.pos_p * (pos_sp_enu_m - pos_enu_m)
    speed_xy = math.hypot(vel_sp[0], vel_sp[1])
    if speed_xy > gains.vel_max_xy_m_s:
        vel_sp[0:2] *= gains.vel_max_xy_m_s / speed_xy
    vel_sp[2] = float(np.clip(vel_sp[2], -gains.vel_max_down_m_s, gains.vel_max_up_m_s))
    acc_sp = gains.vel_p * (vel_sp - vel_enu_m_s)
    if acc_ff_enu_m_s2 is not None:
        acc_sp = acc_sp + acc_ff_enu_m_s2
    # Thrust vector in units of normalized collective (hover_thrust balances g).
    thrust = gains.hover_thrust * (acc_sp + np.array([0.0, 0.0, GRAVITY_M_S2])) / GRAVITY_M_S2
    thrust[2] = max(thrust[2], 0.1 * gains.hover_thrust)
    horizontal = math.hypot(thrust[0], thrust[1])
    max_horizontal = thrust[2] * math.tan(gains.tilt_max_rad)
    if horizontal > max_horizontal:
        thrust[0:2] *= max_horizontal / horizontal
    collective = float(np.clip(np.linalg.norm(thrust), 0.0, 1.0))
    body_z = thrust / np.linalg.norm(thrust)
    heading = np.array([math.cos(yaw_sp_enu_rad), math.sin(yaw_sp_enu_rad), 0.0])
    body_y = np.cross(body_z, heading)
    body_y /= np.linalg.norm(body_y)
    body_x = np.cross(body_y, body_z)
    q_sp = frames.rotmat_to_quat(np.column_stack([body_x, body_y, body_z]))
    return collective, q_sp
