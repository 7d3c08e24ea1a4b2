"""Vehicle and mission YAML files -> frozen, validated dataclasses.

Every configuration object is a frozen dataclass whose fields are checked when it is built, whether from a file
(:func:`load_vehicle`, :func:`load_mission`), from a dictionary (:func:`vehicle_from_dict`,
:func:`mission_from_dict`) or directly in code (``ControllerConfig(dt_s=0.05)``, ``dataclasses.replace``). A bad
value raises :class:`ConfigError`, whose message names the file, the key path, the value and what is allowed::

    missions/x.yaml: vehicles[1].start_m: inside obstacle 'o1' (obstacles[0]): 0.3 m from its centre,
    got (0.0, 0.7, 1.5); at least 0.55 m = radius 0.15 + vehicle radius 0.2 + safety_distance_obstacle_m 0.2

How it works: each dataclass field carries a *rule* in its metadata (a number with bounds, a list of three numbers,
one of some words, a nested section, ...). ``__post_init__`` applies the rules (type check, range check, conversion
to float and tuple) and then the cross-field checks of the class. The YAML reader uses the same fields to know the
allowed keys, the required keys and how to build nested sections, so a new field needs one line.

Mission files (top-level keys; unknown keys anywhere are errors)::

    name: two_swap
    duration_s: 20
    vehicle_file: ../vehicles/voxl2_quad.yaml   # default vehicle file, relative to the mission file's folder
    arena: {min_m: [-5, -5, 0], max_m: [5, 5, 4]}
    goal_tolerance_m: 0.3
    plant_dt_s: 0.001
    controller: {horizon_s: 1.0, dt_s: 0.1, ..., detection_range_quad_m: auto, weights: {...}}
    reference: {kind: minimum_jerk, legs: 1, hover_s: 2.0, start_delay_s: 0, peak_speed_m_s: null}
    vehicles:
      - {id: 0, start_m: [-3, 0.05, 1.5], goal_m: [3, 0.05, 1.5], yaw_rad: 0, vehicle_file: optional override}
    obstacles:
      - {name: o1, position_m: [0, 1, 1.5], radius_m: 0.15, motion: {kind: static}}

Detection ranges (``controller.detection_range_quad_m`` and ``controller.detection_range_obstacle_m``) take a number
of metres, ``inf`` (or YAML ``.inf``) for no limit, or ``auto`` (the default when the key is left out) for the
paper's non-conservative discrete bound, see :func:`auto_detection_ranges`.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import numbers
import operator
import os
import re
import reprlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from flightstack import bounds
from flightstack.errors import FlightstackError

__all__ = [
    "CONTROLLER_PROFILES",
    "DEADLOCK_MODES",
    "DETECTION_RANGE_KEYS",
    "MAX_FILE_BYTES",
    "MOTION_KINDS",
    "REFERENCE_KINDS",
    "RELATIVE_VELOCITY_MODES",
    "ArenaConfig",
    "ConfigError",
    "ControllerConfig",
    "MissionConfig",
    "ObstacleConfig",
    "ObstacleMotion",
    "ReferenceConfig",
    "VehicleConfig",
    "VehicleEntry",
    "WeightsConfig",
    "auto_detection_ranges",
    "load_mission",
    "load_vehicle",
    "mission_from_dict",
    "vehicle_from_dict",
    "vehicle_name",
]

#: Configuration files larger than this are refused (bytes).
MAX_FILE_BYTES = 1 << 20
#: Allowed ``obstacles[i].motion.kind`` values.
MOTION_KINDS = ("static", "constant_velocity", "waypoints")
#: Allowed ``reference.kind`` values.
REFERENCE_KINDS = ("minimum_jerk",)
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

_GRAVITY_M_S2 = 9.81  # the same value as flightstack.model.quadrotor (which imports this module)
_RATIO_TOLERANCE = 1e-9  # how close horizon/dt and control period/plant step must be to an integer
_NO_VALUE: Any = object()  # "no value to report" marker of ConfigError
#: The controller's two detection-range keys (each a number or ``auto``).
DETECTION_RANGE_KEYS = ("detection_range_quad_m", "detection_range_obstacle_m")


# --------------------------------------------------------------------------------------------------------------------
# Errors


def require_positive(obj: Any, keys: Sequence[str], *, prefix: str = "") -> None:
    """Raise :class:`ConfigError` unless each attribute ``keys`` of ``obj`` is a finite number > 0.

    For the ``__post_init__`` of small frozen settings classes outside this module; ``prefix`` is prepended to the
    key path (``"offboard."``).
    """
    for key in keys:
        value = getattr(obj, key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ConfigError("out of range", key_path=f"{prefix}{key}", value=value, allowed="a finite number > 0")


def _join(prefix: str, path: str) -> str:
    """Join key paths: ``_join('vehicles[1]', 'start_m') == 'vehicles[1].start_m'``, ``'[0]'`` attaches directly."""
    if not prefix:
        return path
    if not path:
        return prefix
    return f"{prefix}{path}" if path.startswith("[") else f"{prefix}.{path}"


# Bounded repr of offending values: a YAML alias bomb ("billion laughs") in one value would make repr() build
# gigabytes of text; reprlib shows a few levels and items only.
_VALUE_REPR = reprlib.Repr()
_VALUE_REPR.maxlevel = 3
_VALUE_REPR.maxlist = _VALUE_REPR.maxtuple = _VALUE_REPR.maxdict = _VALUE_REPR.maxset = 12
_VALUE_REPR.maxstring = _VALUE_REPR.maxother = 100


def _short_repr(value: Any, limit: int = 100) -> str:
    text = _VALUE_REPR.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class ConfigError(FlightstackError):
    """A configuration file or dictionary is invalid: unknown key, wrong type, impossible value.

    ``str(error)`` is one line, ``"<file>: <key.path>: <what is wrong>, got <value!r>; <what is allowed>"``; parts
    that do not apply (no file, no key path, no single value) are left out.

    Parameters
    ----------
    problem : str
        What is wrong, e.g. ``"out of range"``.
    key_path : str, optional
        Where, e.g. ``"vehicles[1].start_m"``; ``""`` for the whole file.
    value : object, optional
        The offending value (reported with ``repr``); omit when there is none.
    allowed : str, optional
        What would be accepted instead.
    file : str or Path, optional
        The file the value came from.
    note : str, optional
        Extra context, e.g. which mission key named this vehicle file.

    Attributes
    ----------
    problem, key_path, value, allowed, note
        As given (``value`` is absent-marked when not given, see :attr:`has_value`).
    file : Path or None
        The file, if known.
    """

    def __init__(
        self,
        problem: str,
        *,
        key_path: str = "",
        value: Any = _NO_VALUE,
        allowed: str = "",
        file: str | os.PathLike[str] | None = None,
        note: str = "",
    ) -> None:
        self.problem = problem
        self.key_path = key_path
        self.value = value
        self.allowed = allowed
        self.file: Path | None = Path(file) if file is not None else None
        self.note = note
        super().__init__(self._message())

    @property
    def has_value(self) -> bool:
        """Whether an offending value was given."""
        return self.value is not _NO_VALUE

    def _message(self) -> str:
        text = self.problem
        if self.has_value:
            text += f", got {_short_repr(self.value)}"
        if self.allowed:
            text += f"; {self.allowed}"
        if self.note:
            text += f" ({self.note})"
        where = [str(self.file)] if self.file is not None else []
        if self.key_path:
            where.append(self.key_path)
        return ": ".join([*where, text])

    def _fields(self) -> dict[str, Any]:
        kwargs = {"key_path": self.key_path, "allowed": self.allowed, "file": self.file, "note": self.note}
        if self.has_value:
            kwargs["value"] = self.value
        return kwargs

    def __reduce__(self) -> tuple[Any, tuple[()]]:
        # Keeps the fields across pickling (campaign workers send errors back to the client).
        return functools.partial(ConfigError, self.problem, **self._fields()), ()

    def _replace(self, **changes: Any) -> ConfigError:
        return ConfigError(self.problem, **{**self._fields(), **changes})

    def _within(self, prefix: str) -> ConfigError:
        """The same error, its key path prefixed by the section it was found in."""
        return self._replace(key_path=_join(prefix, self.key_path))

    def _in_file(self, file: Path | None) -> ConfigError:
        """The same error attributed to ``file``, unless it already names one (e.g. a vehicle file)."""
        return self if self.file is not None or file is None else self._replace(file=file)


# --------------------------------------------------------------------------------------------------------------------
# Field rules: one small class per kind of value, used by every section


class _Rule:
    """How one field's value is checked and converted (``check``) and read from YAML (``load``)."""

    def describe(self) -> str:
        """What is allowed, for error messages."""
        raise NotImplementedError

    def check(self, value: Any, path: str) -> Any:
        """Validate a constructor argument and return its canonical form (float, tuple, ...)."""
        raise NotImplementedError

    def load(self, value: Any, path: str) -> Any:
        """Turn a YAML value into a constructor argument (nested sections are built here)."""
        return value

    def error(self, problem: str, value: Any, path: str) -> ConfigError:
        return ConfigError(problem, key_path=path, value=value, allowed=self.describe())


