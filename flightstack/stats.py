"""Summary statistics of the logs' samples (solve times, loop intervals, latencies), and the CPU time a loop's
parts take."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["CpuByPart", "sample_stats"]


def sample_stats(values: ArrayLike, percentiles: Sequence[int] = (95,)) -> dict[str, float | None]:
    """Median, the given percentiles (keys ``p95``, ``p99``, ...) and maximum of the finite ``values``.

    Parameters
    ----------
    values : array_like
        Samples (solve times, loop intervals, latencies, ...); non-finite ones are left out.
    percentiles : sequence of int
        Which percentiles besides the median.

    Returns
    -------
    dict
        ``None`` for every statistic when there is no finite sample.
    """
    a = np.asarray(values, dtype=float).reshape(-1)
    a = a[np.isfinite(a)]
    keys = ["median", *(f"p{p}" for p in percentiles), "max"]
    if not a.size:
        return dict.fromkeys(keys)
    stats: dict[str, float | None] = {"median": float(np.median(a))}
    stats.update({f"p{p}": float(np.percentile(a, p)) for p in percentiles})
    stats["max"] = float(np.max(a))
    return stats


class CpuByPart:
    """The process CPU time each part of a loop takes: :meth:`start` at the top of a pass, :meth:`mark` at the end
    of each part (a part's time runs from the previous mark).

    Parameters
    ----------
    parts : sequence of str
        The parts' names, in loop order.

    Attributes
    ----------
    seconds : dict of str to float
        CPU seconds per part so far.
    """

    def __init__(self, parts: Sequence[str]) -> None:
        self.seconds: dict[str, float] = dict.fromkeys(parts, 0.0)
        self._last_s = time.process_time()

    def start(self) -> None:
        """A pass of the loop begins (what ran before it belongs to no part)."""
        self._last_s = time.process_time()

    def mark(self, part: str) -> None:
        """Part ``part`` ends now.

        Raises
        ------
        KeyError
            If ``part`` is not one of the parts.
        """
        now = time.process_time()
        self.seconds[part] += now - self._last_s
        self._last_s = now
