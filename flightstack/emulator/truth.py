"""The emulator's ground truth on disk: ``ground_truth.csv`` (every vehicle's rigid-body state, motor thrusts and
autopilot flags, the obstacles, the stamp clock) and ``distances.csv`` (every pair's centre distance), one row per
truth sample, written in blocks so that a killed emulator loses at most one block."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["GroundTruthLog"]

Array = NDArray[np.float64]


class GroundTruthLog:
    """The two ground-truth tables of one run, opened with their headers.

    Parameters
    ----------
    run_dir : Path
        Where ``ground_truth.csv`` and ``distances.csv`` are written.
    vehicle_names, obstacle_names, pair_names : sequence of str
        Mission order.
    rows_per_block : int
        Rows kept in memory before they are written (and the files flushed).

    Raises
    ------
    OSError
        If a file cannot be created.
    """

    def __init__(self, run_dir: Path, vehicle_names: Sequence[str], obstacle_names: Sequence[str],
                 pair_names: Sequence[str], *, rows_per_block: int) -> None:
        axes = ("x", "y", "z")
        header = ["t_s"]
        for name in vehicle_names:
            header += [f"{name}_pos_{a}_m" for a in axes] + [f"{name}_vel_{a}_m_s" for a in axes]
            header += [f"{name}_q_{c}" for c in "wxyz"] + [f"{name}_omega_{a}_rad_s" for a in axes]
            header += [f"{name}_thrust_{m}_n" for m in range(4)]
            header += [f"{name}_armed", f"{name}_main_mode", f"{name}_sub_mode", f"{name}_landed"]
        for name in obstacle_names:
            header += [f"{name}_pos_{a}_m" for a in axes]
        header.append("clock_unix_us")  # the stamp clock at that world time (what the mocap and telemetry send)
        self.rows_per_block = rows_per_block
        self._files = []
        try:
            for name in ("ground_truth.csv", "distances.csv"):
                self._files.append((Path(run_dir) / name).open("w", newline=""))
        except OSError:
            self.close()
            raise
        csv.writer(self._files[0]).writerow(header)
        csv.writer(self._files[1]).writerow(["t_s", *[f"{name}_m" for name in pair_names]])
        self._truth_rows: list[Array] = []
        self._distance_rows: list[Array] = []

    def record(self, t_s: float, bodies: Array, flags: Array, obstacles_m: Array, distances_m: Array,
               clock_unix_us: int) -> None:
        """One row of each table at world time ``t_s``.

        Parameters
        ----------
        t_s : float
            World time, s.
        bodies : ndarray, shape (n, 17)
            Rigid-body states (13) and motor thrusts (4, N) of the vehicles.
        flags : ndarray, shape (n, 4)
            Armed, main mode, sub mode, landed of each autopilot.
        obstacles_m : ndarray, shape (m, 3)
            Obstacle positions (ENU, m).
        distances_m : ndarray, shape (P,)
            Pair distances, m.
        clock_unix_us : int
            The stamp clock at ``t_s``, Unix us.
        """
        self._truth_rows.append(np.concatenate([[t_s], np.hstack([bodies, flags]).reshape(-1),
                                                obstacles_m.reshape(-1), [clock_unix_us]]))
        self._distance_rows.append(np.concatenate([[t_s], distances_m]))
        if len(self._truth_rows) >= self.rows_per_block:
            self.flush()

    def flush(self) -> None:
        """Write the rows kept so far and flush both files."""
        # One %-format per row; the last truth column is the stamp clock in whole microseconds (exact, not 9 digits).
        for stream, rows, last in zip(self._files, (self._truth_rows, self._distance_rows), ("%.0f", "%.9g"),
                                      strict=True):
            if rows:
                fmt = ",".join(["%.9g"] * (len(rows[0]) - 1) + [last]) + "\r\n"
                stream.write("".join(fmt % tuple(row) for row in rows))
            stream.flush()
        self._truth_rows.clear()
        self._distance_rows.clear()

    def close(self) -> None:
        """Close both files (what was not flushed is lost: call :meth:`flush` first)."""
        for stream in self._files:
            stream.close()