def _text_hint(text: str) -> str:
    """Why a number written in YAML may have come out as text."""
    stripped = text.strip()
    if stripped.lower().lstrip("+-") in ("inf", "infinity", ".inf"):
        return " (YAML writes infinity as .inf)"
    match = re.fullmatch(r"([-+]?\d+)[eE]([-+]?\d+)", stripped)
    if match:
        return f" (YAML reads {stripped} as text: write {match[1]}.0e{match[2]})"
    try:
        float(stripped)
    except ValueError:
        return ""
    return " (remove the quotes)"


@dataclass(frozen=True)
class _Number(_Rule):
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    finite: bool = True
    integer: bool = False
    none_ok: bool = False

    def _limits(self) -> list[tuple[str, float, Callable[[float, float], bool]]]:
        limits = ((">", self.gt, operator.gt), (">=", self.ge, operator.ge), ("<", self.lt, operator.lt),
                  ("<=", self.le, operator.le))
        return [(symbol, bound, holds) for symbol, bound, holds in limits if bound is not None]

    def describe(self) -> str:
        what = "an integer" if self.integer else "a finite number" if self.finite else "a number (.inf allowed)"
        limits = " and ".join(f"{symbol} {bound:g}" for symbol, bound, _ in self._limits())
        return what + (f" {limits}" if limits else "") + (" or null" if self.none_ok else "")

    def check(self, value: Any, path: str) -> Any:
        if value is None and self.none_ok:
            return None
        if isinstance(value, (bool, np.bool_)):
            raise self.error("wrong type: true/false is not a number", value, path)
        if isinstance(value, str):
            raise self.error(f"wrong type: text, not a number{_text_hint(value)}", value, path)
        if self.integer:
            if not isinstance(value, numbers.Integral):
                raise self.error(f"wrong type: {type(value).__name__}, not an integer", value, path)
            number: float = int(value)
        elif isinstance(value, numbers.Real):
            number = float(value)
        else:
            raise self.error(f"wrong type: {type(value).__name__}, not a number", value, path)
        if math.isnan(number) or (self.finite and math.isinf(number)):
            raise self.error("not a finite number", value, path)
        if not all(holds(number, bound) for _, bound, holds in self._limits()):
            raise self.error("out of range", value, path)
        return number


