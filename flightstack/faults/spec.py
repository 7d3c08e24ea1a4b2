"""Fault specifications: ``--fault KIND[:KEY=VALUE,...]``, shared by ``flightstack fly``, ``emulate`` and ``onboard``.

Off by default: without a ``--fault`` option no process does anything differently. A specification names a fault
kind and its options; :meth:`FaultSpec.parse` validates it (a :class:`~flightstack.config.ConfigError` names the
offending key) and ``str(spec)`` gives it back in canonical form, which is what ``fly`` passes to its children.
Each kind belongs to one layer, the process that injects it:

========================  =========  ==========================================================================
kind                      layer      fault
========================  =========  ==========================================================================
``mocap-dropout``         emulator   no mocap frames for ``for_s``
``mocap-outlier``         emulator   frames displaced by ``offset_m`` along the world x axis for ``for_s``
                                     (0: one frame)
``mocap-frozen``          emulator   frames keep coming, but their time stamp stays at the first one's for
                                     ``for_s``
``mocap-wrong-body``      emulator   frames carry the pose of vehicle ``body`` for ``for_s``
``pilot-mode``            emulator   the pilot flips the mode switch: the autopilot changes to ``mode``
                                     (``hold``, ``land`` or ``rtl``)
``reboot``                emulator   the autopilot reboots: silent for ``for_s`` (motors off), then back
                                     disarmed, in hold, with its clock restarted
``stall``                 emulator   the emulator's loop stops for ``for_s`` seconds of wall time at world time
                                     ``at_s`` (an overloaded or suspended host); the world then catches up or
                                     gives the time up, and its stamps say so
``qp-fail``               onboard    every QP of the NMPC fails for ``for_s`` (0: one control step)
``nan-estimate``          onboard    the state estimate is NaN for ``for_s`` (0: one control step)
``clock-skew``            onboard    the process's team clock (the neighbour channel's signing and state
                                     times, and the neighbour table's) runs ``offset_s`` ahead of the wall
                                     clock, the whole run (a companion whose clock is off)
``kill``                  fly        SIGKILL to the vehicle's onboard process
``kill-emulator``         fly        SIGKILL to the emulator
``neighbours``            fly        impairs the neighbour channel from vehicle ``from`` to vehicle ``to``
                                     (each optional: every vehicle)
``px4-link``              fly        impairs the vehicle's PX4 link, ``direction`` ``up`` (to the autopilot),
                                     ``down`` or ``both``
``mocap-link``            fly        impairs the vehicle's mocap stream
``hostile``               fly        an attacker on the neighbour channel sends ``attack`` traffic to vehicle
                                     ``to`` (default every vehicle): ``wrong-key`` (forged states signed with
                                     another key, some with future time stamps), ``replay`` (the team's own
                                     packets, recorded and sent again 1 s later), ``junk`` (unsigned and
                                     truncated packets, random and oversized datagrams, fake vehicle ids),
                                     ``insider`` (the console's keyring speaks as another vehicle) or
                                     ``time-forgery`` (the impersonated vehicle's own keyring: signing and
                                     state times up to 4.9 s off, ahead and behind)
========================  =========  ==========================================================================

Impairment options (``neighbours``, ``px4-link``, ``mocap-link``): ``loss``, ``duplicate``, ``reorder``,
``corrupt`` (probabilities), ``delay_s``, ``jitter_s`` and ``seed``, as in
:class:`flightstack.comms.netem.ImpairmentConfig`.

When: ``at_s`` and ``for_s``. Emulator faults count ``at_s`` from the vehicle's takeoff (``clock=takeoff``, the
default: the emulator does not know when the team's mission starts) or from the emulator's start
(``clock=world``); onboard and fly faults count it on the vehicle's mission clock (``fly`` reads the mission start
from the vehicle's table; a fault without ``vehicle`` follows the first vehicle to start). A network fault without
``at_s`` acts for the whole run; one without ``for_s`` lasts until the end.

Examples: ``mocap-dropout:vehicle=0,at_s=9,for_s=1``, ``neighbours:loss=0.3,delay_s=0.1``,
``px4-link:vehicle=0,direction=up,loss=1,at_s=5``, ``kill-emulator:at_s=6``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from flightstack.config import ConfigError

__all__ = ["IMPAIRMENT_KEYS", "KINDS", "LAYERS", "LOCKSTEP_KINDS", "FaultKind", "FaultSpec", "check_faults",
           "parse_faults"]

#: The layers that inject faults, and what error messages call them.
LAYERS = {"emulator": "the emulator", "onboard": "the onboard process", "fly": "flightstack fly"}
#: The options of a network impairment (the fields of :class:`flightstack.comms.netem.ImpairmentConfig`).
IMPAIRMENT_KEYS = ("loss", "delay_s", "jitter_s", "duplicate", "reorder", "corrupt", "seed")
_REQUIRED = object()


@dataclass(frozen=True)
class _Option:
    """One option of a fault kind: its type, default (``_REQUIRED``: must be given) and allowed values."""

    kind: type
    default: Any = None
    low: float = -math.inf
    high: float = math.inf
    choices: tuple[str, ...] = ()

    def allowed(self) -> str:
        if self.choices:
            return " or ".join(self.choices)
        what = "an integer" if self.kind is int else "a number"
        if math.isfinite(self.low) and math.isfinite(self.high):
            return f"{what} from {self.low:g} to {self.high:g}"
        return f"{what} >= {self.low:g}" if math.isfinite(self.low) else what

    def convert(self, text: Any, key_path: str) -> Any:
        """The option's value from text (or an already typed value); raises ConfigError."""
        if self.kind is str:
            value = str(text)
            if self.choices and value not in self.choices:
                raise ConfigError("unknown value", key_path=key_path, value=value, allowed=self.allowed())
            return value
        try:
            if isinstance(text, bool) or (self.kind is int and isinstance(text, float) and not text.is_integer()):
                raise ValueError
            value = self.kind(text)
        except (TypeError, ValueError, OverflowError):
            raise ConfigError("not a number" if self.kind is float else "not an integer", key_path=key_path,
                              value=text, allowed=self.allowed()) from None
        if not (math.isfinite(value) and self.low <= value <= self.high):
            raise ConfigError("out of range", key_path=key_path, value=value, allowed=self.allowed())
        return value


