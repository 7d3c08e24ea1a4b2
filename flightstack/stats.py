"""Summary statistics of the logs' samples (solve times, loop intervals, latencies)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["sample_stats"]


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