def _sequence(value: Any, path: str, allowed: str) -> Sequence[Any]:
    """``value`` as a list or tuple (arrays are accepted from code), or a ConfigError."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"wrong type: {type(value).__name__}, not a list", key_path=path, value=value,
                          allowed=allowed)
    return value


@dataclass(frozen=True)
class _Vector(_Rule):
    n: int
    element: _Number = _Number()
    none_ok: bool = False

    def describe(self) -> str:
        text = f"a list of {self.n} numbers, each {self.element.describe()}"
        return f"{text} (or left out)" if self.none_ok else text

    def check(self, value: Any, path: str) -> Any:
        if value is None and self.none_ok:
            return None
        items = _sequence(value, path, self.describe())
        if len(items) != self.n:
            raise self.error(f"wrong length: {len(items)} items", value, path)
        return tuple(self.element.check(item, f"{path}[{i}]") for i, item in enumerate(items))


_FINITE = _Number()
_POSITIVE = _Number(gt=0.0)
_NON_NEGATIVE = _Number(ge=0.0)
_RANGE = _Number(gt=0.0, finite=False)  # a detection range: inf means no limit
_POINT = _Vector(3)
_WEIGHTS3 = _Vector(3, _NON_NEGATIVE)
_WEIGHTS4 = _Vector(4, _NON_NEGATIVE)


@dataclass(frozen=True)
class _Waypoints(_Rule):
    def describe(self) -> str:
        return "a list of [t_s, [x, y, z]] pairs (s, m) with strictly increasing t_s"

    def check(self, value: Any, path: str) -> Any:
        waypoints: list[tuple[float, tuple[float, ...]]] = []
        for i, item in enumerate(_sequence(value, path, self.describe())):
            where = f"{path}[{i}]"
            if not isinstance(item, (list, tuple)) or len(item) != 2:
                raise self.error("wrong shape: not a [t_s, [x, y, z]] pair", item, where)
            t_s = _FINITE.check(item[0], f"{where}[0]")
            if waypoints and t_s <= waypoints[-1][0]:
                raise ConfigError("waypoint times must increase strictly", key_path=f"{where}[0]", value=t_s,
                                  allowed=f"t_s > {waypoints[-1][0]:g} s (the previous waypoint's)")
            waypoints.append((t_s, _POINT.check(item[1], f"{where}[1]")))
        return tuple(waypoints)


@dataclass(frozen=True)
class _Text(_Rule):
    choices: tuple[str, ...] = ()
    empty_ok: bool = False
    none_ok: bool = False

    def describe(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        return "a text string"

    def check(self, value: Any, path: str) -> Any:
        if value is None and self.none_ok:
            return None
        if isinstance(value, bool):
            # YAML 1.1 reads a bare off/on (and no/yes) as a boolean: take it back as the word it was meant to be.
            word = "on" if value else "off"
            if word in self.choices:
                return word
            raise self.error("wrong type: bool, not text (YAML reads bare on/off/yes/no as booleans: quote it)",
                             value, path)
        if not isinstance(value, str):
            raise self.error(f"wrong type: {type(value).__name__}, not text", value, path)
        if not value.strip() and not self.empty_ok:
            raise self.error("empty text", value, path)
        if self.choices and value not in self.choices:
            close = difflib.get_close_matches(value, self.choices, n=1)
            raise self.error("not an allowed value" + (f" (did you mean {close[0]!r}?)" if close else ""),
                             value, path)
        return value


_TEXT = _Text()


@dataclass(frozen=True)
class _Flag(_Rule):
    none_ok: bool = False

    def describe(self) -> str:
        return "true or false" + (" or null" if self.none_ok else "")

    def check(self, value: Any, path: str) -> Any:
        if value is None and self.none_ok:
            return None
        if not isinstance(value, (bool, np.bool_)):
            raise self.error(f"wrong type: {type(value).__name__}, not true/false", value, path)
        return bool(value)


@dataclass(frozen=True)
class _OptionalPath(_Rule):
    def describe(self) -> str:
        return "a file path or None"

    def check(self, value: Any, path: str) -> Any:
        if value is None or isinstance(value, Path):
            return value
        if isinstance(value, (str, os.PathLike)):
            return Path(value)
        raise self.error("wrong type", value, path)


@dataclass(frozen=True)
class _Section(_Rule):
    """A nested mapping that becomes a config dataclass."""

    cls: type

    def describe(self) -> str:
        return f"a mapping with keys {', '.join(_yaml_fields(self.cls))}"

    def check(self, value: Any, path: str) -> Any:
        if not isinstance(value, self.cls):
            raise self.error(f"wrong type: {type(value).__name__}, not a {self.cls.__name__}", value, path)
        return value

    def load(self, value: Any, path: str) -> Any:
        return _build(self.cls, value, path)


@dataclass(frozen=True)
class _Items(_Rule):
    """A list of mappings, each becoming a config dataclass."""

    cls: type
    min_items: int = 0
    extra_keys: tuple[str, ...] = ()  # keys the mission reader handles itself

    def describe(self) -> str:
        at_least = f" (at least {self.min_items})" if self.min_items else ""
        return f"a list{at_least} of mappings with keys {', '.join([*_yaml_fields(self.cls), *self.extra_keys])}"

    def check(self, value: Any, path: str) -> Any:
        items = tuple(_sequence(value, path, self.describe()))
        for i, item in enumerate(items):
            if not isinstance(item, self.cls):
                raise ConfigError(f"wrong type: {type(item).__name__}, not a {self.cls.__name__}",
                                  key_path=f"{path}[{i}]", value=item, allowed=self.describe())
        if len(items) < self.min_items:
            raise ConfigError(f"{len(items)} entries, too few", key_path=path, allowed=self.describe())
        return items

    def load(self, value: Any, path: str) -> Any:
        items = _sequence(value, path, self.describe())
        return tuple(_build(self.cls, item, f"{path}[{i}]") for i, item in enumerate(items))


def check_numbers(checks: Iterable[tuple[str, Any, Callable[[Any], bool], str]], *, integer: Sequence[str] = ()
                   ) -> None:
    """Raise a ConfigError for the first ``(key, value, ok, allowed)`` whose value is not a finite number (an integer
    if ``key`` is in ``integer``) or for which ``ok(value)`` is false: the check of settings that a component takes
    in code rather than from a mission file."""
    for key, value, ok, allowed in checks:
        kinds = (int, np.integer) if key in integer else (int, float, np.integer, np.floating)
        if isinstance(value, bool) or not isinstance(value, kinds) or not math.isfinite(value) or not ok(value):
            raise ConfigError("out of range", key_path=key, value=value, allowed=allowed)


def _rule(rule: _Rule, *, yaml_key: bool = True, omittable: bool = False) -> dict[str, Any]:
    """Metadata of a dataclass field checked by ``rule``.

    ``yaml_key=False``: set by the loader, not a key of the file. ``omittable``: a required argument that the file
    may leave out (the loader passes ``None`` and the class fills it in or explains what is missing).
    """
    return {"rule": rule, "yaml": yaml_key, "omittable": omittable}


def _yaml_fields(cls: type) -> dict[str, dataclasses.Field[Any]]:
    return {f.name: f for f in dataclasses.fields(cls) if f.metadata.get("yaml", True)}


class _Validated:
    """Base of the config dataclasses: apply each field's rule, then the class's cross-field checks."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            rule = f.metadata.get("rule")
            if rule is not None:
                object.__setattr__(self, f.name, rule.check(getattr(self, f.name), f.name))
        self._check()

    def _check(self) -> None:
        """Cross-field checks; raise ConfigError with a key path relative to this object."""


# --------------------------------------------------------------------------------------------------------------------
# The generic reader