_VEHICLE = _Option(int, _REQUIRED, 0, 254)
_AT_REQUIRED = _Option(float, _REQUIRED, 0.0, 3600.0)
_AT_OPTIONAL = _Option(float, None, 0.0, 3600.0)
_FOR_REQUIRED = _Option(float, _REQUIRED, 1e-3, 3600.0)
_FOR_OPTIONAL = _Option(float, None, 0.0, 3600.0)
_CLOCK = _Option(str, "takeoff", choices=("takeoff", "world"))
_IMPAIRMENT = {
    "loss": _Option(float, 0.0, 0.0, 1.0), "delay_s": _Option(float, 0.0, 0.0, 10.0),
    "jitter_s": _Option(float, 0.0, 0.0, 10.0), "duplicate": _Option(float, 0.0, 0.0, 1.0),
    "reorder": _Option(float, 0.0, 0.0, 1.0), "corrupt": _Option(float, 0.0, 0.0, 1.0),
    "seed": _Option(int, 0, 0, 2**31 - 1),
}


@dataclass(frozen=True)
class FaultKind:
    """A kind of fault: the layer that injects it, what it does, its options.

    Attributes
    ----------
    layer : str
        ``"emulator"``, ``"onboard"`` or ``"fly"``.
    summary : str
        One line on what it does.
    options : mapping of str to _Option
        Allowed options with their types and defaults.
    """

    layer: str
    summary: str
    options: Mapping[str, _Option] = field(default_factory=dict)


def _emulator(summary: str, **extra: _Option) -> FaultKind:
    return FaultKind("emulator", summary, {"vehicle": _VEHICLE, "at_s": _AT_REQUIRED, "clock": _CLOCK, **extra})


