"""Fault injection in the emulator (``flightstack emulate --fault SPEC``): what the lab's mocap system, a pilot or
the autopilot itself can do wrong.

Only faults of the emulator layer (see :mod:`flightstack.faults.spec`) are injected here:

- ``mocap-dropout``, ``mocap-outlier``, ``mocap-frozen``, ``mocap-wrong-body`` change the frames of the vehicle's
  mocap stream (:attr:`flightstack.emulator.mocap.MocapPublisher.frame_filter`); a wrong body's pose is that
  body's true pose, without noise;
- ``pilot-mode`` asks the autopilot for the mode as the mode switch of an RC transmitter would (the autopilot may
  refuse it, as PX4 would: no position estimate for hold, say);
- ``reboot`` restarts the vehicle's autopilot (:meth:`flightstack.emulator.vehicle.EmulatedVehicle.reboot`).

Times: ``at_s`` counts from the vehicle's takeoff (the first time it leaves the ground armed) unless the fault says
``clock=world`` (world time since the emulator started). Every start and end is logged and kept in
:attr:`VehicleFaults.events` (the emulator's summary lists them under ``faults``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from flightstack.emulator.autopilot import MODE_HOLD, MODE_LAND, MODE_NAMES, MODE_RTL
from flightstack.faults.spec import FaultSpec

if TYPE_CHECKING:
    from flightstack.emulator.vehicle import EmulatedVehicle

__all__ = ["VehicleFaults", "faults_by_vehicle"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

_MODES = {"hold": MODE_HOLD, "land": MODE_LAND, "rtl": MODE_RTL}
_MOCAP_KINDS = ("mocap-dropout", "mocap-outlier", "mocap-frozen", "mocap-wrong-body")


class VehicleFaults:
    """The emulator faults of one vehicle.

    Parameters
    ----------
    vehicle : EmulatedVehicle
    specs : sequence of FaultSpec
        This vehicle's faults (emulator layer).
    body_state : callable
        ``body_state(vehicle_id) -> ndarray (13,)``: another vehicle's true state (for ``mocap-wrong-body``).
    stamp_clock : callable
        ``stamp_clock(t_world_s) -> Unix s``: the emulator's stamp clock (the time its telemetry says), for the
        events' ``t_unix_s``.

    Attributes
    ----------
    events : list of dict
        ``{"fault", "event", "t_world_s", "t_fault_s", "t_unix_s"}`` (world time, fault clock, stamp clock) for every
        start (``"start"``), end (``"end"``) and one-shot action (``"fired"``), and ``"takeoff"`` when the fault
        clock starts.
    """

    def __init__(self, vehicle: EmulatedVehicle, specs: Sequence[FaultSpec],
                 body_state: Callable[[int], Array], stamp_clock: Callable[[float], float]) -> None:
        self.vehicle = vehicle
        self.stamp_clock = stamp_clock
        self.specs = tuple(specs)
        self.body_state = body_state
        self.takeoff_s: float | None = None
        self.events: list[dict[str, Any]] = []
        self._on = [False] * len(self.specs)
        self._done = [False] * len(self.specs)
        self._frozen_usec: dict[int, int] = {}

    def _clock(self, spec: FaultSpec, t_s: float) -> float | None:
        if spec.get("clock") == "world":
            return t_s
        return None if self.takeoff_s is None else t_s - self.takeoff_s

    def _event(self, spec: FaultSpec | None, what: str, t_s: float) -> None:
        t_fault = None if spec is None else self._clock(spec, t_s)
        self.events.append({"fault": str(spec) if spec is not None else None, "event": what,
                            "t_world_s": round(t_s, 4), "t_fault_s": None if t_fault is None else round(t_fault, 4),
                            "t_unix_s": round(self.stamp_clock(t_s), 3)})
        log.warning("%s: fault injection: %s %s at world time %.3f s", self.vehicle.name, what,
                    spec if spec is not None else "(fault clock starts)", t_s)

    def update(self, t_s: float) -> None:
        """Advance the faults to world time ``t_s`` (called before every batch of physics steps)."""
        if self.takeoff_s is None and self.vehicle.autopilot.has_taken_off:
            self.takeoff_s = t_s
            self._event(None, "takeoff", t_s)
        for i, spec in enumerate(self.specs):
            t = self._clock(spec, t_s)
            if spec.kind in ("pilot-mode", "reboot"):
                if not self._done[i] and t is not None and t >= spec.at_s:
                    self._done[i] = True
                    self._fire(spec, t_s)
                continue
            if spec.for_s == 0.0:  # a one-frame fault: mocap_frame() fires it
                continue
            on = spec.active(t) if t is not None else False
            if on != self._on[i]:
                self._on[i] = on
                self._event(spec, "start" if on else "end", t_s)
                if not on:
                    self._frozen_usec.pop(i, None)

    def _fire(self, spec: FaultSpec, t_s: float) -> None:
        self._event(spec, "fired", t_s)
        if spec.kind == "reboot":
            self.vehicle.reboot(t_s, float(spec.for_s or 0.0))
            return
        mode = _MODES[spec.get("mode")]
        result = self.vehicle.autopilot.request_mode(mode[0], mode[1], t_s)
        self.vehicle.counters["pilot_mode_changes"] += 1
        log.warning("%s: the pilot switched to %s: result %d", self.vehicle.name, MODE_NAMES[mode], result)

    def mocap_frame(self, t_s: float, pos_enu_m: Array, q_wxyz: Array,
                    time_usec: int) -> tuple[Array, Array, int] | None:
        """A mocap frame as the faulty mocap system sends it (``None``: not sent).

        Parameters
        ----------
        t_s : float
            World time of the capture, s.
        pos_enu_m : ndarray, shape (3,)
        q_wxyz : ndarray, shape (4,)
            The frame's pose (FLU -> ENU).
        time_usec : int
            Its capture time stamp, us.

        Returns
        -------
        tuple of (ndarray, ndarray, int) or None
        """
        for i, spec in enumerate(self.specs):
            if spec.kind not in _MOCAP_KINDS:
                continue
            if spec.for_s == 0.0:
                t = self._clock(spec, t_s)
                if self._done[i] or t is None or t < spec.at_s:
                    continue
                self._done[i] = True
                self._event(spec, "fired", t_s)
            elif not self._on[i]:
                continue
            self.vehicle.counters[f"fault_{spec.kind}_frames"] += 1
            if spec.kind == "mocap-dropout":
                return None
            if spec.kind == "mocap-outlier":
                pos_enu_m = pos_enu_m + np.array([float(spec.get("offset_m")), 0.0, 0.0])
            elif spec.kind == "mocap-frozen":
                time_usec = self._frozen_usec.setdefault(i, time_usec)
            else:
                other = self.body_state(int(spec.get("body")))
                pos_enu_m, q_wxyz = other[0:3].copy(), other[6:10].copy()
        return pos_enu_m, q_wxyz, time_usec


def faults_by_vehicle(faults: Sequence[FaultSpec], vehicle_ids: Sequence[int]) -> dict[int, list[FaultSpec]]:
    """The faults of each vehicle, by mission index (``vehicle_ids[k]`` is vehicle ``k``'s id)."""
    out: dict[int, list[FaultSpec]] = {}
    for spec in faults:
        if spec.vehicle is not None:
            out.setdefault(list(vehicle_ids).index(spec.vehicle), []).append(spec)
    return out