def _read_section(data: Any, path: str, cls: type, *, extra: Sequence[str] = (),
                  raw: Sequence[str] = ()) -> tuple[dict[str, Any], dict[str, Any]]:
    """Check a mapping's keys against ``cls``'s fields and prepare constructor arguments.

    Parameters
    ----------
    data : object
        The YAML value; must be a mapping.
    path : str
        Key path of ``data``, for messages.
    cls : type
        Config dataclass.
    extra : sequence of str
        Further allowed keys that are not fields (returned separately, untouched).
    raw : sequence of str
        Fields whose values are returned as read, for the caller to build.

    Returns
    -------
    kwargs : dict
        Constructor arguments of the keys present (nested sections built), ``None`` for omitted omittable fields.
    extras : dict
        Values of the ``extra`` keys present.
    """
    fields = _yaml_fields(cls)
    allowed = [*fields, *extra]
    if not isinstance(data, Mapping):
        raise ConfigError(f"wrong type: {type(data).__name__}, not a mapping", key_path=path, value=data,
                          allowed=f"a mapping with keys {', '.join(allowed)}")
    for key in data:
        if key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.6)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ConfigError("unknown key", key_path=_join(path, str(key)),
                              allowed=f"{hint}allowed keys{f' in {path}' if path else ''}: {', '.join(allowed)}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        rule: _Rule = f.metadata["rule"]
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if name not in data:
            if f.metadata["omittable"]:
                kwargs[name] = None
            elif required:
                raise ConfigError("missing required key", key_path=_join(path, name),
                                  allowed=f"add {name}: {rule.describe()}")
            continue
        value = data[name]
        if value is None and not required and isinstance(rule, (_Section, _Items)):
            continue  # an empty section (`obstacles:` with nothing under it) means the default
        kwargs[name] = value if name in raw else rule.load(value, _join(path, name))
    return kwargs, {key: data[key] for key in extra if key in data}


def _construct(cls: type, path: str, kwargs: dict[str, Any]) -> Any:
    """``cls(**kwargs)`` with the key paths of its errors prefixed by ``path``."""
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise exc._within(path) from None


def _build(cls: type, data: Any, path: str) -> Any:
    """Build the config dataclass ``cls`` from the mapping ``data`` found at ``path``."""
    kwargs, _ = _read_section(data, path, cls)
    return _construct(cls, path, kwargs)


# --------------------------------------------------------------------------------------------------------------------
# The configuration dataclasses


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


@dataclass(frozen=True)
class ReferenceConfig(_Validated):
    """The reference trajectory every vehicle tracks.

    Attributes
    ----------
    kind : str
        ``'minimum_jerk'`` (straight minimum-jerk legs, the only kind for now).
    legs : int
        Number of one-way traversals, >= 1: 1 is start -> goal, 2 is start -> goal -> start, 10 is five back-and-forth
        motions.
    hover_s : float
        Hover at each end before the next leg, s.
    start_delay_s : float
        Hold the start position this long before the first leg, s.
    peak_speed_m_s : float or None
        Peak speed of each leg, m/s; ``None`` means the controller's ``v_max_m_s`` (see
        :attr:`MissionConfig.peak_speed_m_s`).
    """

    kind: str = field(default='minimum_jerk', metadata=_rule(_Text(REFERENCE_KINDS)))
    legs: int = field(default=1, metadata=_rule(_Number(integer=True, ge=1)))
    hover_s: float = field(default=2.0, metadata=_rule(_NON_NEGATIVE))
    start_delay_s: float = field(default=0.0, metadata=_rule(_NON_NEGATIVE))
    peak_speed_m_s: float | None = field(default=None, metadata=_rule(_Number(gt=0.0, none_ok=True)))


@dataclass(frozen=True)
class ArenaConfig(_Validated):
    """Axis-aligned box (ENU, m) that every start and goal must lie in.

    Attributes
    ----------
    min_m, max_m : tuple of 3 float
        Lower and upper corners; ``min_m < max_m`` on every axis.
    """

    min_m: tuple[float, float, float] = field(metadata=_rule(_POINT))
    max_m: tuple[float, float, float] = field(metadata=_rule(_POINT))

    def _check(self) -> None:
        for axis, (low, high) in enumerate(zip(self.min_m, self.max_m, strict=True)):
            if high <= low:
                raise ConfigError(f"max_m[{axis}] is not above min_m[{axis}]", key_path="max_m", value=self.max_m,
                                  allowed=f"max_m > min_m = {self.min_m} on every axis")

    def contains(self, point_m: Sequence[float]) -> bool:
        """Whether ``point_m`` (ENU, m) lies in the box, boundary included."""
        return all(low <= p <= high for low, p, high in zip(self.min_m, point_m, self.max_m, strict=True))


@dataclass(frozen=True)
class ObstacleMotion(_Validated):
    """How an obstacle moves (it does not react to the vehicles).

    Attributes
    ----------
    kind : str
        ``'static'``, ``'constant_velocity'`` or ``'waypoints'``.
    velocity_m_s : tuple of 3 float
        Velocity (ENU, m/s) of a ``constant_velocity`` obstacle; zero for the other kinds.
    waypoints : tuple of (float, tuple of 3 float)
        ``(t_s, position_m)`` pairs of a ``waypoints`` obstacle, ``t_s`` strictly increasing, at least one; empty
        for the other kinds. The obstacle moves linearly between them and holds the first and the last.
    """

    kind: str = field(default='static', metadata=_rule(_Text(MOTION_KINDS)))
    velocity_m_s: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata=_rule(_POINT))
    waypoints: tuple[tuple[float, tuple[float, float, float]], ...] = field(default=(), metadata=_rule(_Waypoints()))

    def _check(self) -> None:
        if self.kind != "constant_velocity" and any(self.velocity_m_s):
            raise ConfigError(f"velocity_m_s is not used by motion kind {self.kind!r}", key_path="velocity_m_s",
                              value=self.velocity_m_s, allowed="leave it out, or set kind: constant_velocity")
        if self.kind != "waypoints" and self.waypoints:
            raise ConfigError(f"waypoints are not used by motion kind {self.kind!r}", key_path="waypoints",
                              value=self.waypoints, allowed="leave them out, or set kind: waypoints")
        if self.kind == "waypoints" and not self.waypoints:
            raise ConfigError("motion kind 'waypoints' needs at least one waypoint", key_path="waypoints",
                              value=self.waypoints, allowed=_Waypoints().describe())


