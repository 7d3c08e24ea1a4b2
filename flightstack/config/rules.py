"""The machinery of the validated configuration: the error, the field rules and the generic section reader.

Each dataclass field of :mod:`flightstack.config.schema` carries a *rule* in its metadata (a number with bounds, a
list of three numbers, one of some words, a nested section, ...). ``__post_init__`` applies the rules (type check,
range check, conversion to float and tuple) and then the cross-field checks of the class. The YAML reader uses the
same fields to know the allowed keys, the required keys and how to build nested sections, so a new field needs one
line.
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.errors import FlightstackError

_NO_VALUE: Any = object()  # "no value to report" marker of ConfigError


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


_RATIO_TOLERANCE = 1e-9  # how close horizon/dt and control period/plant step must be to an integer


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
