"""The neighbour table: the other vehicles' latest states, checked and extrapolated for the controller.

A :class:`NeighbourTable` keeps the newest accepted state of each neighbour and hands the NMPC the neighbours
extrapolated to the control step's time (:meth:`NeighbourTable.others`); a neighbour that falls silent stays in
the constraints as a growing, then persistent, hazard (:class:`NeighbourStatus`).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flightstack.comms.neighbour_wire import MAX_VEHICLE_ID, NeighbourState, Phase
from flightstack.config import check_numbers, vehicle_name
from flightstack.control.nmpc import Other
from flightstack.enums import TextEnum

__all__ = [
    "NeighbourReport",
    "NeighbourStatus",
    "NeighbourTable",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

# --------------------------------------------------------------------------------------------------------------------
# The neighbour table


class NeighbourStatus(TextEnum):
    """How a neighbour is handed to the controller (see :class:`NeighbourTable`)."""

    #: Extrapolated at constant velocity from its newest good state.
    FRESH = "fresh"
    #: Silent (or estimator failed) for longer than ``stale_after_s``: held in place, radius growing.
    SILENT = "silent"
    #: Silent so long that the radius growth reached its limit: a static obstacle until it talks again.
    HAZARD = "hazard"
    #: Only failed estimates received so far: nothing to hand to the controller.
    NO_STATE = "no_state"


@dataclass(frozen=True)
class NeighbourReport:
    """One neighbour's line of :meth:`NeighbourTable.report`.

    Attributes
    ----------
    vehicle_id : int
        Its id.
    ident : str
        Its name (``Other.ident``).
    status : NeighbourStatus
        Fresh, silent, hazard or no state.
    age_s : float
        Report time minus the time of its newest good state, s (NaN without one).
    heard_age_s : float
        Report time minus the arrival time of its newest state (good or not), s.
    quality : int
        Quality of its newest state.
    phase : Phase
        Phase of its newest state.
    estimator_failed : bool
        Whether its newest state reports a failed estimate.
    radius_m : float
        Radius handed to the controller, m (NaN without a good state).
    radius_growth_m : float
        How much of that is growth for silence, m.
    pos_enu_m : ndarray, shape (3,)
        Position handed to the controller, ENU, m (NaN without a good state).
    updates : int
        States accepted from it.
    """

    vehicle_id: int
    ident: str
    status: NeighbourStatus
    age_s: float
    heard_age_s: float
    quality: int
    phase: Phase
    estimator_failed: bool
    radius_m: float
    radius_growth_m: float
    pos_enu_m: Array
    updates: int

    def as_row(self) -> dict[str, float | int | str | bool]:
        """Flat scalar columns for a run table (``pos_enu_m`` as ``x_m``, ``y_m``, ``z_m``)."""
        return {"vehicle_id": self.vehicle_id, "ident": self.ident, "status": self.status.value,
                "age_s": self.age_s, "heard_age_s": self.heard_age_s, "quality": self.quality,
                "phase": self.phase.value, "estimator_failed": self.estimator_failed, "radius_m": self.radius_m,
                "radius_growth_m": self.radius_growth_m, "x_m": float(self.pos_enu_m[0]),
                "y_m": float(self.pos_enu_m[1]), "z_m": float(self.pos_enu_m[2]), "updates": self.updates}


@dataclass
class _Entry:
    newest: NeighbourState
    heard_s: float
    good: NeighbourState | None = None
    updates: int = 0
    status: NeighbourStatus | None = None  # as last evaluated, for logging transitions


@dataclass(frozen=True)
class _View:
    status: NeighbourStatus
    pos_enu_m: Array
    vel_enu_m_s: Array
    radius_m: float
    growth_m: float
    age_s: float


_NAN3 = np.full(3, math.nan)
_NAN3.flags.writeable = False
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


class NeighbourTable:
    """The other vehicles' newest states, handed to the controller extrapolated to the control step's time.

    Parameters
    ----------
    own_id : int
        This vehicle's id (its own states are ignored).
    v_max_m_s : float
        Speed bound of every vehicle, m/s: how fast a silent neighbour's reachable set grows.
    stale_after_s : float, optional
        A neighbour whose newest good state is older than this is silent.
    max_radius_growth_m : float, optional
        Growth limit of a silent neighbour's radius; reaching it makes the neighbour a hazard.
    max_neighbours : int, optional
        Table size; states of further vehicles are dropped (counted ``full``), never an entry already there.
    allowed_ids : iterable of int, optional
        The mission's vehicle ids; states of other ids are dropped (counted ``not_allowed``).
    min_quality : int, optional
        A state whose quality is below this (``-1``, failed, always is) or whose position or velocity is not finite
        counts as a failed estimate.

    Raises
    ------
    ConfigError
        On an out-of-range parameter.

    Notes
    -----
    With ``age = t - t_good`` (``t_good`` the time of the newest good state), ``T = stale_after_s``,
    ``G = max_radius_growth_m``, :meth:`others` gives

    * ``age <= T`` (fresh): position ``p + v age``, velocity ``v``, radius ``r``;
    * ``age > T`` (silent): position ``p + v T``, velocity 0, radius ``r + min(v_max (age - T), G)``: the ball the
      neighbour can have reached flying at most at ``v_max`` since it was last extrapolated;
    * once ``v_max (age - T) >= G`` (hazard): the same, kept until a newer good state arrives.

    A neighbour that reports a failed estimate is handled as silent from its last good state. A warning is logged
    when a neighbour turns silent, when it becomes a hazard and when it reports a failed estimate; recovery is
    logged at info level.

    Attributes
    ----------
    counters : Counter
        ``accepted``, ``failed`` (accepted states with a failed estimate), ``older`` (not newer than the newest),
        ``own``, ``not_allowed``, ``full``.
    """

    def __init__(self, own_id: int, v_max_m_s: float, *, stale_after_s: float = 0.25,
                 max_radius_growth_m: float = 1.0, max_neighbours: int = 64,
                 allowed_ids: Iterable[int] | None = None, min_quality: int = 0) -> None:
        check_numbers((
            ("own_id", own_id, lambda v: 0 <= v <= MAX_VEHICLE_ID, f"0..{MAX_VEHICLE_ID}"),
            ("v_max_m_s", v_max_m_s, lambda v: v > 0.0, "> 0 m/s"),
            ("stale_after_s", stale_after_s, lambda v: v >= 0.0, ">= 0 s"),
            ("max_radius_growth_m", max_radius_growth_m, lambda v: v >= 0.0, ">= 0 m"),
            ("max_neighbours", max_neighbours, lambda v: v >= 1, ">= 1"),
            ("min_quality", min_quality, lambda v: 0 <= v <= 100, "0..100"),
        ), integer=("own_id", "max_neighbours", "min_quality"))
        self.own_id = int(own_id)
        self.v_max_m_s = float(v_max_m_s)
        self.stale_after_s = float(stale_after_s)
        self.max_radius_growth_m = float(max_radius_growth_m)
        self.max_neighbours = int(max_neighbours)
        self.allowed_ids = None if allowed_ids is None else frozenset(int(i) for i in allowed_ids)
        self.min_quality = int(min_quality)
        self.counters: Counter[str] = Counter()
        self._entries: dict[int, _Entry] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, vehicle_id: object) -> bool:
        return vehicle_id in self._entries

    def _is_good(self, state: NeighbourState) -> bool:
        return (state.quality >= 0 and state.quality >= self.min_quality
                and bool(np.isfinite(state.pos_enu_m).all() and np.isfinite(state.vel_enu_m_s).all()))

    def update(self, state: NeighbourState, now_s: float) -> bool:
        """Take a received state.

        Parameters
        ----------
        state : NeighbourState
            A neighbour's state.
        now_s : float
            Arrival time (local wall clock), Unix s.

        Returns
        -------
        bool
            Whether it was kept (the newest of an allowed neighbour other than this vehicle).
        """
        vid = state.vehicle_id
        entry = self._entries.get(vid)
        if vid == self.own_id:
            reason = "own"
        elif self.allowed_ids is not None and vid not in self.allowed_ids:
            reason = "not_allowed"
        elif entry is None and len(self._entries) >= self.max_neighbours:
            reason = "full"
            if self.counters[reason] == 0:
                log.warning("neighbour table full (%d entries): dropping vehicle %d", self.max_neighbours, vid)
        elif entry is not None and state.t_s <= entry.newest.t_s:
            reason = "older"
        else:
            reason = ""
        if reason:
            self.counters[reason] += 1
            return False
        good = self._is_good(state)
        if entry is None:
            entry = self._entries[vid] = _Entry(newest=state, heard_s=now_s)
            log.info("new neighbour %s", vehicle_name(vid))
        elif not good and self._is_good(entry.newest):
            log.warning("neighbour %s reports a failed estimate (quality %d): held like a silent one from its last "
                        "good state", vehicle_name(vid), state.quality)
        entry.newest, entry.heard_s = state, now_s
        entry.updates += 1
        if good:
            entry.good = state
        else:
            self.counters["failed"] += 1
        self.counters["accepted"] += 1
        return True

    def _view(self, vid: int, entry: _Entry, t_s: float) -> _View:
        good = entry.good
        if good is None:
            view = _View(NeighbourStatus.NO_STATE, _NAN3, _NAN3, math.nan, 0.0, math.nan)
        else:
            age = t_s - good.t_s
            if age <= self.stale_after_s:
                view = _View(NeighbourStatus.FRESH, good.pos_enu_m + good.vel_enu_m_s * age, good.vel_enu_m_s,
                             good.radius_m, 0.0, age)
            else:
                unbounded = self.v_max_m_s * (age - self.stale_after_s)
                growth = min(unbounded, self.max_radius_growth_m)
                status = NeighbourStatus.HAZARD if unbounded >= self.max_radius_growth_m else NeighbourStatus.SILENT
                view = _View(status, good.pos_enu_m + good.vel_enu_m_s * self.stale_after_s, _ZERO3,
                             good.radius_m + growth, growth, age)
        self._log_transition(vid, entry, view)
        return view

    def _log_transition(self, vid: int, entry: _Entry, view: _View) -> None:
        previous, entry.status = entry.status, view.status
        if previous is view.status or (previous is None and view.status is NeighbourStatus.FRESH):
            return
        name = vehicle_name(vid)
        if view.status is NeighbourStatus.SILENT:
            log.warning("neighbour %s silent for %.2f s: held at its extrapolated position, radius growing at "
                        "%.2f m/s", name, view.age_s, self.v_max_m_s)
        elif view.status is NeighbourStatus.HAZARD:
            log.warning("neighbour %s silent for %.2f s: now a hazard at %s with radius %.2f m until it talks again",
                        name, view.age_s, np.round(view.pos_enu_m, 2).tolist(), view.radius_m)
        elif view.status is NeighbourStatus.FRESH:
            log.info("neighbour %s fresh (newest good state %.2f s old)", name, view.age_s)

    def others(self, t_s: float) -> list[Other]:
        """The neighbours as the controller sees them at ``t_s`` (see the class notes), by vehicle id.

        Parameters
        ----------
        t_s : float
            Time of the control step, Unix s.

        Returns
        -------
        list of Other
            Quadrotors named :func:`~flightstack.config.vehicle_name`; neighbours without a good state are
            left out.
        """
        out: list[Other] = []
        for vid in sorted(self._entries):
            view = self._view(vid, self._entries[vid], t_s)
            if view.status is not NeighbourStatus.NO_STATE:
                out.append(Other(pos_enu_m=view.pos_enu_m, vel_enu_m_s=view.vel_enu_m_s, radius_m=view.radius_m,
                                 is_quadrotor=True, ident=vehicle_name(vid)))
        return out

    def statuses(self, t_s: float) -> list[NeighbourStatus]:
        """Every neighbour's status at ``t_s``, by vehicle id (the status column of :meth:`report`, without the
        rest of each report: what the onboard process counts at every tick)."""
        return [self._view(vid, self._entries[vid], t_s).status for vid in sorted(self._entries)]

    def report(self, t_s: float) -> list[NeighbourReport]:
        """Every neighbour's status at ``t_s``, by vehicle id, for logs and the run table."""
        out: list[NeighbourReport] = []
        for vid in sorted(self._entries):
            entry = self._entries[vid]
            view = self._view(vid, entry, t_s)
            out.append(NeighbourReport(
                vehicle_id=vid, ident=vehicle_name(vid), status=view.status, age_s=view.age_s,
                heard_age_s=t_s - entry.heard_s, quality=entry.newest.quality, phase=entry.newest.phase,
                estimator_failed=not self._is_good(entry.newest), radius_m=view.radius_m,
                radius_growth_m=view.growth_m, pos_enu_m=view.pos_enu_m, updates=entry.updates))
        return out