@dataclass(frozen=True)
class ObstacleConfig(_Validated):
    """A spherical obstacle.

    Attributes
    ----------
    name : str
        Unique within the mission.
    position_m : tuple of 3 float
        Position at ``t = 0`` (ENU, m). A ``waypoints`` obstacle may leave it out (pass ``None``): it is then its
        first waypoint's position, and if given it must be that position.
    radius_m : float
        Radius, m, > 0.
    motion : ObstacleMotion
        How it moves; static by default.
    """

    name: str = field(metadata=_rule(_TEXT))
    position_m: tuple[float, float, float] = field(metadata=_rule(_Vector(3, none_ok=True), omittable=True))
    radius_m: float = field(metadata=_rule(_POSITIVE))
    motion: ObstacleMotion = field(default_factory=ObstacleMotion, metadata=_rule(_Section(ObstacleMotion)))

    def _check(self) -> None:
        waypoints = self.motion.waypoints
        if self.position_m is None:
            if not waypoints:
                raise ConfigError("missing required key", key_path="position_m",
                                  allowed="add position_m: [x, y, z] in m (only obstacles with motion kind "
                                          "'waypoints' may leave it out)")
            object.__setattr__(self, "position_m", waypoints[0][1])
        elif waypoints and max(abs(a - b) for a, b in zip(self.position_m, waypoints[0][1], strict=True)) > 1e-9:
            raise ConfigError("position_m differs from the first waypoint's position", key_path="position_m",
                              value=self.position_m,
                              allowed=f"{waypoints[0][1]} (the obstacle holds its first waypoint until its time), "
                                      "or leave position_m out")

    @cached_property
    def _waypoint_arrays(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        times = np.array([t for t, _ in self.motion.waypoints], dtype=float)
        points = np.array([p for _, p in self.motion.waypoints], dtype=float).reshape(-1, 3)
        return times, points

    def position_at(self, t_s: float) -> NDArray[np.float64]:
        """Position (ENU, m) at mission time ``t_s`` (s).

        Static: ``position_m``; constant velocity: ``position_m + velocity_m_s t_s``; waypoints: linear
        interpolation, holding the first waypoint before its time and the last one after.

        Returns
        -------
        ndarray, shape (3,)
            A new array.
        """
        if self.motion.kind == "constant_velocity":
            return np.asarray(self.position_m, dtype=float) + np.asarray(self.motion.velocity_m_s) * float(t_s)
        if self.motion.kind == "waypoints":
            times, points = self._waypoint_arrays
            return np.array([np.interp(t_s, times, points[:, axis]) for axis in range(3)])
        return np.array(self.position_m, dtype=float)

    def velocity_at(self, t_s: float) -> NDArray[np.float64]:
        """Velocity (ENU, m/s) at mission time ``t_s`` (s), the derivative of :meth:`position_at`.

        Zero for a static obstacle and outside the waypoints' time span; at a waypoint's time, the velocity of the
        segment that starts there.
        """
        if self.motion.kind == "constant_velocity":
            return np.array(self.motion.velocity_m_s, dtype=float)
        if self.motion.kind == "waypoints":
            times, points = self._waypoint_arrays
            k = int(np.searchsorted(times, t_s, side="right")) - 1
            if 0 <= k < len(times) - 1:
                return (points[k + 1] - points[k]) / (times[k + 1] - times[k])
        return np.zeros(3)


@dataclass(frozen=True)
class VehicleConfig(_Validated):
    """Physical parameters of one quadrotor (X configuration, FLU body frame, SI units).

    Attributes
    ----------
    name : str
        Name of the airframe.
    mass_kg : float
        Take-off mass, kg.
    inertia_kg_m2 : tuple of 3 float
        Diagonal of the inertia matrix about the FLU body axes, kg m^2.
    arm_length_m : float
        Centre to motor axis, m.
    motor_thrust_min_n, motor_thrust_max_n : float
        Thrust limits of each motor, N (``0 <= min < max``); four motors at full thrust must lift the vehicle.
    yaw_torque_coefficient_m : float
        Yaw reaction torque per newton of thrust, m.
    motor_time_constant_s : float
        First-order motor lag, s (0: instantaneous).
    radius_m : float
        Radius of the sphere that contains the vehicle (the ``r_q`` of the barrier), m.
    max_body_rate_rad_s : float
        Body rate limit, rad/s.
    thrust_model_factor : float
        PX4 ``THR_MDL_FAC`` of the ESC/propeller thrust curve, in [0, 1].
    max_tilt_rad : float
        Tilt limit, rad, in (0, pi/2).
    source : Path or None
        The file it was loaded from.
    """

    name: str = field(metadata=_rule(_TEXT))
    mass_kg: float = field(metadata=_rule(_POSITIVE))
    inertia_kg_m2: tuple[float, float, float] = field(metadata=_rule(_Vector(3, _POSITIVE)))
    arm_length_m: float = field(metadata=_rule(_POSITIVE))
    motor_thrust_min_n: float = field(metadata=_rule(_NON_NEGATIVE))
    motor_thrust_max_n: float = field(metadata=_rule(_POSITIVE))
    yaw_torque_coefficient_m: float = field(metadata=_rule(_POSITIVE))
    motor_time_constant_s: float = field(metadata=_rule(_NON_NEGATIVE))
    radius_m: float = field(metadata=_rule(_POSITIVE))
    max_body_rate_rad_s: float = field(metadata=_rule(_POSITIVE))
    thrust_model_factor: float = field(metadata=_rule(_Number(ge=0.0, le=1.0)))
    max_tilt_rad: float = field(default=0.7, metadata=_rule(_Number(gt=0.0, lt=math.pi / 2.0)))
    source: Path | None = field(default=None, metadata=_rule(_OptionalPath(), yaml_key=False))

    def _check(self) -> None:
        if self.motor_thrust_max_n <= self.motor_thrust_min_n:
            raise ConfigError("motor_thrust_max_n is not above motor_thrust_min_n", key_path="motor_thrust_max_n",
                              value=self.motor_thrust_max_n,
                              allowed=f"a thrust > motor_thrust_min_n = {self.motor_thrust_min_n:g} N")
        weight_n = self.mass_kg * _GRAVITY_M_S2
        if 4.0 * self.motor_thrust_max_n <= weight_n:
            raise ConfigError(
                f"the vehicle cannot hover: four motors give at most {4.0 * self.motor_thrust_max_n:g} N, its weight "
                f"is {self.mass_kg:g} kg x {_GRAVITY_M_S2} m/s^2 = {weight_n:g} N", key_path="motor_thrust_max_n",
                value=self.motor_thrust_max_n,
                allowed=f"motor_thrust_max_n > mass_kg g / 4 = {weight_n / 4.0:.4g} N (or a smaller mass_kg)")


def vehicle_name(vehicle_id: int) -> str:
    """Name of a mission's vehicle in pair names, logs, events and ``Other.ident``: ``'v<id>'``."""
    return f"v{vehicle_id}"


@dataclass(frozen=True, kw_only=True)
class VehicleEntry(_Validated):
    """One vehicle of a mission.

    Attributes
    ----------
    id : int
        Vehicle id, >= 0, unique within the mission.
    start_m, goal_m : tuple of 3 float
        Start and goal positions (ENU, m).
    yaw_rad : float
        Heading (ENU, about +z), rad.
    vehicle : VehicleConfig
        Its physical parameters.
    """

    id: int = field(metadata=_rule(_Number(integer=True, ge=0)))
    start_m: tuple[float, float, float] = field(metadata=_rule(_POINT))
    goal_m: tuple[float, float, float] = field(metadata=_rule(_POINT))
    yaw_rad: float = field(default=0.0, metadata=_rule(_FINITE))
    vehicle: VehicleConfig = field(metadata=_rule(_Section(VehicleConfig), yaml_key=False))


_TEAM = _Items(VehicleEntry, min_items=1, extra_keys=("vehicle_file",))


@dataclass(frozen=True, kw_only=True)
class MissionConfig(_Validated):
    """A mission: the team, its goals, the obstacles and the controller settings.

    Attributes
    ----------
    name : str
        Mission name.
    source : Path or None
        The file it was loaded from.
    duration_s : float
        Time limit, s.
    goal_tolerance_m : float
        Distance to the goal that counts as reached, m.
    plant_dt_s : float
        Step of the simulated plant, s; at most the controller's ``dt_s`` and dividing the control period
        ``1 / rate_hz`` into a whole number of steps (:attr:`plant_steps_per_control`).
    arena : ArenaConfig
        Box that every start and goal lies in.
    controller : ControllerConfig
        NMPC settings; ``auto`` detection ranges are resolved for this mission's vehicles and obstacles.
    reference : ReferenceConfig
        Reference trajectory settings.
    vehicles : tuple of VehicleEntry
        At least one.
    obstacles : tuple of ObstacleConfig
        Possibly none.
    """

    name: str = field(metadata=_rule(_TEXT))
    source: Path | None = field(default=None, metadata=_rule(_OptionalPath(), yaml_key=False))
    duration_s: float = field(metadata=_rule(_POSITIVE))
    goal_tolerance_m: float = field(default=0.3, metadata=_rule(_POSITIVE))
    plant_dt_s: float = field(default=0.001, metadata=_rule(_POSITIVE))
    arena: ArenaConfig = field(metadata=_rule(_Section(ArenaConfig)))
    controller: ControllerConfig = field(default_factory=ControllerConfig, metadata=_rule(_Section(ControllerConfig)))
    reference: ReferenceConfig = field(default_factory=ReferenceConfig, metadata=_rule(_Section(ReferenceConfig)))
    vehicles: tuple[VehicleEntry, ...] = field(metadata=_rule(_TEAM))
    obstacles: tuple[ObstacleConfig, ...] = field(default=(), metadata=_rule(_Items(ObstacleConfig)))

    @property
    def n_vehicles(self) -> int:
        """Number of vehicles."""
        return len(self.vehicles)

    def vehicle_by_id(self, id: int) -> VehicleEntry:
        """The vehicle entry with this id.

        Parameters
        ----------
        id : int
            Vehicle id.

        Returns
        -------
        VehicleEntry

        Raises
        ------
        KeyError
            If no vehicle has this id.
        """
        for entry in self.vehicles:
            if entry.id == id:
                return entry
        raise KeyError(f"mission {self.name!r} has no vehicle with id {id!r}; ids: {[e.id for e in self.vehicles]}")

    @property
    def peak_speed_m_s(self) -> float:
        """Peak speed of the reference legs: ``reference.peak_speed_m_s``, or ``controller.v_max_m_s`` if unset."""
        peak = self.reference.peak_speed_m_s
        return self.controller.v_max_m_s if peak is None else peak

    @property
    def plant_steps_per_control(self) -> int:
        """Plant steps per control period, ``1 / (controller.rate_hz * plant_dt_s)``."""
        return round(1.0 / (self.controller.rate_hz * self.plant_dt_s))

    @property
    def max_vehicle_radius_m(self) -> float:
        """Largest vehicle radius, m."""
        return max(entry.vehicle.radius_m for entry in self.vehicles)

    @property
    def max_obstacle_radius_m(self) -> float:
        """Largest obstacle radius, m (0 without obstacles)."""
        return max((obstacle.radius_m for obstacle in self.obstacles), default=0.0)

    @property
    def max_obstacle_speed_m_s(self) -> float:
        """Largest speed any scripted obstacle reaches, m/s (0 when all are static)."""
        speeds = [0.0]
        for obstacle in self.obstacles:
            motion = obstacle.motion
            if motion.kind == "constant_velocity":
                speeds.append(float(np.linalg.norm(motion.velocity_m_s)))
            for (t0, p0), (t1, p1) in zip(motion.waypoints, motion.waypoints[1:], strict=False):
                speeds.append(float(np.linalg.norm(np.subtract(p1, p0))) / (t1 - t0))
        return max(speeds)

    def _check(self) -> None:
        self._check_timing()
        self._check_names()
        for i, entry in enumerate(self.vehicles):
            for key in ("start_m", "goal_m"):
                self._check_point(f"vehicles[{i}].{key}", getattr(entry, key), entry.vehicle.radius_m)
        d_s = self.controller.safety_distance_quad_m
        for key in ("start_m", "goal_m"):
            for j, b in enumerate(self.vehicles):
                for i, a in enumerate(self.vehicles[:j]):
                    need = d_s + a.vehicle.radius_m + b.vehicle.radius_m
                    gap = math.dist(getattr(a, key), getattr(b, key))
                    if gap < need:
                        raise ConfigError(
                            f"{gap:.3g} m from vehicles[{i}].{key} (id {a.id})", key_path=f"vehicles[{j}].{key}",
                            value=getattr(b, key),
                            allowed=f"at least {need:.3g} m = controller.safety_distance_quad_m {d_s:g} + radii "
                                    f"{a.vehicle.radius_m:g} + {b.vehicle.radius_m:g}")

    def _check_timing(self) -> None:
        controller = self.controller
        if self.plant_dt_s > controller.dt_s:
            raise ConfigError("plant step longer than the controller's step", key_path="plant_dt_s",
                              value=self.plant_dt_s, allowed=f"plant_dt_s <= controller.dt_s = {controller.dt_s:g} s")
        ratio = 1.0 / (controller.rate_hz * self.plant_dt_s)
        if round(ratio) < 1 or abs(ratio - round(ratio)) > _RATIO_TOLERANCE:
            raise ConfigError("the control period is not a whole number of plant steps", key_path="plant_dt_s",
                              value=self.plant_dt_s,
                              allowed=f"a step that divides 1 / controller.rate_hz = {1.0 / controller.rate_hz:g} s "
                                      f"(the ratio is {ratio:.9g})")
        peak = self.reference.peak_speed_m_s
        if peak is not None and peak > controller.v_max_m_s:
            raise ConfigError("reference faster than the controller's speed limit",
                              key_path="reference.peak_speed_m_s", value=peak,
                              allowed=f"at most controller.v_max_m_s = {controller.v_max_m_s:g} m/s, or null for "
                                      "v_max_m_s")

    def _check_names(self) -> None:
        for what, items, key in (("vehicles", self.vehicles, "id"), ("obstacles", self.obstacles, "name")):
            first: dict[Any, int] = {}
            for i, item in enumerate(items):
                value = getattr(item, key)
                if value in first:
                    raise ConfigError(f"duplicate {key} (also {what}[{first[value]}])", key_path=f"{what}[{i}].{key}",
                                      value=value, allowed=f"each {key} at most once in the mission")
                first[value] = i

    def _check_point(self, path: str, point_m: tuple[float, float, float], radius_m: float) -> None:
        if not self.arena.contains(point_m):
            raise ConfigError("outside the arena", key_path=path, value=point_m,
                              allowed=f"a point between arena.min_m {self.arena.min_m} and arena.max_m "
                                      f"{self.arena.max_m}")
        d_so = self.controller.safety_distance_obstacle_m
        for k, obstacle in enumerate(self.obstacles):
            need = obstacle.radius_m + radius_m + d_so
            gap = math.dist(point_m, obstacle.position_m)
            if gap < need:
                raise ConfigError(
                    f"inside obstacle {obstacle.name!r} (obstacles[{k}]): {gap:.3g} m from its centre", key_path=path,
                    value=point_m, allowed=f"at least {need:.3g} m = radius {obstacle.radius_m:g} + vehicle radius "
                                           f"{radius_m:g} + controller.safety_distance_obstacle_m {d_so:g}")


# --------------------------------------------------------------------------------------------------------------------
# Detection ranges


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


def _detection_value(value: Any, path: str) -> tuple[str, float]:
    """A detection range as written in a file -> (spec, number); ``auto`` gives ``inf`` until resolved."""
    if isinstance(value, str) and value.strip().lower() in ("auto", "inf", ".inf"):
        word = value.strip().lower().lstrip(".")
        return word, math.inf
    try:
        number = _RANGE.check(value, path)
    except ConfigError as exc:
        raise exc._replace(allowed="a number of metres > 0, inf (or .inf) for no limit, or auto for the paper's "
                                   "non-conservative discrete bound") from None
    return _range_text(number), number


def _resolve_auto(mission: MissionConfig) -> MissionConfig:
    controller = mission.controller
    specs = {key: getattr(controller, key.removesuffix("_m") + "_spec") for key in DETECTION_RANGE_KEYS}
    if "auto" not in specs.values():
        return mission
    ranges = auto_detection_ranges(controller, max_vehicle_radius_m=mission.max_vehicle_radius_m,
                                   max_obstacle_radius_m=mission.max_obstacle_radius_m,
                                   max_obstacle_speed_m_s=mission.max_obstacle_speed_m_s)
    changes = {key: range_m for (key, spec), range_m in zip(specs.items(), ranges, strict=True) if spec == "auto"}
    return dataclasses.replace(mission, controller=dataclasses.replace(controller, **changes))


# --------------------------------------------------------------------------------------------------------------------
# Files


def _yaml_error(exc: yaml.MarkedYAMLError, path: Path) -> ConfigError:
    mark = exc.problem_mark or exc.context_mark
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    problem = exc.problem or "invalid YAML"
    if isinstance(exc, yaml.constructor.ConstructorError) and "could not determine a constructor" in problem:
        return ConfigError(f"YAML tag not allowed{where}: {problem}", file=path,
                           allowed="plain YAML data only (mappings, lists, text, numbers, true/false, null); tags that "
                                   "build Python objects are refused")
    context = f" ({exc.context})" if exc.context else ""
    return ConfigError(f"YAML syntax error{where}: {problem}{context}", file=path,
                       allowed="check indentation, the ':' after each key and matching brackets and quotes")


def _reject_duplicate_keys(root: yaml.Node, path: Path) -> None:
    """PyYAML keeps the last of repeated keys silently; a repeated key is almost always a mistake."""
    seen: set[int] = set()
    stack: list[tuple[yaml.Node, str]] = [(root, "")]
    while stack:
        node, key_path = stack.pop()
        if id(node) in seen:  # aliases share nodes
            continue
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first_line: dict[str, int] = {}
            for key_node, value_node in node.value:
                key = str(key_node.value) if isinstance(key_node, yaml.ScalarNode) else "?"
                line = key_node.start_mark.line + 1
                if key in first_line and key != "?":
                    raise ConfigError(f"duplicate key at line {line} (first at line {first_line[key]})",
                                      key_path=_join(key_path, key), file=path,
                                      allowed="each key at most once per mapping")
                first_line[key] = line
                stack.append((value_node, _join(key_path, key)))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((item, f"{key_path}[{i}]") for i, item in enumerate(node.value))


def _read_yaml(path: Path) -> Any:
    """Parse a YAML file (at most ``MAX_FILE_BYTES``, safe loader, no repeated keys) into plain data."""
    try:
        with path.open("rb") as stream:
            blob = stream.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError("file not found", file=path, allowed=f"an existing file (looked for {path.resolve()})") \
            from None
    except OSError as exc:
        raise ConfigError(f"cannot read the file: {exc.strerror or exc}", file=path) from None
    if len(blob) > MAX_FILE_BYTES:
        raise ConfigError(f"file too large ({path.stat().st_size} bytes)", file=path,
                          allowed=f"configuration files of at most 1 MiB ({MAX_FILE_BYTES} bytes) are read")
    try:
        text = blob.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text (byte {exc.start})", file=path, allowed="a UTF-8 YAML file") from None
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        if root is not None:
            _reject_duplicate_keys(root, path)
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        raise _yaml_error(exc, path) from None
    except yaml.reader.ReaderError as exc:  # a control character; its str() spans two lines
        line = text.count("\n", 0, exc.position) + 1
        raise ConfigError(f"character #x{exc.character:04x} not allowed at line {line}", file=path,
                          allowed="printable text only (no NUL or other control characters)") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"YAML error: {' '.join(str(exc).split())}", file=path) from None
    except RecursionError:
        raise ConfigError("YAML nested too deeply", file=path) from None
    if data is None:
        raise ConfigError("the file is empty", file=path, allowed="a YAML mapping of keys to values")
    return data


