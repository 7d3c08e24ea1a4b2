"""Fault injection in the onboard process (``flightstack onboard --fault SPEC``, a debug option).

Faults of the controller's inputs and of its solver, on the vehicle's mission clock (seconds since its mission
started; nothing happens before), and of the process's clock:

- ``nan-estimate``: the state estimate handed to the phase logic, the controller and the neighbour broadcast is NaN
  (the estimator itself is untouched and recovers nothing: the fault is in what leaves it);
- ``qp-fail``: every QP the NMPC solves fails, exactly as when DAQP returns an error, so the NMPC's own failure
  handling (the previous plan replayed, then the braking fallback) is what is exercised.

- ``clock-skew``: the team clock (the time the neighbour channel signs and stamps with and checks against, and
  the neighbour table's) runs ``offset_s`` ahead of the wall clock for the whole run, as on a companion whose clock
  is off; the estimator, the autopilot link and the phase logic keep the wall clock.

``for_s = 0`` makes a controller fault last one control step. Each control step with a fault counts
``fault_<kind>_steps`` in the process's counters (``onboard.json``) and the first one of each fault is logged.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from flightstack.control.nmpc import EcbfNmpc
from flightstack.control.sqp import DAQP_EXIT_ITERATION_LIMIT
from flightstack.estimation.ekf import Estimate
from flightstack.faults.spec import FaultSpec, check_faults

__all__ = ["OnboardFaults"]

log = logging.getLogger(__name__)


def _failing_qp_solver(H: Any, f: Any, *args: Any, **kwargs: Any) -> tuple[Any, float, int, dict[str, Any]]:
    """A QP solver that fails every QP as DAQP does when it runs out of iterations."""
    return np.full(len(f), np.nan), math.nan, DAQP_EXIT_ITERATION_LIMIT, {}


class OnboardFaults:
    """The onboard faults of one vehicle.

    Parameters
    ----------
    faults : sequence of FaultSpec
        Onboard faults of this vehicle.
    vehicle_id : int

    Raises
    ------
    ConfigError
        If a fault is not an onboard fault of this vehicle.
    """

    def __init__(self, faults: Sequence[FaultSpec], vehicle_id: int) -> None:
        check_faults(faults, vehicle_ids=[vehicle_id], layer="onboard")
        self.faults = tuple(faults)
        #: Injected control steps, ``fault_<kind>_steps`` (the onboard process reports them with its own).
        self.counters: Counter[str] = Counter()
        self._steps: list[int] = [0] * len(self.faults)
        self._working_qp_solver: Any = None  # the solver a qp-fail step replaced, put back after it

    def _on(self, kind: str, t_mission_s: float | None) -> bool:
        """Whether a fault of ``kind`` acts in this control step (counts and logs it)."""
        hit = False
        for i, spec in enumerate(self.faults):
            if spec.kind != kind or t_mission_s is None or t_mission_s < (spec.at_s or 0.0):
                continue
            if (spec.for_s == 0.0 and self._steps[i] == 0) or spec.active(t_mission_s):
                if self._steps[i] == 0:
                    log.warning("fault injection: %s from mission time %.3f s", spec, t_mission_s)
                self._steps[i] += 1
                self.counters[f"fault_{kind}_steps"] += 1
                hit = True
        return hit

    def team_clock(self, now_s: float) -> float:
        """The team clock at wall time ``now_s`` (Unix s): ``now_s`` plus every ``clock-skew`` offset (counted as
        ``fault_clock-skew_steps`` when there is one)."""
        offset_s = sum(float(spec.get("offset_s")) for spec in self.faults if spec.kind == "clock-skew")
        if offset_s:
            if not self.counters["fault_clock-skew_steps"]:
                log.warning("fault injection: the team clock runs %+.3f s off the wall clock", offset_s)
            self.counters["fault_clock-skew_steps"] += 1
        return now_s + offset_s

    def estimate(self, t_mission_s: float | None, estimate: Estimate) -> Estimate:
        """The estimate as the faulty estimator hands it over (NaN state during ``nan-estimate``)."""
        if not self._on("nan-estimate", t_mission_s):
            return estimate
        return dataclasses.replace(estimate, state=np.full_like(estimate.state, np.nan))

    def arm_controller(self, nmpc: EcbfNmpc, t_mission_s: float | None) -> None:
        """Before the control step: make every QP of this step fail during ``qp-fail``, and put the controller's own
        QP solver back after it."""
        failing = self._on("qp-fail", t_mission_s)
        if failing and nmpc.sqp.qp_solver is not _failing_qp_solver:
            self._working_qp_solver = nmpc.sqp.qp_solver
            nmpc.sqp.qp_solver = _failing_qp_solver
        elif not failing and self._working_qp_solver is not None:
            nmpc.sqp.qp_solver, self._working_qp_solver = self._working_qp_solver, None
