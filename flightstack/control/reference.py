"""Minimum-jerk reference trajectory, start to goal and optionally back and forth (paper, section V).

Each leg is the straight minimum-jerk line ``p(t) = p_a + s(tau) (p_b - p_a)``, ``tau = (t - t_k) / T``, with
``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5``: zero velocity and acceleration at both ends. For a leg of length ``D`` its
peak speed is ``15/8 D / T`` (at ``tau = 1/2``) and its peak acceleration ``10/sqrt(3) D / T^2`` (at
``tau = (3 -+ sqrt(3)) / 6``), so the shortest duration that respects both limits is

    T = max(15/8 D / v_peak, sqrt(10/sqrt(3) D / a_max)).

Timeline: hold ``start`` until ``start_time_s``; leg ``k`` (0-based) runs from ``start_time_s + k (T + hover_s)``
for ``T`` seconds, start -> goal for even ``k`` and goal -> start for odd ``k``; between legs the reference hovers
``hover_s`` at the end point of the leg just flown; after the last leg it holds the final point forever.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["MinimumJerkReference"]

_PEAK_SPEED_FACTOR = 15.0 / 8.0  # max_tau s'(tau)
_PEAK_ACCEL_FACTOR = 10.0 / math.sqrt(3.0)  # max_tau |s''(tau)|


def _point(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be 3 finite coordinates (ENU, m), got {value!r}")
    arr.setflags(write=False)
    return arr


def _minimum_jerk(tau: Any) -> tuple[Any, Any, Any]:
    """The minimum-jerk profile ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` and its first two derivatives in ``tau``
    (floats or arrays alike)."""
    tau2 = tau * tau
    return (tau2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau)),
            30.0 * tau2 * (1.0 + tau * (-2.0 + tau)),  # 30 tau^2 (1 - tau)^2
            60.0 * tau * (1.0 + tau * (-3.0 + 2.0 * tau)))  # 60 tau (1 - tau)(1 - 2 tau)


class MinimumJerkReference:
    """Minimum-jerk reference between two points, flown ``legs`` times back and forth.

    Parameters
    ----------
    start_m : array_like, shape (3,)
        Start position, ENU, m.
    goal_m : array_like, shape (3,)
        Goal position, ENU, m.
    peak_speed_m_s : float
        Speed limit of the reference, m/s, > 0; reached exactly at mid-leg when it is the binding limit.
    a_max_m_s2 : float
        Acceleration limit of the reference, m/s^2, > 0; reached exactly when it is the binding limit.
    legs : int, default 1
        Number of legs, >= 1: 1 is start -> goal, 2 is start -> goal -> start, and so on.
    hover_s : float, default 0.0
        Hover time at the end of each leg but the last, s, >= 0.
    start_time_s : float, default 0.0
        Time the first leg starts, s; before it the reference holds ``start_m``.

    Attributes
    ----------
    start_m, goal_m : ndarray, shape (3,)
        The two end points, ENU, m (read-only).
    legs : int
        Number of legs.
    hover_s : float
        Hover time between legs, s.
    start_time_s : float
        Start of the first leg, s.
    leg_duration_s : float
        Duration ``T`` of the motion of one leg, s (0 for coincident start and goal).
    end_time_s : float
        Time the last leg ends, s.
    """

    def __init__(
        self,
        start_m: ArrayLike,
        goal_m: ArrayLike,
        *,
        peak_speed_m_s: float,
        a_max_m_s2: float,
        legs: int = 1,
        hover_s: float = 0.0,
        start_time_s: float = 0.0,
    ) -> None:
        self.start_m = _point("start_m", start_m)
        self.goal_m = _point("goal_m", goal_m)
        peak_speed_m_s = float(peak_speed_m_s)
        a_max_m_s2 = float(a_max_m_s2)
        if not (math.isfinite(peak_speed_m_s) and peak_speed_m_s > 0.0):
            raise ValueError(f"peak_speed_m_s must be finite and > 0, got {peak_speed_m_s!r}")
        if not (math.isfinite(a_max_m_s2) and a_max_m_s2 > 0.0):
            raise ValueError(f"a_max_m_s2 must be finite and > 0, got {a_max_m_s2!r}")
        if isinstance(legs, bool) or int(legs) != legs or legs < 1:
            raise ValueError(f"legs must be an integer >= 1, got {legs!r}")
        hover_s = float(hover_s)
        if not (math.isfinite(hover_s) and hover_s >= 0.0):
            raise ValueError(f"hover_s must be finite and >= 0, got {hover_s!r}")
        start_time_s = float(start_time_s)
        if not math.isfinite(start_time_s):
            raise ValueError(f"start_time_s must be finite, got {start_time_s!r}")

        self.peak_speed_m_s = peak_speed_m_s
        self.a_max_m_s2 = a_max_m_s2
        self.legs = int(legs)
        self.hover_s = hover_s
        self.start_time_s = start_time_s

        delta = self.goal_m - self.start_m
        length = float(np.linalg.norm(delta))
        if length > 0.0:
            self.leg_duration_s = max(
                _PEAK_SPEED_FACTOR * length / peak_speed_m_s, math.sqrt(_PEAK_ACCEL_FACTOR * length / a_max_m_s2)
            )
        else:
            self.leg_duration_s = 0.0
        self._period_s = self.leg_duration_s + hover_s
        self.end_time_s = start_time_s + self.legs * self.leg_duration_s + (self.legs - 1) * hover_s

        # Row 0: even legs (start -> goal), row 1: odd legs (goal -> start).
        self._base_m = np.stack([self.start_m, self.goal_m])
        self._delta_m = np.stack([delta, -delta])
        inv_t = 1.0 / self.leg_duration_s if self.leg_duration_s > 0.0 else 0.0
        self._inv_t = inv_t
        self._inv_t2 = inv_t * inv_t

    @property
    def final_goal_m(self) -> NDArray[np.float64]:
        """Point held after the last leg: ``goal_m`` for an odd number of legs, ``start_m`` for an even one.

        Returns
        -------
        ndarray, shape (3,)
            ENU position, m (a copy).
        """
        return (self.goal_m if self.legs % 2 == 1 else self.start_m).copy()

    def _leg_and_local(self, rel: NDArray[np.float64]) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """Leg index and time since that leg's start, for times relative to ``start_time_s`` (clamped at 0)."""
        rel = np.maximum(rel, 0.0)
        if self._period_s > 0.0:
            k = np.minimum(np.floor(rel / self._period_s), self.legs - 1).astype(np.intp)
        else:
            k = np.full(rel.shape, self.legs - 1, dtype=np.intp)
        return k, rel - k * self._period_s

    def sample(self, times_s: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Reference position, velocity and acceleration at the given times (vectorized).

        Parameters
        ----------
        times_s : float or array_like, shape (K,)
            Sample times, s, in any order.

        Returns
        -------
        pos_enu_m : ndarray, shape (K, 3)
            Position, ENU, m.
        vel_enu_m_s : ndarray, shape (K, 3)
            Velocity, ENU, m/s.
        acc_enu_m_s2 : ndarray, shape (K, 3)
            Acceleration, ENU, m/s^2.
            A scalar time gives arrays of shape (1, 3).

        Raises
        ------
        ValueError
            If ``times_s`` has more than one dimension or a non-finite entry.
        """
        if isinstance(times_s, (float, int)):
            return self._sample_one(float(times_s))
        t = np.asarray(times_s, dtype=float)
        if t.ndim > 1:
            raise ValueError(f"times_s must be a scalar or 1-D, got shape {t.shape}")
        t = t.reshape(-1)
        if not np.isfinite(t).all():
            raise ValueError("times_s must be finite")
        k, local = self._leg_and_local(t - self.start_time_s)
        if self.leg_duration_s > 0.0:
            tau = np.clip(local * self._inv_t, 0.0, 1.0)
        else:
            tau = np.ones_like(local)
        s, ds, dds = _minimum_jerk(tau)
        parity = k & 1
        base = self._base_m[parity]
        delta = self._delta_m[parity]
        pos = base + s[:, None] * delta
        vel = (ds * self._inv_t)[:, None] * delta
        acc = (dds * self._inv_t2)[:, None] * delta
        return pos, vel, acc

    def _sample_one(self, t_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`sample` at one time, in plain floats (the loops' common case)."""
        if not math.isfinite(t_s):
            raise ValueError("times_s must be finite")
        rel = max(t_s - self.start_time_s, 0.0)
        k = min(math.floor(rel / self._period_s), self.legs - 1) if self._period_s > 0.0 else self.legs - 1
        tau = min(max((rel - k * self._period_s) * self._inv_t, 0.0), 1.0) if self.leg_duration_s > 0.0 else 1.0
        s, ds, dds = _minimum_jerk(tau)
        base, delta = self._base_m[k & 1], self._delta_m[k & 1]
        return ((base + s * delta)[None, :], (ds * self._inv_t * delta)[None, :],
                (dds * self._inv_t2 * delta)[None, :])

    def leg_at(self, t_s: float) -> int:
        """Index of the current leg.

        Parameters
        ----------
        t_s : float
            Time, s.

        Returns
        -------
        int
            -1 before ``start_time_s``; ``k`` (0-based) while leg ``k`` moves and during the hover that follows it;
            ``legs - 1`` from ``end_time_s`` on.
        """
        t_s = float(t_s)
        if t_s < self.start_time_s:
            return -1
        if t_s >= self.end_time_s:
            return self.legs - 1
        k, _ = self._leg_and_local(np.array([t_s - self.start_time_s]))
        return int(k[0])

    def leg_windows_s(self) -> list[tuple[float, float]]:
        """Start and end time of each leg's motion (hovers excluded), e.g. to shade plots.

        Returns
        -------
        list of tuple of float
            ``legs`` pairs ``(t_start_s, t_end_s)``, s.
        """
        return [
            (self.start_time_s + k * self._period_s, self.start_time_s + k * self._period_s + self.leg_duration_s)
            for k in range(self.legs)
        ]