def vehicle_from_dict(data: Mapping[str, Any], *, source: str | os.PathLike[str] | None = None) -> VehicleConfig:
    """Build a vehicle configuration from a mapping with the keys of a vehicle file.

    Parameters
    ----------
    data : mapping
        Keys ``name``, ``mass_kg``, ``inertia_kg_m2``, ... (see :class:`VehicleConfig`).
    source : str or Path, optional
        The file the mapping came from (recorded, and named in errors).

    Returns
    -------
    VehicleConfig

    Raises
    ------
    ConfigError
        On an unknown or missing key, a wrong type or an impossible value.
    """
    source_path = Path(source) if source is not None else None
    try:
        kwargs, _ = _read_section(data, "", VehicleConfig)
        return _construct(VehicleConfig, "", {**kwargs, "source": source_path})
    except ConfigError as exc:
        raise exc._in_file(source_path) from None


def load_vehicle(path: str | os.PathLike[str]) -> VehicleConfig:
    """Load a vehicle file (``vehicles/*.yaml``).

    Parameters
    ----------
    path : str or Path
        The YAML file.

    Returns
    -------
    VehicleConfig
        With ``source`` set to ``path``.

    Raises
    ------
    ConfigError
        If the file cannot be read, is not valid YAML or does not describe a valid vehicle.
    """
    path = Path(path)
    return vehicle_from_dict(_read_yaml(path), source=path)


