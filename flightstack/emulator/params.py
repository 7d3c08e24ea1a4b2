"""The emulated autopilot's parameters: every PX4 parameter the emulator honours, plus a few ``EMU_*`` switches.

Names, types, units and defaults follow PX4 (v1.14+) where a PX4 parameter exists; the ``EMU_*`` parameters are
the emulator's own. Values are exchanged with PX4's byte-wise encoding (see
:func:`flightstack.comms.mavlink.param_to_wire`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from flightstack.comms.mavlink import (
    PARAM_TYPE_FLOAT,
    PARAM_TYPE_INT32,
    MavlinkCodec,
    mav,
    param_id_text,
    param_to_wire,
)
from flightstack.errors import FlightstackError
from flightstack.model.quadrotor import GRAVITY_M_S2

ParamKind = Literal["int32", "float"]


class ParameterError(FlightstackError):
    """Unknown parameter name, wrong type or value outside the parameter's range."""


@dataclass(frozen=True)
class ParamSpec:
    """Definition of one parameter.

    Attributes
    ----------
    name : str
        At most 16 characters.
    kind : {'int32', 'float'}
        Wire type.
    default : float
        Default value.
    min, max : float
        Allowed range (inclusive).
    description : str
        Meaning and unit.
    """

    name: str
    kind: ParamKind
    default: float
    min: float
    max: float
    description: str


def _f(name: str, default: float, lo: float, hi: float, description: str) -> ParamSpec:
    return ParamSpec(name, "float", float(default), lo, hi, description)


def _i(name: str, default: int, lo: int, hi: int, description: str) -> ParamSpec:
    return ParamSpec(name, "int32", float(default), float(lo), float(hi), description)


