"""Safety and goal metrics of a run, from ground-truth distances and positions.

- :class:`SafetyMonitor` counts the paper's *barrier violations*: a pair whose distance falls from at least its
  required distance ``d_s + r_i + r_j`` to below it is one violation; staying below adds nothing, leaving and
  re-entering counts again. *Collisions* are the same transitions for the contact distance ``r_i + r_j`` (the bodies
  touch). It also keeps the smallest margin ``distance - required`` over time and pairs, the per-pair minima and a
  list of events.
- :class:`GoalMonitor` records when each vehicle has reached its goal: within ``goal_tolerance_m`` of its
  reference's final point after the reference has ended.

Both are plain classes fed with arrays; they know nothing of the world or of the controllers, so the batch
simulation, the emulator and offline log analysis use them alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["EVENT_COLLISION", "EVENT_VIOLATION", "GoalMonitor", "SafetyEvent", "SafetyMonitor"]

Array = NDArray[np.float64]

#: ``SafetyEvent.kind`` of a barrier violation (distance fell below the required distance).
EVENT_VIOLATION = "violation"
#: ``SafetyEvent.kind`` of a collision (distance fell below the contact distance).
EVENT_COLLISION = "collision"


class _Pairs(Protocol):
    """What :meth:`SafetyMonitor.from_pairs` reads (e.g. :class:`flightstack.sim.world.PairSet`)."""

    names: Sequence[str]
    kinds: Sequence[str]
    required_m: ArrayLike
    contact_m: ArrayLike


@dataclass(frozen=True)
class SafetyEvent:
    """A pair crossing into its unsafe set (violation) or into contact (collision).

    Attributes
    ----------
    t_s : float
        Time of the first sample below the threshold, s.
    kind : str
        :data:`EVENT_VIOLATION` or :data:`EVENT_COLLISION`.
    pair : str
        Pair name, e.g. ``"v0-v1"``.
    distance_m : float
        Distance at that sample, m.
    threshold_m : float
        The distance crossed: required (violation) or contact (collision), m.
    """

    t_s: float
    kind: str
    pair: str
    distance_m: float
    threshold_m: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return asdict(self)


class SafetyMonitor:
    """Barrier violations, collisions and margins of a set of pairs, fed one distance sample at a time.

    Parameters
    ----------
    pair_names : sequence of str, length P
        Pair names (for events and per-pair results).
    required_m : array_like, shape (P,)
        Required distance of each pair, m (the barrier's ``D``).
    contact_m : array_like, shape (P,)
        Contact distance of each pair, m (sum of the radii); at most ``required_m``.
    kinds : sequence of str, length P, optional
        Pair kinds (``"quad"``, ``"obstacle"``), reported per pair.

    Notes
    -----
    Every pair is assumed safe before the first sample, so a pair that starts below its threshold counts once. A
    sample exactly at the threshold is safe (``distance >= required``). Non-finite distances are ignored (the pair
    keeps its previous state).
    """

    def __init__(self, pair_names: Sequence[str], required_m: ArrayLike, contact_m: ArrayLike,
                 kinds: Sequence[str] | None = None) -> None:
        self.pair_names: tuple[str, ...] = tuple(pair_names)
        n = len(self.pair_names)
        self.required_m = np.array(required_m, dtype=float).reshape(-1)
        self.contact_m = np.array(contact_m, dtype=float).reshape(-1)
        if self.required_m.shape != (n,) or self.contact_m.shape != (n,):
            raise ValueError(f"required_m and contact_m must have shape ({n},), got {self.required_m.shape} and "
                             f"{self.contact_m.shape}")
        self.kinds: tuple[str, ...] = tuple(kinds) if kinds is not None else ("",) * n
        if len(self.kinds) != n:
            raise ValueError(f"kinds must have {n} entries, got {len(self.kinds)}")
        self.violations = 0
        self.collisions = 0
        self.events: list[SafetyEvent] = []
        self.samples = 0
        self.last_t_s = math.nan
        self._unsafe = np.zeros(n, dtype=bool)
        self._any_unsafe = False  # self._unsafe.any(), kept with it
        self._touching = np.zeros(n, dtype=bool)
        self._violations_per_pair = np.zeros(n, dtype=np.int64)
        self._collisions_per_pair = np.zeros(n, dtype=np.int64)
        self.min_distance_m = np.full(n, math.inf)
        self.min_distance_t_s = np.full(n, math.nan)
        self._unsafe_time_s = np.zeros(n)

    @classmethod
    def from_pairs(cls, pairs: _Pairs) -> SafetyMonitor:
        """A monitor of the pairs of a :class:`flightstack.sim.world.PairSet` (or anything with its fields)."""
        return cls(pairs.names, pairs.required_m, pairs.contact_m, pairs.kinds)

    # ------------------------------------------------------------------ feeding
    def update(self, t_s: float, distances_m: ArrayLike) -> None:
        """Add one sample of every pair's distance.

        Parameters
        ----------
        t_s : float
            Sample time, s (increasing from call to call).
        distances_m : array_like, shape (P,)
            Centre-to-centre distances, m.
        """
        d = np.asarray(distances_m, dtype=float).reshape(-1)
        if d.shape != self.required_m.shape:
            raise ValueError(f"distances_m must have shape {self.required_m.shape}, got {d.shape}")
        t_s = float(t_s)
        finite = np.isfinite(d)
        if self.samples and math.isfinite(self.last_t_s):
            self._unsafe_time_s += self._unsafe * max(0.0, t_s - self.last_t_s)
        unsafe = np.where(finite, d < self.required_m, self._unsafe)
        touching = np.where(finite, d < self.contact_m, self._touching)
        for k in np.flatnonzero(unsafe & ~self._unsafe):
            self._violations_per_pair[k] += 1
            self.violations += 1
            self.events.append(SafetyEvent(t_s, EVENT_VIOLATION, self.pair_names[k], float(d[k]),
                                           float(self.required_m[k])))
        for k in np.flatnonzero(touching & ~self._touching):
            self._collisions_per_pair[k] += 1
            self.collisions += 1
            self.events.append(SafetyEvent(t_s, EVENT_COLLISION, self.pair_names[k], float(d[k]),
                                           float(self.contact_m[k])))
        self._unsafe = unsafe
        self._any_unsafe = bool(unsafe.any())
        self._touching = touching
        closer = finite & (d < self.min_distance_m)
        self.min_distance_m[closer] = d[closer]
        self.min_distance_t_s[closer] = t_s
        self.samples += 1
        self.last_t_s = t_s

    def update_series(self, times_s: ArrayLike, distances_m: ArrayLike) -> None:
        """Add a series of samples (the same as :meth:`update` for each, in one pass).

        Parameters
        ----------
        times_s : array_like, shape (K,)
            Sample times, s, increasing.
        distances_m : array_like, shape (K, P)
            Distances of every pair at each time, m.
        """
        times = np.asarray(times_s, dtype=float).reshape(-1)
        dist = np.asarray(distances_m, dtype=float).reshape(len(times), -1)
        if dist.shape[1] != self.required_m.shape[0]:
            raise ValueError(f"distances_m must have shape ({len(times)}, {self.required_m.shape[0]}), got "
                             f"{dist.shape}")
        if not len(times):
            return
        if not math.isfinite(float(dist.sum())):  # a non-finite sample keeps the previous state: sample by sample
            for t, row in zip(times, dist, strict=True):
                self.update(float(t), row)
            return
        smallest = dist.min(axis=0)
        if not self._any_unsafe and bool(np.all(smallest >= self.required_m)):  # the common case: all safe
            if bool(np.any(smallest < self.min_distance_m)):
                self._add_minima(times, dist)
            else:
                self.samples += len(times)
                self.last_t_s = float(times[-1])
            return
        unsafe = dist < self.required_m
        touching = dist < self.contact_m
        was_unsafe = np.vstack([self._unsafe[None, :], unsafe[:-1]])
        was_touching = np.vstack([self._touching[None, :], touching[:-1]])
        start = self.last_t_s if self.samples and math.isfinite(self.last_t_s) else times[0]
        dts = np.maximum(np.diff(times, prepend=start), 0.0)
        self._unsafe_time_s += np.sum(was_unsafe * dts[:, None], axis=0)
        entered_unsafe, entered_touching = unsafe & ~was_unsafe, touching & ~was_touching
        for k in np.flatnonzero(np.any(entered_unsafe | entered_touching, axis=1)):
            for pair in np.flatnonzero(entered_unsafe[k]):
                self._violations_per_pair[pair] += 1
                self.violations += 1
                self.events.append(SafetyEvent(float(times[k]), EVENT_VIOLATION, self.pair_names[pair],
                                               float(dist[k, pair]), float(self.required_m[pair])))
            for pair in np.flatnonzero(entered_touching[k]):
                self._collisions_per_pair[pair] += 1
                self.collisions += 1
                self.events.append(SafetyEvent(float(times[k]), EVENT_COLLISION, self.pair_names[pair],
                                               float(dist[k, pair]), float(self.contact_m[pair])))
        self._unsafe = unsafe[-1].copy()
        self._touching = touching[-1].copy()
        self._any_unsafe = bool(self._unsafe.any())
        self._add_minima(times, dist)

    def _add_minima(self, times: Array, dist: Array) -> None:
        """The per-pair minima and the sample count of a series of finite samples (K,), (K, P)."""
        first_min = np.argmin(dist, axis=0)
        smallest = dist[first_min, np.arange(dist.shape[1])]
        closer = smallest < self.min_distance_m
        if closer.any():
            self.min_distance_m[closer] = smallest[closer]
            self.min_distance_t_s[closer] = times[first_min[closer]]
        self.samples += len(times)
        self.last_t_s = float(times[-1])

    # ------------------------------------------------------------------ results
    @property
    def n_pairs(self) -> int:
        """Number of pairs."""
        return len(self.pair_names)

    @property
    def unsafe_now(self) -> NDArray[np.bool_]:
        """Which pairs are below their required distance at the last sample, shape (P,)."""
        return self._unsafe.copy()

    @property
    def margin_per_pair_m(self) -> Array:
        """Smallest ``distance - required`` of each pair over the samples so far, m, shape (P,) (inf if unseen)."""
        return self.min_distance_m - self.required_m

    @property
    def min_margin_m(self) -> float:
        """Smallest ``distance - required`` over time and pairs, m; ``inf`` without pairs or samples."""
        return float(np.min(self.margin_per_pair_m, initial=math.inf))

    def pair_summary(self) -> dict[str, dict[str, Any]]:
        """Per-pair results, JSON-ready (non-finite numbers become ``None``).

        Returns
        -------
        dict
            ``{pair name: {kind, required_m, contact_m, min_distance_m, min_margin_m, t_min_s, violations,
            collisions, unsafe_s}}``.
        """
        return {
            name: {
                "kind": self.kinds[k],
                "required_m": _finite_or_none(self.required_m[k]),
                "contact_m": _finite_or_none(self.contact_m[k]),
                "min_distance_m": _finite_or_none(self.min_distance_m[k]),
                "min_margin_m": _finite_or_none(self.min_distance_m[k] - self.required_m[k]),
                "t_min_s": _finite_or_none(self.min_distance_t_s[k]),
                "violations": int(self._violations_per_pair[k]),
                "collisions": int(self._collisions_per_pair[k]),
                "unsafe_s": float(self._unsafe_time_s[k]),
            }
            for k, name in enumerate(self.pair_names)
        }


class GoalMonitor:
    """When each vehicle reached its goal: within the tolerance of its final goal after its reference ended.

    Parameters
    ----------
    goals_m : array_like, shape (n, 3)
        Final goal of each vehicle's reference (ENU, m).
    reference_end_s : array_like, shape (n,)
        Time each reference ends (its last leg arrives), s.
    tolerance_m : float
        Distance to the goal that counts as there, m.
    names : sequence of str, optional
        Vehicle names, for reports.

    Notes
    -----
    :attr:`first_reach_s` is the first sample time at or after the reference's end at which the vehicle was within
    the tolerance. A vehicle counts as having reached its goal only if it is still within the tolerance at the last
    sample (:attr:`at_goal`); :attr:`time_to_goal_s` is ``None`` for the others.
    """

    def __init__(self, goals_m: ArrayLike, reference_end_s: ArrayLike, tolerance_m: float,
                 names: Sequence[str] | None = None) -> None:
        self.goals_m = np.array(goals_m, dtype=float).reshape(-1, 3)
        n = self.goals_m.shape[0]
        self.reference_end_s = np.array(reference_end_s, dtype=float).reshape(-1)
        if self.reference_end_s.shape != (n,):
            raise ValueError(f"reference_end_s must have shape ({n},), got {self.reference_end_s.shape}")
        self.tolerance_m = float(tolerance_m)
        if not self.tolerance_m > 0.0:
            raise ValueError(f"tolerance_m must be > 0, got {tolerance_m!r}")
        self.names: tuple[str, ...] = tuple(names) if names is not None else tuple(str(i) for i in range(n))
        self.first_reach_s = np.full(n, math.nan)
        self.at_goal = np.zeros(n, dtype=bool)
        self.distance_m = np.full(n, math.inf)

    def update(self, t_s: float, positions_m: ArrayLike) -> None:
        """Add one sample of every vehicle's position.

        Parameters
        ----------
        t_s : float
            Sample time, s.
        positions_m : array_like, shape (n, 3)
            Positions (ENU, m).
        """
        pos = np.asarray(positions_m, dtype=float).reshape(self.goals_m.shape)
        self.distance_m = np.linalg.norm(pos - self.goals_m, axis=1)
        self.at_goal = (float(t_s) >= self.reference_end_s) & (self.distance_m <= self.tolerance_m)
        new = self.at_goal & np.isnan(self.first_reach_s)
        self.first_reach_s[new] = float(t_s)

    @property
    def all_at_goal(self) -> bool:
        """Whether every vehicle is at its goal (references ended) at the last sample."""
        return bool(np.all(self.at_goal))

    @property
    def goals_reached(self) -> int:
        """Number of vehicles at their goal at the last sample."""
        return int(np.count_nonzero(self.at_goal))

    @property
    def time_to_goal_s(self) -> list[float | None]:
        """Per vehicle: first time it reached its goal (s, mission time), ``None`` if not at its goal now."""
        return [float(t) if ok else None for t, ok in zip(self.first_reach_s, self.at_goal, strict=True)]


def _finite_or_none(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None