def _vehicle_file_loader(base_dir: Path, mission_file: Path | None) -> Callable[[Any, str], VehicleConfig]:
    """A loader of the vehicle files a mission names, relative to ``base_dir``, each file loaded once."""
    cache: dict[Path, VehicleConfig] = {}

    def load(value: Any, key_path: str) -> VehicleConfig:
        path = base_dir / _TEXT.check(value, key_path)
        resolved = path.resolve()
        if resolved not in cache:
            if not path.is_file():
                raise ConfigError(f"vehicle file not found: {resolved}", key_path=key_path, value=value,
                                  allowed=f"a vehicle YAML file, relative to the mission's folder {base_dir.resolve()}")
            where = f"{mission_file}: {key_path}" if mission_file is not None else key_path
            try:
                cache[resolved] = load_vehicle(path)
            except ConfigError as exc:
                raise exc._replace(note=f"vehicle file named by {where}") from None
        return cache[resolved]

    return load


def _controller(data: Any) -> ControllerConfig:
    kwargs, _ = _read_section({} if data is None else data, "controller", ControllerConfig, raw=DETECTION_RANGE_KEYS)
    for key in DETECTION_RANGE_KEYS:
        spec, range_m = _detection_value(kwargs.get(key, "auto"), f"controller.{key}")
        kwargs[key] = range_m
        kwargs[key.removesuffix("_m") + "_spec"] = spec
    return _construct(ControllerConfig, "controller", kwargs)


