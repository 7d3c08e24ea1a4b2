"""Figures of a run from plain arrays: pairwise distances over time and a top view of the paths.

The functions take arrays, not simulation objects, so the batch simulation, the emulator and offline tools draw the
same figures. They draw on matplotlib's Agg canvas directly (no ``pyplot``, no global backend switch), so they work
headless and in worker processes and change nothing for callers that use ``pyplot`` themselves.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_distances", "plot_paths"]

log = logging.getLogger(__name__)

#: Pairs beyond this count are drawn without a legend entry each.
_MAX_LEGEND_ENTRIES = 12
_LEG_COLOURS = ("tab:blue", "tab:orange")


def _new_figure(width_in: float, height_in: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    log.debug("wrote %s", out)
    return out


def _shade_legs(ax: Axes, leg_windows_s: Sequence[tuple[float, float]]) -> None:
    for k, (t0, t1) in enumerate(leg_windows_s):
        ax.axvspan(t0, t1, color=_LEG_COLOURS[k % 2], alpha=0.08, lw=0, label="reference leg" if k == 0 else None)


def _distance_axis_top(dist: np.ndarray, required: np.ndarray) -> float:
    """Top of a distance axis: the largest distance, but a diverging pair (a vehicle flying off) does not squash
    the interesting part near the required distances: at most the larger of 10 m and the initial distances."""
    finite = dist[np.isfinite(dist)]
    largest = float(np.max(finite, initial=0.0))
    first = dist[0][np.isfinite(dist[0])] if len(dist) else np.zeros(0)
    cap = max(10.0, float(np.max(first, initial=0.0)), 2.0 * float(np.max(required, initial=0.0)))
    top = max(min(largest, cap), float(np.max(required, initial=0.0)))
    return 1.05 * top if top > 0 else 1.0


def plot_distances(
    path: str | os.PathLike[str],
    t_s: ArrayLike,
    distances_m: ArrayLike,
    pair_names: Sequence[str],
    pair_kinds: Sequence[str],
    required_m: ArrayLike,
    *,
    leg_windows_s: Sequence[tuple[float, float]] = (),
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Pairwise distances over time, quadrotor pairs and obstacle pairs in two panels (the paper's Fig. 4 style).

    Parameters
    ----------
    path : str or Path
        Output image (PNG by its suffix); parent folders are created.
    t_s : array_like, shape (K,)
        Sample times, s.
    distances_m : array_like, shape (K, P)
        Centre-to-centre distance of each pair, m.
    pair_names : sequence of str, length P
        Legend labels.
    pair_kinds : sequence of str, length P
        ``"quad"`` (top panel) or ``"obstacle"`` (bottom panel).
    required_m : array_like, shape (P,)
        Required distance of each pair, m; each distinct value is drawn as a dashed line in its panel.
    leg_windows_s : sequence of (float, float)
        Time windows of the reference legs, shaded (alternating colours for outbound and return legs).
    title : str, optional
        Figure title.
    dpi : int
        Resolution.

    Returns
    -------
    Path
        The written file.
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    dist = np.asarray(distances_m, dtype=float).reshape(len(t), -1)
    required = np.asarray(required_m, dtype=float).reshape(-1)
    if dist.shape[1] != len(pair_names) or len(pair_kinds) != len(pair_names) or required.shape != (dist.shape[1],):
        raise ValueError(f"inconsistent pair data: distances {dist.shape}, {len(pair_names)} names, "
                         f"{len(pair_kinds)} kinds, required {required.shape}")
    fig = _new_figure(9.0, 6.5)
    axes = fig.subplots(2, 1, sharex=True)
    panels = (("quad", "quadrotor - quadrotor"), ("obstacle", "quadrotor - obstacle"))
    for ax, (kind, label) in zip(axes, panels, strict=True):
        idx = [k for k, kk in enumerate(pair_kinds) if kk == kind]
        _shade_legs(ax, leg_windows_s)
        if not idx:
            ax.text(0.5, 0.5, f"no {label} pairs", transform=ax.transAxes, ha="center", va="center", color="0.4")
        with_labels = len(idx) <= _MAX_LEGEND_ENTRIES
        for k in idx:
            ax.plot(t, dist[:, k], lw=1.2, label=pair_names[k] if with_labels else None)
        for value in sorted({round(float(required[k]), 9) for k in idx}):
            ax.axhline(value, color="k", ls="--", lw=1.0, label=f"required {value:.2f} m")
        if idx:
            ax.set_ylim(0.0, _distance_axis_top(dist[:, idx], required[idx]))
        ax.set_ylabel(f"{label}\ndistance (m)")
        ax.grid(True, alpha=0.3)
        handles, _labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(loc="upper right", fontsize=7, ncol=2 if len(handles) > 6 else 1)
    axes[-1].set_xlabel("time (s)")
    if len(t):
        axes[-1].set_xlim(float(t[0]), float(t[-1]))
    if title:
        fig.suptitle(title)
    return _save(fig, path, dpi)


def plot_paths(
    path: str | os.PathLike[str],
    positions_m: ArrayLike,
    vehicle_names: Sequence[str],
    starts_m: ArrayLike,
    goals_m: ArrayLike,
    obstacle_positions_m: ArrayLike,
    obstacle_radii_m: ArrayLike,
    *,
    obstacle_names: Sequence[str] | None = None,
    arena_min_m: Sequence[float] | None = None,
    arena_max_m: Sequence[float] | None = None,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Top view (x-y, ENU) of the vehicles' paths, with obstacles as circles and starts and goals marked.

    Parameters
    ----------
    path : str or Path
        Output image; parent folders are created.
    positions_m : array_like, shape (K, n, 3)
        Vehicle positions over time (ENU, m).
    vehicle_names : sequence of str, length n
        Legend labels.
    starts_m, goals_m : array_like, shape (n, 3)
        Start (circle marker) and goal (star marker) of each vehicle (ENU, m).
    obstacle_positions_m : array_like, shape (K, m, 3)
        Obstacle positions over time (ENU, m); a moving obstacle's track is drawn dotted, its circle at the first
        and (fainter) the last sample.
    obstacle_radii_m : array_like, shape (m,)
        Obstacle radii, m.
    obstacle_names : sequence of str, optional
        Labels written next to the obstacles.
    arena_min_m, arena_max_m : sequence of 3 float, optional
        Arena box, drawn as a rectangle.
    title : str, optional
        Figure title.
    dpi : int
        Resolution.

    Returns
    -------
    Path
        The written file.
    """
    from matplotlib.patches import Circle, Rectangle

    pos = np.asarray(positions_m, dtype=float)
    n = len(vehicle_names)
    pos = pos.reshape(-1, n, 3)
    starts = np.asarray(starts_m, dtype=float).reshape(n, 3)
    goals = np.asarray(goals_m, dtype=float).reshape(n, 3)
    radii = np.asarray(obstacle_radii_m, dtype=float).reshape(-1)
    obs = np.asarray(obstacle_positions_m, dtype=float)
    obs = obs.reshape(-1, len(radii), 3) if len(radii) else np.zeros((0, 0, 3))
    fig = _new_figure(7.5, 7.0)
    ax = fig.add_subplot(1, 1, 1)
    if arena_min_m is not None and arena_max_m is not None:
        ax.add_patch(Rectangle((arena_min_m[0], arena_min_m[1]), arena_max_m[0] - arena_min_m[0],
                               arena_max_m[1] - arena_min_m[1], fill=False, ec="0.6", lw=1.0, ls="-"))
    for k, r in enumerate(radii):
        if obs.shape[0] == 0:
            break
        first, last = obs[0, k], obs[-1, k]
        ax.add_patch(Circle((first[0], first[1]), r, color="0.35", alpha=0.6, lw=0))
        if np.linalg.norm(last[:2] - first[:2]) > 1e-6:
            ax.plot(obs[:, k, 0], obs[:, k, 1], ls=":", color="0.35", lw=1.0)
            ax.add_patch(Circle((last[0], last[1]), r, color="0.35", alpha=0.25, lw=0))
        if obstacle_names is not None:
            ax.annotate(obstacle_names[k], (first[0], first[1]), fontsize=7, ha="center", va="center", color="w")
    colours = [f"C{i % 10}" for i in range(n)]
    for i in range(n):
        ax.plot(pos[:, i, 0], pos[:, i, 1], color=colours[i], lw=1.5, label=vehicle_names[i])
        ax.plot(starts[i, 0], starts[i, 1], "o", color=colours[i], ms=7, mfc="none", mew=1.5)
        ax.plot(goals[i, 0], goals[i, 1], "*", color=colours[i], ms=11)
    ax.plot([], [], "o", color="k", mfc="none", label="start")
    ax.plot([], [], "*", color="k", label="goal")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=7, ncol=2 if n > 6 else 1)
    if title:
        ax.set_title(title)
    return _save(fig, path, dpi)
