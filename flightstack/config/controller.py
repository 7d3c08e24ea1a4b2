"""The controller section of a mission (:class:`ControllerConfig`: the NMPC, its barrier and its detection ranges),
its profiles, and the paper's bounds that ``auto`` detection ranges resolve to."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from flightstack import bounds
from flightstack.config.rules import (
    _NON_NEGATIVE,
    _POSITIVE,
    _RANGE,
    _RATIO_TOLERANCE,
    _WEIGHTS3,
    _WEIGHTS4,
    ConfigError,
    _Flag,
    _Number,
    _rule,
    _Section,
    _Text,
    _Validated,
)

__all__ = ["CONTROLLER_PROFILES", "DEADLOCK_MODES", "DETECTION_RANGE_KEYS", "RELATIVE_VELOCITY_MODES",
           "ControllerConfig", "WeightsConfig", "auto_detection_ranges", "parse_detection_range"]

#: Allowed ``controller.deadlock`` values (see :mod:`flightstack.control.deadlock`).
DEADLOCK_MODES = ("detect", "right_hand", "off")
RELATIVE_VELOCITY_MODES = ("conservative", "exact")
#: ``controller.profile`` values and the settings each gives the keys a mission leaves out: ``default``, the
#: flightstack controller (the true relative velocity in the barrier, deadlock detection, a 5 cm barrier margin);
#: ``paper``, exactly the paper's formulation.
CONTROLLER_PROFILES: Mapping[str, Mapping[str, Any]] = MappingProxyType({
    "default": MappingProxyType({"relative_velocity": "exact", "deadlock": "detect", "barrier_margin_m": 0.05,
                                 "ecbf_first_node": False, "acceleration_limit": False}),
    "paper": MappingProxyType({"relative_velocity": "conservative", "deadlock": "off", "barrier_margin_m": 0.0,
                               "ecbf_first_node": True, "acceleration_limit": True}),
})
#: The controller's two detection-range keys (each a number or ``auto``).
DETECTION_RANGE_KEYS = ("detection_range_quad_m", "detection_range_obstacle_m")


@dataclass(frozen=True)
class WeightsConfig(_Validated):
    """Diagonal weights of the NMPC's quadratic tracking cost (all >= 0).

    Attributes
    ----------
    position : tuple of 3 float
        Position error weights, x y z (ENU).
    velocity : tuple of 3 float
        Velocity error weights.
    attitude : tuple of 4 float
        Quaternion error weights, w x y z.
    body_rate : tuple of 3 float
        Body rate weights (FLU).
    thrust : float
        Weight of each motor thrust's deviation from hover thrust.
    terminal_factor : float
        Terminal state weight = ``terminal_factor`` times the stage state weight.
    """

    position: tuple[float, float, float] = field(default=(10.0, 10.0, 40.0), metadata=_rule(_WEIGHTS3))
    velocity: tuple[float, float, float] = field(default=(1.0, 1.0, 1.0), metadata=_rule(_WEIGHTS3))
    attitude: tuple[float, float, float, float] = field(default=(5.0, 5.0, 5.0, 5.0), metadata=_rule(_WEIGHTS4))
    body_rate: tuple[float, float, float] = field(default=(0.1, 0.1, 0.1), metadata=_rule(_WEIGHTS3))
    thrust: float = field(default=0.5, metadata=_rule(_NON_NEGATIVE))
    terminal_factor: float = field(default=2.0, metadata=_rule(_NON_NEGATIVE))


def _range_text(range_m: float) -> str:
    """A detection range as a mission file would write it: ``'inf'``, ``'3.9'``, ``'4'``."""
    if math.isinf(range_m):
        return "inf"
    text = repr(float(range_m))
    return text[:-2] if text.endswith(".0") else text


@dataclass(frozen=True)
class ControllerConfig(_Validated):
    """Settings of the ECBF-NMPC (paper, section V).

    Attributes
    ----------
    horizon_s, dt_s : float
        Prediction horizon and its discretization step, s; ``horizon_s / dt_s`` is an integer (:attr:`n_intervals`).
    rate_hz : float
        Control loop rate, Hz.
    alpha1, alpha2 : float
        ECBF gains (1/s^2, 1/s); ``alpha2^2 >= 4 alpha1`` so that ``l^2 + alpha2 l + alpha1`` has real negative
        roots (Theorem 1).
    safety_distance_quad_m, safety_distance_obstacle_m : float
        ``d_s`` between quadrotors and ``d_so`` to obstacles, m (surface to surface).
    profile : str
        ``'default'`` (the flightstack controller) or ``'paper'`` (exactly the paper's formulation): the values of
        ``relative_velocity``, ``deadlock`` and ``barrier_margin_m`` where the mission leaves them out
        (:data:`CONTROLLER_PROFILES`). Built with ``None`` for one of those keys, the key takes the profile's value.
    barrier_margin_m : float
        Constraint tightening beyond the paper, m (profile ``default``: 0.05; ``paper``: 0): the NMPC's barriers
        keep ``D + margin`` instead of ``D``, to absorb what its model leaves out (the barrier is enforced at the
        shooting nodes only, neighbours are predicted at constant velocity, the motors lag). Violations are still
        counted against ``D``.
    v_max_m_s, a_max_m_s2 : float
        Speed and acceleration limits, m/s and m/s^2: the reference never exceeds them, and the plan keeps the
        speed limit (softened) and, with ``acceleration_limit``, the acceleration limit.
    acceleration_limit : bool
        Whether the plan keeps ``|a| <= a_max_m_s2`` at every interval (softened like the speed limit, with which it
        shares a slack; ``a`` is the vehicle's acceleration under the interval's thrusts). Profile ``paper``: true,
        the assumption the paper's detection-range bounds are derived with. Profile ``default``: false, the vehicle
        may brake as hard as its motors and tilt limit allow.
    detection_range_quad_m, detection_range_obstacle_m : float
        Resolved detection ranges ``R_d`` and ``R_do``, m (``math.inf``: no limit).
    detection_range_quad_spec, detection_range_obstacle_spec : str
        What the file said: ``'auto'``, ``'inf'`` or the number as text. Built in code without a spec, the spec is
        the number's text.
    max_constraints : int
        Number of ECBF constraint slots of the NMPC, 1..64.
    max_sqp_iterations : int
        Trust-region SQP iterations per control step, 1..20 (see :mod:`flightstack.control.nmpc`; the paper uses
        acados' one-iteration SQP-RTI). The default 2 gives a rejected first step a second chance.
    trust_region_min_n : float
        Smallest trust radius of the SQP's thrust step, N per motor and interval (the radius shrinks after a
        rejected step and grows after good ones). Over a 1 s horizon even small differential thrusts tilt the
        vehicle far, so a floor much above the linearization's accurate range leaves every step rejected and the
        previous plan replayed; ``flightstack bench nmpc --set trust_region_min_n=0.05`` shows the difference.
    ecbf_nodes : int or None
        Shooting nodes up to ``ecbf_nodes`` carry the ECBF constraints (at most ``n_intervals - 1``); ``None`` (the
        default, as in the paper) puts them on every node that has an input.
    ecbf_first_node : bool
        Whether node 0 (the measured state under the input applied now) carries the ECBF too, as in the paper
        (profile ``paper``: true). Profile ``default``: false, the barrier starts at node 1. At node 0 only the
        collective thrust moves ``G`` (the attitude is the measured one), and with motor setpoints
        (``--setpoints actuator``) the row's demands on it drove the lab mission's vehicles out of the flight
        envelope (braking fallback, one collision) where the rate setpoints and node 1 onwards flew it clean.
    ecbf : bool
        ``False`` removes the barrier constraints (tests use it to show that the barrier keeps vehicles apart).
    deadlock : str
        ``'detect'`` (profile ``default``): a vehicle detected as stuck (slow, behind its reference, a barrier
        close) side-steps to a temporary goal to its right, and again from there while it stays stuck
        (:mod:`flightstack.control.deadlock`); ``'off'`` (profile ``paper``): the paper's controller as published;
        ``'right_hand'``: each vehicle shifts its own reference to the right of entities in its way, to break
        head-on stand-offs without communication.
    relative_velocity : str
        ``'exact'`` (profile ``default``: the true relative velocity in the barrier's first derivative) or
        ``'conservative'`` (profile ``paper``: ``v~ = -|v_rel| p_rel / |p_rel|``); :mod:`flightstack.control.ecbf`.
    weights : WeightsConfig
        Cost weights.
    """

    horizon_s: float = field(default=1.0, metadata=_rule(_POSITIVE))
    dt_s: float = field(default=0.1, metadata=_rule(_POSITIVE))
    rate_hz: float = field(default=100.0, metadata=_rule(_POSITIVE))
    alpha1: float = field(default=36.0, metadata=_rule(_POSITIVE))
    alpha2: float = field(default=22.0, metadata=_rule(_POSITIVE))
    safety_distance_quad_m: float = field(default=0.4, metadata=_rule(_NON_NEGATIVE))
    safety_distance_obstacle_m: float = field(default=0.2, metadata=_rule(_NON_NEGATIVE))
    profile: str = field(default="default", metadata=_rule(_Text(tuple(CONTROLLER_PROFILES))))
    barrier_margin_m: float = field(default=None, metadata=_rule(_Number(ge=0.0, none_ok=True)))  # type: ignore[assignment]
    v_max_m_s: float = field(default=1.5, metadata=_rule(_POSITIVE))
    a_max_m_s2: float = field(default=2.0, metadata=_rule(_POSITIVE))
    acceleration_limit: bool = field(default=None, metadata=_rule(_Flag(none_ok=True)))  # type: ignore[assignment]
    detection_range_quad_m: float = field(default=math.inf, metadata=_rule(_RANGE))
    detection_range_obstacle_m: float = field(default=math.inf, metadata=_rule(_RANGE))
    detection_range_quad_spec: str = field(default='', metadata=_rule(_Text(empty_ok=True), yaml_key=False))
    detection_range_obstacle_spec: str = field(default='', metadata=_rule(_Text(empty_ok=True), yaml_key=False))
    max_constraints: int = field(default=30, metadata=_rule(_Number(integer=True, ge=1, le=64)))
    max_sqp_iterations: int = field(default=2, metadata=_rule(_Number(integer=True, ge=1, le=20)))
    trust_region_min_n: float = field(default=0.002, metadata=_rule(_Number(gt=0.0, le=1.0)))
    ecbf_nodes: int | None = field(default=None, metadata=_rule(_Number(integer=True, ge=1, le=1000, none_ok=True)))
    ecbf_first_node: bool = field(default=None, metadata=_rule(_Flag(none_ok=True)))  # type: ignore[assignment]
    ecbf: bool = field(default=True, metadata=_rule(_Flag()))
    deadlock: str = field(default=None, metadata=_rule(_Text(DEADLOCK_MODES, none_ok=True)))  # type: ignore[assignment]
    relative_velocity: str = field(default=None,  # type: ignore[assignment]
                                   metadata=_rule(_Text(RELATIVE_VELOCITY_MODES, none_ok=True)))
    weights: WeightsConfig = field(default_factory=WeightsConfig, metadata=_rule(_Section(WeightsConfig)))

    @property
    def n_intervals(self) -> int:
        """Number of NMPC intervals, ``horizon_s / dt_s``."""
        return round(self.horizon_s / self.dt_s)

    def _check(self) -> None:
        for key, value in CONTROLLER_PROFILES[self.profile].items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        ratio = self.horizon_s / self.dt_s
        if round(ratio) < 1 or abs(ratio - round(ratio)) > _RATIO_TOLERANCE:
            raise ConfigError("horizon_s is not a whole number of dt_s steps", key_path="dt_s", value=self.dt_s,
                              allowed=f"a step that divides horizon_s = {self.horizon_s:g} s into an integer number "
                                      f"of intervals (horizon_s / dt_s = {ratio:.9g})")
        if self.ecbf_nodes is not None and self.ecbf_nodes > round(ratio) - 1:
            raise ConfigError("ecbf_nodes is beyond the horizon", key_path="ecbf_nodes", value=self.ecbf_nodes,
                              allowed=f"1 .. n_intervals - 1 = {round(ratio) - 1} (the last node has no input)")
        if self.alpha2**2 < 4.0 * self.alpha1:
            raise ConfigError(
                f"l^2 + alpha2 l + alpha1 has complex roots (alpha2^2 = {self.alpha2**2:g} < 4 alpha1 = "
                f"{4.0 * self.alpha1:g})", key_path="alpha2", value=self.alpha2,
                allowed=f"alpha2 >= 2 sqrt(alpha1) = {2.0 * math.sqrt(self.alpha1):.6g}, so that both roots are real "
                        "and negative (Theorem 1 needs real p_k > 0)")
        for key in DETECTION_RANGE_KEYS:
            spec_key = key.removesuffix("_m") + "_spec"
            spec = getattr(self, spec_key)
            if spec != "auto" and spec != _range_text(getattr(self, key)):
                object.__setattr__(self, spec_key, _range_text(getattr(self, key)))


def auto_detection_ranges(controller: ControllerConfig, *, max_vehicle_radius_m: float,
                          max_obstacle_radius_m: float, max_obstacle_speed_m_s: float = 0.0) -> tuple[float, float]:
    """The paper's non-conservative discrete minimum detection ranges for these settings.

    Parameters
    ----------
    controller : ControllerConfig
        Gains, limits, safety distances and ``dt_s``.
    max_vehicle_radius_m : float
        Largest vehicle radius of the team, m.
    max_obstacle_radius_m : float
        Largest obstacle radius, m (0 without obstacles).
    max_obstacle_speed_m_s : float
        Largest speed of a scripted (non-reacting) obstacle, m/s. The paper treats moving obstacles like
        quadrotors that do not cooperate, so it adds to the relative speed of the obstacle bound.

    Returns
    -------
    quad_m : float
        Between quadrotors: ``v_rel,max = 2 v_max``, ``D = d_s + 2 r_max``.
    obstacle_m : float
        To obstacles: ``v_rel,max = v_max + v_o,max``, ``D = d_so + r_max + r_o,max``.

    Raises
    ------
    ConfigError
        If the bounds cannot be computed for these settings.
    """
    common = {"alpha1": controller.alpha1, "alpha2": controller.alpha2, "a_max_m_s2": controller.a_max_m_s2,
              "dt_s": controller.dt_s}
    try:
        quad = bounds.detection_range_bounds(
            v_rel_max_m_s=2.0 * controller.v_max_m_s,
            required_distance_m=controller.safety_distance_quad_m + 2.0 * max_vehicle_radius_m, **common)
        obstacle = bounds.detection_range_bounds(
            v_rel_max_m_s=controller.v_max_m_s + max_obstacle_speed_m_s,
            required_distance_m=controller.safety_distance_obstacle_m + max_vehicle_radius_m + max_obstacle_radius_m,
            **common)
    except ValueError as exc:
        raise ConfigError(f"cannot compute the auto detection ranges: {exc}", key_path="controller",
                          allowed="settings for which the bounds exist, or numeric detection ranges") from None
    return float(quad.non_conservative_discrete_m), float(obstacle.non_conservative_discrete_m)


def parse_detection_range(value: Any, path: str) -> tuple[str, float]:
    """A detection range as written in a file -> (spec, number); ``auto`` gives ``inf`` until resolved.

    Parameters
    ----------
    value : str or float
        ``auto``, ``inf`` / ``.inf`` or a number of metres > 0.
    path : str
        Its key path, for the error message.

    Returns
    -------
    spec : str
        ``"auto"``, ``"inf"`` or the number as written back.
    range_m : float
        The range, m (``inf`` for ``auto`` and ``inf``).

    Raises
    ------
    ConfigError
        On anything else.
    """
    if isinstance(value, str) and value.strip().lower() in ("auto", "inf", ".inf"):
        word = value.strip().lower().lstrip(".")
        return word, math.inf
    try:
        number = _RANGE.check(value, path)
    except ConfigError as exc:
        raise exc._replace(allowed="a number of metres > 0, inf (or .inf) for no limit, or auto for the paper's "
                                   "non-conservative discrete bound") from None
    return _range_text(number), number