def _vehicle_entries(data: Any, default_vehicle: VehicleConfig | None,
                     load: Callable[[Any, str], VehicleConfig]) -> tuple[VehicleEntry, ...]:
    entries = []
    for i, item in enumerate(_sequence(data, "vehicles", _TEAM.describe())):
        path = f"vehicles[{i}]"
        kwargs, extra = _read_section(item, path, VehicleEntry, extra=("vehicle_file",))
        if "vehicle_file" in extra:
            vehicle = load(extra["vehicle_file"], f"{path}.vehicle_file")
        elif default_vehicle is not None:
            vehicle = default_vehicle
        else:
            raise ConfigError("no vehicle file", key_path=f"{path}.vehicle_file",
                              allowed="set vehicle_file at the top level of the mission (the default for all "
                                      "vehicles) or in this entry")
        entries.append(_construct(VehicleEntry, path, {**kwargs, "vehicle": vehicle}))
    return tuple(entries)


def mission_from_dict(data: Mapping[str, Any], *, source: str | os.PathLike[str] | None = None,
                      base_dir: str | os.PathLike[str] | None = None) -> MissionConfig:
    """Build a mission from a mapping with the keys of a mission file (for tests and campaigns).

    Parameters
    ----------
    data : mapping
        Keys ``name``, ``duration_s``, ``vehicle_file``, ``arena``, ``controller``, ``reference``, ``vehicles``,
        ``obstacles``, ... (see the module docstring).
    source : str or Path, optional
        The file the mapping came from (recorded, and named in errors).
    base_dir : str or Path, optional
        Folder that relative ``vehicle_file`` paths start from; default the folder of ``source``, else the current
        directory.

    Returns
    -------
    MissionConfig
        With ``auto`` detection ranges resolved.

    Raises
    ------
    ConfigError
        On an unknown or missing key, a wrong type, an impossible value, a missing vehicle file or an infeasible
        layout (start or goal outside the arena, inside an obstacle, too close to another vehicle's).
    """
    source_path = Path(source) if source is not None else None
    if base_dir is None:
        base_dir = source_path.parent if source_path is not None else Path()
    load = _vehicle_file_loader(Path(base_dir), source_path)
    try:
        kwargs, extra = _read_section(data, "", MissionConfig, extra=("vehicle_file",),
                                      raw=("controller", "vehicles"))
        default_vehicle = load(extra["vehicle_file"], "vehicle_file") if "vehicle_file" in extra else None
        kwargs["controller"] = _controller(kwargs.get("controller"))
        kwargs["vehicles"] = _vehicle_entries(kwargs["vehicles"], default_vehicle, load)
        mission = _construct(MissionConfig, "", {**kwargs, "source": source_path})
        return _resolve_auto(mission)
    except ConfigError as exc:
        raise exc._in_file(source_path) from None


def load_mission(path: str | os.PathLike[str]) -> MissionConfig:
    """Load a mission file (``missions/*.yaml``) and the vehicle files it names.

    Parameters
    ----------
    path : str or Path
        The YAML file; relative ``vehicle_file`` paths start from its folder.

    Returns
    -------
    MissionConfig
        With ``source`` set to ``path`` and ``auto`` detection ranges resolved.

    Raises
    ------
    ConfigError
        If the file cannot be read, is not valid YAML or does not describe a valid mission.
    """
    path = Path(path)
    return mission_from_dict(_read_yaml(path), source=path, base_dir=path.parent)