def default_param_specs(*, system_id: int, thrust_model_factor: float, hover_thrust: float,
                        require_vision: bool = False, legacy_actuator: bool = False) -> tuple[ParamSpec, ...]:
    """The parameter table of one emulated vehicle.

    Parameters
    ----------
    system_id : int
        ``MAV_SYS_ID``.
    thrust_model_factor : float
        Default ``THR_MDL_FAC`` (the vehicle's true ESC/propeller curve, so that the defaults match the airframe).
    hover_thrust : float
        Default ``MPC_THR_HOVER`` (normalized collective that balances gravity).
    require_vision : bool
        Default of ``EMU_REQ_VISION``.
    legacy_actuator : bool
        Default of ``EMU_LEGACY_ACT``.

    Returns
    -------
    tuple of ParamSpec
        In the order of the parameter protocol's indices.
    """
    specs = [
        _i("MAV_SYS_ID", system_id, 1, 250, "MAVLink system id of this vehicle (takes effect on restart)"),
        _i("MAV_COMP_ID", 1, 1, 250, "MAVLink component id of the autopilot"),
        _i("MAV_TYPE", 2, 0, 50, "MAV_TYPE in HEARTBEAT; quad (2) fills offboard thrust, generic (0) ignores it"),
        _f("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "offboard loss timeout, s"),
        _i("COM_OBL_RC_ACT", 0, 0, 7, "offboard loss action: 0 position, 1 altitude, 2 stabilized (all hold "
                                      "without RC), 3 return, 4 land, 5 hold, 6 terminate, 7 disarm"),
        _f("COM_DISARM_LAND", 2.0, -1.0, 20.0, "auto-disarm this long after landing, s (<0: off)"),
        _f("COM_DISARM_PRFLT", 10.0, -1.0, 20.0, "auto-disarm if no takeoff this long after arming, s (<0: off)"),
        _f("THR_MDL_FAC", thrust_model_factor, 0.0, 1.0, "thrust curve factor f: rel = f x^2 + (1 - f) x"),
        _f("MPC_THR_HOVER", hover_thrust, 0.1, 0.8, "hover collective used by the position controller"),
        _f("MC_ROLLRATE_P", 0.15, 0.01, 0.5, "roll rate P gain"),
        _f("MC_ROLLRATE_I", 0.2, 0.0, 10.0, "roll rate I gain"),
        _f("MC_ROLLRATE_D", 0.003, 0.0, 0.01, "roll rate D gain"),
        _f("MC_ROLLRATE_FF", 0.0, 0.0, 1.0, "roll rate feed-forward"),
        _f("MC_ROLLRATE_K", 1.0, 0.01, 5.0, "roll rate controller gain (scales P, I, D)"),
        _f("MC_RR_INT_LIM", 0.3, 0.0, 1.0, "roll rate integrator limit"),
        _f("MC_PITCHRATE_P", 0.15, 0.01, 0.6, "pitch rate P gain"),
        _f("MC_PITCHRATE_I", 0.2, 0.0, 10.0, "pitch rate I gain"),
        _f("MC_PITCHRATE_D", 0.003, 0.0, 0.01, "pitch rate D gain"),
        _f("MC_PITCHRATE_FF", 0.0, 0.0, 1.0, "pitch rate feed-forward"),
        _f("MC_PITCHRATE_K", 1.0, 0.01, 5.0, "pitch rate controller gain"),
        _f("MC_PR_INT_LIM", 0.3, 0.0, 1.0, "pitch rate integrator limit"),
        _f("MC_YAWRATE_P", 0.2, 0.0, 0.6, "yaw rate P gain"),
        _f("MC_YAWRATE_I", 0.1, 0.0, 10.0, "yaw rate I gain"),
        _f("MC_YAWRATE_D", 0.0, 0.0, 0.01, "yaw rate D gain"),
        _f("MC_YAWRATE_FF", 0.0, 0.0, 1.0, "yaw rate feed-forward"),
        _f("MC_YAWRATE_K", 1.0, 0.01, 5.0, "yaw rate controller gain"),
        _f("MC_YR_INT_LIM", 0.3, 0.0, 1.0, "yaw rate integrator limit"),
        _f("MC_ROLL_P", 6.5, 0.0, 12.0, "roll attitude P gain, 1/s"),
        _f("MC_PITCH_P", 6.5, 0.0, 12.0, "pitch attitude P gain, 1/s"),
        _f("MC_YAW_P", 2.8, 0.0, 5.0, "yaw attitude P gain, 1/s"),
        _f("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "roll rate limit of the attitude controller, deg/s"),
        _f("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "pitch rate limit of the attitude controller, deg/s"),
        _f("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "yaw rate limit of the attitude controller, deg/s"),
        _f("MPC_XY_P", 0.95, 0.0, 2.0, "horizontal position P gain, 1/s"),
        _f("MPC_Z_P", 1.0, 0.0, 2.0, "vertical position P gain, 1/s"),
        _f("MPC_XY_VEL_P_ACC", 1.8, 1.2, 5.0, "horizontal velocity P gain, 1/s"),
        _f("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0, "vertical velocity P gain, 1/s"),
        _f("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "horizontal speed limit, m/s"),
        _f("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "climb speed limit, m/s"),
        _f("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "descent speed limit, m/s"),
        _f("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "tilt limit of the position controller, deg"),
        _f("MPC_LAND_SPEED", 0.7, 0.6, 2.0, "landing descent speed, m/s"),
        _f("MPC_TKO_SPEED", 1.5, 1.0, 5.0, "takeoff climb speed, m/s"),
        _f("MIS_TAKEOFF_ALT", 2.5, 0.0, 80.0, "takeoff altitude above home, m"),
        _i("EKF2_EV_CTRL", 15, 0, 15, "external vision fusion: bit 0 hpos, 1 vpos, 2 vel, 3 yaw"),
        _f("EKF2_EVP_NOISE", 0.1, 0.01, 10.0, "lower bound of the vision position noise, m"),
        _f("EKF2_EVA_NOISE", 0.1, 0.05, 10.0, "lower bound of the vision angle noise, rad"),
        _f("EKF2_EVP_GATE", 5.0, 1.0, 10.0, "vision position innovation gate, standard deviations"),
        _i("EMU_REQ_VISION", int(require_vision), 0, 1,
           "1: position estimate only from fused vision (mocap lab); 0: simulated position source (SITL)"),
        _f("EMU_EV_TOUT", 0.5, 0.05, 10.0, "position estimate lost this long after the last fused vision, s"),
        _i("EMU_LEGACY_ACT", int(legacy_actuator), 0, 1,
           "1: honour SET_ACTUATOR_CONTROL_TARGET (motor relative thrusts) like PX4 <= v1.13; 0: ignore, like now"),
    ]
    return tuple(specs)


class ParameterStore:
    """Current values of a parameter table, addressable by name or index.

    Parameters
    ----------
    specs : sequence of ParamSpec
        The table; names must be unique.
    """

    def __init__(self, specs: tuple[ParamSpec, ...]) -> None:
        self.specs = tuple(specs)
        self._index = {spec.name: i for i, spec in enumerate(self.specs)}
        if len(self._index) != len(self.specs):
            raise ParameterError("duplicate parameter names")
        self._values = [spec.default for spec in self.specs]

    def __len__(self) -> int:
        return len(self.specs)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def index(self, name: str) -> int:
        """Index of ``name``; raises :class:`ParameterError` if unknown."""
        try:
            return self._index[name]
        except KeyError:
            raise ParameterError(f"unknown parameter {name!r}") from None

    def spec(self, name: str) -> ParamSpec:
        """Definition of ``name``."""
        return self.specs[self.index(name)]

    def __getitem__(self, name: str) -> float:
        return self._values[self.index(name)]

    def get(self, name: str) -> float:
        """Current value of ``name`` (a float; INT32 values are whole numbers)."""
        return self[name]

    def value_at(self, index: int) -> tuple[ParamSpec, float]:
        """``(spec, value)`` of the parameter at ``index``."""
        if not 0 <= index < len(self.specs):
            raise ParameterError(f"parameter index {index} out of range 0..{len(self.specs) - 1}")
        return self.specs[index], self._values[index]

    def set(self, name: str, value: float) -> float:
        """Set ``name`` to ``value`` and return the stored value.

        Raises
        ------
        ParameterError
            Unknown name, a non-finite value, a fractional value for an INT32 or a value outside the range.
        """
        i = self.index(name)
        spec = self.specs[i]
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(f"{name}: not a finite number: {value!r}")
        if spec.kind == "int32":
            if value != round(value):
                raise ParameterError(f"{name}: INT32 parameter, got {value!r}")
            value = float(round(value))
        if not spec.min <= value <= spec.max:
            raise ParameterError(f"{name}: {value:g} outside {spec.min:g}..{spec.max:g}")
        self._values[i] = value
        return value


def hover_collective(mass_kg: float, motor_thrust_max_n: float) -> float:
    """Normalized collective (relative thrust per motor) that balances gravity: ``m g / (4 T_max)``."""
    return mass_kg * GRAVITY_M_S2 / (4.0 * motor_thrust_max_n)


# --------------------------------------------------------------------------------------------------------------------
# The MAVLink parameter protocol


def param_value_message(codec: MavlinkCodec, params: ParameterStore, index: int) -> Any:
    """``PARAM_VALUE`` of the parameter at ``index``: its value in PX4's byte-wise wire encoding."""
    spec, value = params.value_at(index)
    kind = PARAM_TYPE_INT32 if spec.kind == "int32" else PARAM_TYPE_FLOAT
    return codec.mav.param_value_encode(spec.name.encode("ascii"), param_to_wire(value, kind), kind, len(params), index)


def param_error_message(codec: MavlinkCodec, request: Any, name: str, index: int, error: int) -> Any:
    """``PARAM_ERROR`` answering ``request`` (a ``PARAM_REQUEST_READ`` or ``PARAM_SET``) about parameter ``name``."""
    return codec.mav.param_error_encode(request.get_srcSystem(), request.get_srcComponent(),
                                        name.encode("ascii", errors="replace")[:16], index, error)


def param_read_reply(codec: MavlinkCodec, params: ParameterStore, request: Any) -> Any:
    """The answer to ``PARAM_REQUEST_READ``: the value by name (index -1) or by index, else ``PARAM_ERROR``."""
    name = param_id_text(request.param_id)
    index = int(request.param_index)
    if index < 0:
        if name not in params:
            return param_error_message(codec, request, name, index, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)
        index = params.index(name)
    elif index >= len(params):
        return param_error_message(codec, request, name, index, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)
    return param_value_message(codec, params, index)