KINDS: dict[str, FaultKind] = {
    "mocap-dropout": _emulator("no mocap frames", for_s=_FOR_REQUIRED),
    "mocap-outlier": _emulator("mocap frames displaced along x", for_s=_Option(float, 0.0, 0.0, 3600.0),
                               offset_m=_Option(float, 2.0, -100.0, 100.0)),
    "mocap-frozen": _emulator("mocap time stamps frozen", for_s=_FOR_REQUIRED),
    "mocap-wrong-body": _emulator("mocap frames of another body", for_s=_FOR_REQUIRED, body=_VEHICLE),
    "pilot-mode": _emulator("the pilot changes the flight mode", mode=_Option(str, _REQUIRED,
                                                                              choices=("hold", "land", "rtl"))),
    "reboot": _emulator("the autopilot reboots", for_s=_Option(float, 2.0, 0.1, 60.0)),
    "stall": FaultKind("emulator", "the emulator's loop stalls", {"at_s": _AT_REQUIRED,
                                                                  "for_s": _Option(float, _REQUIRED, 0.0, 60.0)}),
    "qp-fail": FaultKind("onboard", "the NMPC's QP fails", {"vehicle": _VEHICLE, "at_s": _AT_REQUIRED,
                                                          "for_s": _Option(float, 0.0, 0.0, 3600.0)}),
    "nan-estimate": FaultKind("onboard", "the state estimate is NaN", {"vehicle": _VEHICLE, "at_s": _AT_REQUIRED,
                                                                      "for_s": _Option(float, 0.0, 0.0, 3600.0)}),
    "clock-skew": FaultKind("onboard", "the team clock is off", {"vehicle": _VEHICLE,
                                                                 "offset_s": _Option(float, _REQUIRED, -60.0, 60.0)}),
    "kill": FaultKind("fly", "SIGKILL to an onboard process", {"vehicle": _VEHICLE, "at_s": _AT_REQUIRED}),
    "kill-emulator": FaultKind("fly", "SIGKILL to the emulator", {"at_s": _AT_REQUIRED}),
    "neighbours": FaultKind("fly", "impaired neighbour channel", {
        "from": _Option(int, None, 0, 254), "to": _Option(int, None, 0, 254), "at_s": _AT_OPTIONAL,
        "for_s": _FOR_OPTIONAL, **_IMPAIRMENT}),
    "px4-link": FaultKind("fly", "impaired PX4 link", {
        "vehicle": _VEHICLE, "direction": _Option(str, "both", choices=("both", "up", "down")),
        "at_s": _AT_OPTIONAL, "for_s": _FOR_OPTIONAL, **_IMPAIRMENT}),
    "mocap-link": FaultKind("fly", "impaired mocap stream", {
        "vehicle": _VEHICLE, "at_s": _AT_OPTIONAL, "for_s": _FOR_OPTIONAL, **_IMPAIRMENT}),
    "hostile": FaultKind("fly", "hostile traffic on the neighbour channel", {
        "to": _Option(int, None, 0, 254), "attack": _Option(str, _REQUIRED, choices=(
            "wrong-key", "replay", "junk", "insider", "time-forgery")),
        "rate_hz": _Option(float, 50.0, 0.1, 2000.0), "at_s": _AT_OPTIONAL, "for_s": _FOR_OPTIONAL}),
}

_HELP = "KIND[:KEY=VALUE,...] with KIND one of " + ", ".join(KINDS)


