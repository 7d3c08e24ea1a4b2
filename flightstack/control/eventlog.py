"""A log that reports each kind of event at most once per interval, with a count of the ones held back.

A controller in trouble at 100 Hz would otherwise drown the log (and its loop) in identical lines.
"""

from __future__ import annotations

import logging
import math
import time

#: Repeated events of one kind are logged at most this often (s).
LOG_INTERVAL_S = 1.0


class EventLog:
    """Rate-limited logging per event kind.

    Parameters
    ----------
    logger : logging.Logger
        Where the reports go.
    interval_s : float
        Shortest time between two reports of one kind (monotonic clock).
    """

    def __init__(self, logger: logging.Logger, interval_s: float = LOG_INTERVAL_S) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._state: dict[str, tuple[float, int]] = {}

    def __call__(self, level: int, key: str, msg: str, *args: object, exc_info: bool = False) -> None:
        """Log ``msg % args`` at ``level`` unless an event of kind ``key`` was reported within the interval; the
        next report says how many were held back meanwhile."""
        now = time.monotonic()
        last, held = self._state.get(key, (-math.inf, 0))
        if now - last < self._interval_s:
            self._state[key] = (last, held + 1)
            return
        if held:
            msg += f" ({held} more since the last report)"
        self._logger.log(level, msg, *args, exc_info=exc_info)
        self._state[key] = (now, 0)