@dataclass(frozen=True)
class FaultSpec:
    """One fault to inject (see the module notes).

    Attributes
    ----------
    kind : str
        A key of :data:`KINDS`.
    options : tuple of (str, value)
        The options given (typed, sorted by name); the kind's defaults fill in the rest (:meth:`get`).

    Raises
    ------
    ConfigError
        On an unknown kind or option, a missing required option, a value of the wrong type or out of range.
    """

    kind: str
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError("unknown fault kind", key_path="fault", value=self.kind, allowed=", ".join(KINDS))
        allowed = KINDS[self.kind].options
        given = dict(self.options.items() if isinstance(self.options, Mapping) else self.options)
        typed: dict[str, Any] = {}
        for key, value in given.items():
            if key not in allowed:
                raise ConfigError("unknown option", key_path=f"fault {self.kind}", value=key,
                                  allowed=", ".join(allowed))
            typed[key] = allowed[key].convert(value, f"fault {self.kind}.{key}")
        for key, option in allowed.items():
            if option.default is _REQUIRED and key not in typed:
                raise ConfigError("missing option", key_path=f"fault {self.kind}.{key}", allowed=option.allowed())
        if self.kind == "mocap-wrong-body" and typed["body"] == typed["vehicle"]:
            raise ConfigError("the wrong body must be another vehicle's", key_path="fault mocap-wrong-body.body",
                              value=typed["body"], allowed=f"a vehicle id other than {typed['vehicle']}")
        object.__setattr__(self, "options", tuple(sorted(typed.items())))

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """A specification from ``KIND[:KEY=VALUE,...]``.

        Parameters
        ----------
        text : str

        Returns
        -------
        FaultSpec

        Raises
        ------
        ConfigError
            If the text is not a valid specification.
        """
        kind, _, rest = str(text).strip().partition(":")
        options: dict[str, str] = {}
        for item in (part.strip() for part in rest.split(",")) if rest.strip() else ():
            key, sep, value = item.partition("=")
            if not sep or not key.strip() or not value.strip():
                raise ConfigError("not KEY=VALUE", key_path=f"fault {kind}", value=item, allowed=_HELP)
            if key.strip() in options:
                raise ConfigError("option given twice", key_path=f"fault {kind}", value=key.strip())
            options[key.strip()] = value.strip()
        return cls(kind.strip(), tuple(options.items()))

    def __str__(self) -> str:
        def text(value: Any) -> str:
            return format(value, "g") if isinstance(value, float) else str(value)

        return self.kind + "".join(f"{':' if i == 0 else ','}{k}={text(v)}" for i, (k, v) in enumerate(self.options))

    def get(self, key: str) -> Any:
        """The value of option ``key`` (its default when not given)."""
        option = KINDS[self.kind].options.get(key)
        if option is None:
            raise KeyError(f"fault {self.kind} has no option {key!r}")
        return dict(self.options).get(key, option.default)

    @property
    def layer(self) -> str:
        """The process that injects it: ``"emulator"``, ``"onboard"`` or ``"fly"``."""
        return KINDS[self.kind].layer

    @property
    def vehicle(self) -> int | None:
        """The vehicle it acts on (``None``: not one vehicle's)."""
        return self.get("vehicle") if "vehicle" in KINDS[self.kind].options else None

    @property
    def at_s(self) -> float | None:
        """When it starts on its layer's clock, s (``None``: from the start of the run)."""
        return self.get("at_s") if "at_s" in KINDS[self.kind].options else None

    @property
    def for_s(self) -> float | None:
        """How long it lasts, s (``None``: until the end; 0: one event)."""
        return self.get("for_s") if "for_s" in KINDS[self.kind].options else 0.0

    def active(self, t_s: float | None) -> bool:
        """Whether a fault with a duration acts at ``t_s`` on its layer's clock (``None``: that clock has not
        started yet)."""
        if t_s is None:
            return self.at_s is None
        start = self.at_s if self.at_s is not None else -math.inf
        length = self.for_s if self.for_s is not None else math.inf
        return start <= t_s < start + length

    def impairment(self) -> dict[str, Any]:
        """The impairment options of a network fault (``loss``, ``delay_s``, ...), defaults filled in."""
        return {key: self.get(key) for key in IMPAIRMENT_KEYS if key in KINDS[self.kind].options}

    def vehicle_ids(self) -> list[int]:
        """Every vehicle id the specification names (``vehicle``, ``body``, ``from``, ``to``)."""
        return [v for key in ("vehicle", "body", "from", "to") if key in KINDS[self.kind].options
                and (v := self.get(key)) is not None]


def parse_faults(texts: Iterable[str]) -> tuple[FaultSpec, ...]:
    """Parse several ``--fault`` values (raises ConfigError on the first bad one)."""
    return tuple(FaultSpec.parse(text) for text in texts)


#: Kinds that act on simulated time alone, so that they keep their meaning in lockstep (``fly --lockstep``): the
#: emulator's and the onboard process's, but for ``stall`` (wall time), ``reboot`` (a silent autopilot cannot
#: pass on the companion's tick answers) and ``clock-skew`` (the wall clocks of companions).  ``fly``'s own
#: (proxies, attackers, kills) run on the wall clock.
LOCKSTEP_KINDS = frozenset(name for name, kind in KINDS.items()
                           if kind.layer in ("emulator", "onboard") and name not in ("stall", "reboot", "clock-skew"))


def check_faults(faults: Sequence[FaultSpec], *, vehicle_ids: Sequence[int] | None = None,
                 layer: str | None = None) -> None:
    """Raise ConfigError unless every fault is a :class:`FaultSpec`, every vehicle it names is one of
    ``vehicle_ids`` and (with ``layer``) it is of that layer.

    Parameters
    ----------
    faults : sequence of FaultSpec
    vehicle_ids : sequence of int, optional
        The mission's vehicle ids.
    layer : str, optional
        The layer the faults are handed to.
    """
    for spec in faults:
        if not isinstance(spec, FaultSpec):
            raise ConfigError("not a fault specification", key_path="faults", value=spec, allowed=_HELP)
        if layer is not None and spec.layer != layer:
            raise ConfigError(f"{spec.kind} is injected by {LAYERS[spec.layer]}, not by {LAYERS[layer]}",
                              key_path="fault", value=str(spec), allowed=f"what {LAYERS[layer]} injects: "
                              + ", ".join(f"{k} ({v.summary})" for k, v in KINDS.items() if v.layer == layer))
        for vid in spec.vehicle_ids() if vehicle_ids is not None else ():
            if vid not in vehicle_ids:
                raise ConfigError("no such vehicle in the mission", key_path=f"fault {spec.kind}", value=vid,
                                  allowed=f"one of {sorted(vehicle_ids)}")
