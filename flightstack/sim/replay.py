"""``flightstack replay RUN_FOLDER``: an animation of a run from its logs (GIF, or MP4 with ffmpeg).

Reads a ``flightstack sim`` run folder (``summary.json``, ``ground_truth.csv``, ``distances.csv``,
``vehicle_<id>.csv``) or a ``flightstack fly`` run folder (``summary.json``, ``emulator/ground_truth.csv``,
``emulator/distances.csv``, ``emulator/summary.json``, ``vehicle<id>/vehicle_<id>.csv``) with :func:`load_run`, and
draws each frame with :func:`write_replay`: a top view (x-y) and a side view (x-z) with every vehicle as a disc of
its radius, its detection ranges as circles around it (``R_d``, to other quadrotors, dashed; ``R_do``, to
obstacles, dotted, when there are obstacles), its trail and its current reference (``x``), the obstacles as grey
discs, a clock, and every pair closer than its required distance (``d_s + r_i + r_j``) drawn in
red at those times (the line between them and both outlines).

Sizes and ranges come from the mission when it is known (``mission`` argument, or a ``mission_file`` recorded in
the summary); otherwise they are inferred from the summary: radii from the pairs' contact distances
(``r_i + r_j``, solved in least squares, which splits a single pair's distance evenly), required distances from the
pairs' ``required_m``, detection ranges from ``controller``, the view from the trajectories.

Frames are taken every ``speed / fps`` seconds of run time (10 frames per run second by default).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack.config import MissionConfig, load_mission, vehicle_name
from flightstack.errors import FlightstackError
from flightstack.sim.world import PairSet

__all__ = ["ReplayError", "RunData", "load_run", "write_replay"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Colour of a pair closer than its required distance (nothing else is drawn in pure red).
VIOLATION_COLOUR = "#ff0000"
_VEHICLE_COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:cyan", "tab:olive", "tab:brown",
                    "tab:pink", "tab:gray", "navy", "teal", "goldenrod")
_DEFAULT_RADIUS_M = 0.2
_PAIR = re.compile(r"^(v\d+)-(.+)$")


class ReplayError(FlightstackError):
    """The run folder cannot be read, or the animation cannot be written."""


@dataclass(frozen=True)
class RunData:
    """Everything an animation needs, from one run folder.

    Attributes
    ----------
    kind : str
        ``"sim"`` or ``"fly"``.
    mission : str
        Mission name.
    t_s : ndarray, shape (T,)
        Ground-truth times, s (world time).
    vehicle_names : tuple of str
        ``"v<id>"``, in mission order.
    vehicle_pos_m : ndarray, shape (T, V, 3)
        Vehicle positions, ENU.
    vehicle_radius_m : ndarray, shape (V,)
    obstacle_names : tuple of str
    obstacle_pos_m : ndarray, shape (T, O, 3)
    obstacle_radius_m : ndarray, shape (O,)
    detection_range_quad_m, detection_range_obstacle_m : float
        ``inf`` when unlimited or unknown.
    pair_names : tuple of str
    pair_first, pair_second : tuple of int
        Entity indices of each pair: vehicles ``0..V-1``, then obstacles ``V..V+O-1``.
    pair_required_m : ndarray, shape (P,)
        Required centre distances (``nan`` when unknown).
    distance_t_s : ndarray, shape (D,)
    distances_m : ndarray, shape (D, P)
    reference_t_s : list of ndarray
        Per vehicle, times of its logged reference (world time; empty when not logged).
    reference_pos_m : list of ndarray
        Per vehicle, shape (R, 3).
    view_min_m, view_max_m : ndarray, shape (3,)
        The box to show (the arena, or the trajectories' extent).
    """

    kind: str
    mission: str
    t_s: Array
    vehicle_names: tuple[str, ...]
    vehicle_pos_m: Array
    vehicle_radius_m: Array
    obstacle_names: tuple[str, ...]
    obstacle_pos_m: Array
    obstacle_radius_m: Array
    detection_range_quad_m: float
    detection_range_obstacle_m: float
    pair_names: tuple[str, ...]
    pair_first: tuple[int, ...]
    pair_second: tuple[int, ...]
    pair_required_m: Array
    distance_t_s: Array
    distances_m: Array
    reference_t_s: list[Array]
    reference_pos_m: list[Array]
    view_min_m: Array
    view_max_m: Array


# --------------------------------------------------------------------------------------------------------------------
# Reading


def _read_table(path: Path) -> tuple[list[str], list[list[str]]]:
    try:
        with path.open(newline="") as stream:
            rows = list(csv.reader(stream))
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not rows:
        raise ReplayError(f"{path} is empty")
    return rows[0], rows[1:]


def _numbers(rows: list[list[str]], columns: list[int]) -> Array:
    out = np.full((len(rows), len(columns)), np.nan)
    for i, row in enumerate(rows):
        for j, c in enumerate(columns):
            text = row[c] if c < len(row) else ""
            if text:
                try:
                    out[i, j] = float(text)
                except ValueError:
                    pass
    return out


def _json(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        with path.open() as stream:
            data = json.load(stream)
    except (OSError, ValueError) as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from None
    return data if isinstance(data, dict) else {}


def _finite_or_inf(value: Any) -> float:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else math.inf


def _infer_radii(entities: list[str], pairs: dict[str, Any]) -> Array:
    """Radii whose sums best match the pairs' contact distances (least squares, minimum norm)."""
    index = {name: k for k, name in enumerate(entities)}
    rows, rhs = [], []
    for name, info in pairs.items():
        match = _PAIR.match(name)
        contact = info.get("contact_m") if isinstance(info, dict) else None
        if match is None or not isinstance(contact, (int, float)) or match[1] not in index or match[2] not in index:
            continue
        row = np.zeros(len(entities))
        row[index[match[1]]] += 1.0
        row[index[match[2]]] += 1.0
        rows.append(row)
        rhs.append(float(contact))
    radii = np.full(len(entities), _DEFAULT_RADIUS_M)
    if rows:
        a = np.array(rows)
        solution = np.linalg.lstsq(a, np.array(rhs), rcond=None)[0]
        covered = np.any(a != 0.0, axis=0)
        radii[covered] = np.clip(solution[covered], 0.01, None)
    return radii


def _references(run_dir: Path, kind: str, ids: list[int], epoch_s: float | None) -> tuple[list[Array], list[Array]]:
    times: list[Array] = []
    positions: list[Array] = []
    for vid in ids:
        path = run_dir / (f"vehicle{vid}" if kind == "fly" else "") / f"vehicle_{vid}.csv"
        t, p = np.zeros(0), np.zeros((0, 3))
        if path.exists():
            header, rows = _read_table(path)
            cols = [f"ref_pos_{a}_m" for a in "xyz"]
            time_col = "unix_s" if kind == "fly" else "t_s"
            if all(c in header for c in cols) and time_col in header and (kind == "sim" or epoch_s is not None):
                data = _numbers(rows, [header.index(time_col)] + [header.index(c) for c in cols])
                keep = np.all(np.isfinite(data), axis=1)
                t = data[keep, 0] - (epoch_s if kind == "fly" and epoch_s is not None else 0.0)
                p = data[keep, 1:4]
        times.append(t)
        positions.append(p)
    return times, positions


def load_run(run_dir: str | os.PathLike[str], mission: MissionConfig | None = None) -> RunData:
    """Read a ``sim`` or ``fly`` run folder.

    Parameters
    ----------
    run_dir : str or Path
    mission : MissionConfig, optional
        The run's mission (radii, obstacles, detection ranges, arena); default the summary's ``mission_file`` if
        it names one, else inferred from the summary.

    Returns
    -------
    RunData

    Raises
    ------
    ReplayError
        If the folder has no ground truth or its files cannot be read.
    """
    run_dir = Path(run_dir)
    kind = "fly" if (run_dir / "emulator" / "ground_truth.csv").exists() else "sim"
    data_dir = run_dir / "emulator" if kind == "fly" else run_dir
    truth_path = data_dir / "ground_truth.csv"
    if not truth_path.exists():
        raise ReplayError(f"{run_dir} is not a run folder: no ground_truth.csv (nor emulator/ground_truth.csv)")
    summary = _json(run_dir / "summary.json")
    if mission is None and isinstance(summary.get("mission_file"), str) and Path(summary["mission_file"]).exists():
        mission = load_mission(summary["mission_file"])
    header, rows = _read_table(truth_path)
    entities = [c.removesuffix("_pos_x_m") for c in header if c.endswith("_pos_x_m")]
    if mission is not None:
        ids = [e.id for e in mission.vehicles]
    elif isinstance(summary.get("vehicle_ids"), list):
        ids = [int(i) for i in summary["vehicle_ids"]]
    else:
        ids = sorted(int(name[1:]) for name in entities if re.fullmatch(r"v\d+", name))
    names = [vehicle_name(i) for i in ids]
    missing = [n for n in names if n not in entities]
    if missing:
        raise ReplayError(f"{truth_path} has no positions of {', '.join(missing)}")
    obstacles = [o.name for o in mission.obstacles] if mission is not None else \
        [n for n in entities if n not in names]
    t = _numbers(rows, [header.index("t_s")])[:, 0]

    def positions(of: list[str]) -> Array:
        cols = [header.index(f"{n}_pos_{a}_m") for n in of for a in "xyz"]
        return _numbers(rows, cols).reshape(len(rows), len(of), 3)

    vehicle_pos, obstacle_pos = positions(names), positions(obstacles)
    pairs_info = summary.get("pairs") if isinstance(summary.get("pairs"), dict) else {}
    if mission is not None:
        pairs = PairSet.for_mission(mission)
        vehicle_radius = np.array([e.vehicle.radius_m for e in mission.vehicles])
        obstacle_radius = np.array([o.radius_m for o in mission.obstacles])
        ctrl = mission.controller
        ranges = (ctrl.detection_range_quad_m, ctrl.detection_range_obstacle_m)
        pair_names, required = list(pairs.names), np.asarray(pairs.required_m, dtype=float)
        view_min, view_max = np.array(mission.arena.min_m), np.array(mission.arena.max_m)
        mission_name = mission.name
    else:
        radii = _infer_radii(names + obstacles, pairs_info)
        vehicle_radius, obstacle_radius = radii[:len(names)], radii[len(names):]
        ctrl_info = summary.get("controller") if isinstance(summary.get("controller"), dict) else {}
        ranges = (_finite_or_inf(ctrl_info.get("detection_range_quad_m")),
                  _finite_or_inf(ctrl_info.get("detection_range_obstacle_m")))
        pair_names = list(pairs_info)
        required = np.array([float(pairs_info[p].get("required_m") or math.nan) for p in pair_names])
        everything = np.concatenate([vehicle_pos.reshape(-1, 3), obstacle_pos.reshape(-1, 3)])
        everything = everything[np.all(np.isfinite(everything), axis=1)]
        if everything.size == 0:
            raise ReplayError(f"{truth_path} holds no finite positions")
        view_min, view_max = everything.min(axis=0) - 1.0, everything.max(axis=0) + 1.0
        view_min[2] = min(view_min[2], 0.0)
        mission_name = str(summary.get("mission", run_dir.name))
    index = {n: k for k, n in enumerate(names + obstacles)}
    dist_header, dist_rows = _read_table(data_dir / "distances.csv") if (data_dir / "distances.csv").exists() \
        else (["t_s"], [])
    matches = [_PAIR.match(p) for p in pair_names]
    keep = [k for k, (p, m) in enumerate(zip(pair_names, matches, strict=True))
            if m is not None and m[1] in index and m[2] in index and f"{p}_m" in dist_header]
    pair_names = [pair_names[k] for k in keep]
    ends = [(index[m[1]], index[m[2]]) for m in (matches[k] for k in keep) if m is not None]
    required = required[keep] if len(required) else np.zeros(0)
    dist = _numbers(dist_rows, [dist_header.index("t_s")] + [dist_header.index(f"{p}_m") for p in pair_names])
    epoch_us = _json(data_dir / "summary.json").get("mocap_epoch_us") if kind == "fly" else None
    ref_t, ref_p = _references(run_dir, kind, ids, float(epoch_us) * 1e-6 if epoch_us else None)
    return RunData(
        kind=kind, mission=mission_name, t_s=t, vehicle_names=tuple(names), vehicle_pos_m=vehicle_pos,
        vehicle_radius_m=np.asarray(vehicle_radius, dtype=float), obstacle_names=tuple(obstacles),
        obstacle_pos_m=obstacle_pos, obstacle_radius_m=np.asarray(obstacle_radius, dtype=float),
        detection_range_quad_m=float(ranges[0]), detection_range_obstacle_m=float(ranges[1]),
        pair_names=tuple(pair_names), pair_first=tuple(a for a, _ in ends), pair_second=tuple(b for _, b in ends),
        pair_required_m=np.asarray(required, dtype=float),
        distance_t_s=dist[:, 0], distances_m=dist[:, 1:], reference_t_s=ref_t, reference_pos_m=ref_p,
        view_min_m=np.asarray(view_min, dtype=float), view_max_m=np.asarray(view_max, dtype=float))


# --------------------------------------------------------------------------------------------------------------------
# Drawing


def _at(times: Array, t: float) -> int:
    """Index of the last sample at or before ``t`` (0 before the first)."""
    return max(0, int(np.searchsorted(times, t, side="right")) - 1)


class _Scene:
    """The artists of both views, moved to each frame's time by :meth:`show`."""

    def __init__(self, run: RunData, width_in: float, height_in: float) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        self.run = run
        fig = Figure(figsize=(width_in, height_in), layout="constrained")
        FigureCanvasAgg(fig)
        self.fig = fig
        self.views = ((0, 1), (0, 2))
        top, side = fig.subplots(1, 2, width_ratios=[1.0, 1.0])
        self.axes = (top, side)
        lo, hi = run.view_min_m, run.view_max_m
        for ax, (a, b), title in zip(self.axes, self.views, ("top view", "side view"), strict=True):
            ax.set_xlim(lo[a], hi[a])
            ax.set_ylim(lo[b], hi[b])
            ax.set_aspect("equal", adjustable="box")
            ax.set_xlabel(f"{'xyz'[a]} (m)")
            ax.set_ylabel(f"{'xyz'[b]} (m)")
            ax.set_title(title, fontsize=9)
            ax.grid(True, alpha=0.3)
        fig.suptitle(f"{run.mission} ({run.kind})", fontsize=10)
        self.clock = top.text(0.02, 0.97, "", transform=top.transAxes, va="top", fontsize=9, family="monospace")
        self.alarm = side.text(0.02, 0.97, "", transform=side.transAxes, va="top", fontsize=9,
                               color=VIOLATION_COLOUR)
        self.discs: list[list[Any]] = []
        self.ranges: list[list[Any]] = []
        self.trails: list[list[Any]] = []
        self.refs: list[list[Any]] = []
        self.obstacles: list[list[Any]] = []
        self.links: list[list[Any]] = []
        for k, name in enumerate(run.vehicle_names):
            colour = _VEHICLE_COLOURS[k % len(_VEHICLE_COLOURS)]
            r = float(run.vehicle_radius_m[k])
            discs, ranges, trails, refs = [], [], [], []
            for view, ax in enumerate(self.axes):
                disc = Circle((0.0, 0.0), r, facecolor=colour, edgecolor=colour, alpha=0.8, lw=1.5, zorder=4,
                              label=name if view == 0 else None)
                ax.add_patch(disc)
                discs.append(disc)
                rings = []
                for range_m, style, wanted in ((run.detection_range_quad_m, "--", True),
                                               (run.detection_range_obstacle_m, ":", bool(run.obstacle_names))):
                    if wanted and math.isfinite(range_m):
                        ring = Circle((0.0, 0.0), range_m, fill=False, edgecolor=colour, ls=style, lw=0.8,
                                      alpha=0.5, zorder=2)
                        ax.add_patch(ring)
                        rings.append(ring)
                ranges.append(rings)
                trails.append(ax.plot([], [], color=colour, lw=1.0, alpha=0.6, zorder=3)[0])
                refs.append(ax.plot([], [], "x", color=colour, ms=6, zorder=5)[0])
            self.discs.append(discs)
            self.ranges.append(ranges)
            self.trails.append(trails)
            self.refs.append(refs)
        for k in range(len(run.obstacle_names)):
            pair = []
            for ax in self.axes:
                disc = Circle((0.0, 0.0), float(run.obstacle_radius_m[k]), facecolor="0.55", edgecolor="0.3", lw=1.0,
                              zorder=3)
                ax.add_patch(disc)
                pair.append(disc)
            self.obstacles.append(pair)
        for _ in run.pair_names:
            self.links.append([ax.plot([], [], color=VIOLATION_COLOUR, lw=2.5, zorder=6, visible=False)[0]
                               for ax in self.axes])
        if run.vehicle_names:
            top.legend(loc="lower right", fontsize=7)

    def _entity(self, index: int, k: int) -> Array:
        run = self.run
        nv = len(run.vehicle_names)
        return run.vehicle_pos_m[k, index] if index < nv else run.obstacle_pos_m[k, index - nv]

    def show(self, t: float) -> None:
        run = self.run
        k = _at(run.t_s, t)
        violating: set[int] = set()
        names = []
        if len(run.pair_names) and len(run.distance_t_s):
            d = run.distances_m[_at(run.distance_t_s, t)]
            close = np.flatnonzero(np.isfinite(d) & np.isfinite(run.pair_required_m) & (d < run.pair_required_m))
            for p, links in enumerate(self.links):
                on = p in close
                if on:
                    first, second = run.pair_first[p], run.pair_second[p]
                    violating.update((first, second))
                    names.append(run.pair_names[p])
                    a, b = self._entity(first, k), self._entity(second, k)
                for (u, w), line in zip(self.views, links, strict=True):
                    line.set_visible(on)
                    if on:
                        line.set_data([a[u], b[u]], [a[w], b[w]])
        for v in range(len(run.vehicle_names)):
            pos = run.vehicle_pos_m[k, v]
            trail = run.vehicle_pos_m[: k + 1, v]
            ref = None
            if len(run.reference_t_s[v]) and run.reference_t_s[v][0] <= t:
                ref = run.reference_pos_m[v][_at(run.reference_t_s[v], t)]
            colour = VIOLATION_COLOUR if v in violating else self.discs[v][0].get_facecolor()
            for view, (u, w) in enumerate(self.views):
                self.discs[v][view].set_center((pos[u], pos[w]))
                self.discs[v][view].set_edgecolor(colour)
                self.discs[v][view].set_linewidth(3.0 if v in violating else 1.5)
                for ring in self.ranges[v][view]:
                    ring.set_center((pos[u], pos[w]))
                self.trails[v][view].set_data(trail[:, u], trail[:, w])
                self.refs[v][view].set_data([ref[u]] if ref is not None else [], [ref[w]] if ref is not None else [])
        nv = len(run.vehicle_names)
        for o in range(len(run.obstacle_names)):
            pos = run.obstacle_pos_m[k, o]
            for view, (u, w) in enumerate(self.views):
                disc = self.obstacles[o][view]
                disc.set_center((pos[u], pos[w]))
                disc.set_edgecolor(VIOLATION_COLOUR if nv + o in violating else "0.3")
        self.clock.set_text(f"t = {t:6.2f} s")
        self.alarm.set_text(("closer than required: " + ", ".join(names)) if names else "")


def write_replay(run: RunData, out: str | os.PathLike[str], *, fps: float = 10.0, speed: float = 1.0,
                 dpi: int = 80, width_in: float = 10.0, height_in: float | None = None) -> dict[str, Any]:
    """Draw the run frame by frame into a GIF (Pillow) or an MP4 (ffmpeg).

    Parameters
    ----------
    run : RunData
    out : str or Path
        ``.gif`` or ``.mp4``.
    fps : float
        Frames per second of the animation.
    speed : float
        Run seconds per animation second (frames are ``speed / fps`` run seconds apart).
    dpi, width_in, height_in
        Frame size (pixels = inches x dpi); the default height fits the views' aspect ratio.

    Returns
    -------
    dict
        ``path``, ``frames``, ``t_start_s``, ``t_end_s``, ``violation_frames`` (frames that show a pair closer than
        required).

    Raises
    ------
    ReplayError
        On an unknown file type, a missing ffmpeg for MP4, or an empty run.
    """
    from matplotlib import animation

    path = Path(out)
    suffix = path.suffix.lower()
    if not (math.isfinite(fps) and fps > 0 and math.isfinite(speed) and speed > 0):
        raise ReplayError(f"fps and speed must be > 0, got fps {fps!r}, speed {speed!r}")
    if suffix == ".gif":
        writer: Any = animation.PillowWriter(fps=fps)
    elif suffix == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise ReplayError("writing .mp4 needs ffmpeg, which is not installed: write a .gif instead "
                              f"(--out {path.with_suffix('.gif')}) or install ffmpeg")
        writer = animation.FFMpegWriter(fps=fps)
    else:
        raise ReplayError(f"unknown animation type {path.suffix!r}: use .gif or .mp4")
    finite = run.t_s[np.isfinite(run.t_s)]
    if finite.size == 0:
        raise ReplayError("the run has no ground-truth samples")
    t0, t1 = float(finite[0]), float(finite[-1])
    times = t0 + np.arange(math.floor((t1 - t0) * fps / speed + 1e-9) + 1) * speed / fps
    if height_in is None:
        extent = run.view_max_m - run.view_min_m
        height_in = float(np.clip(0.5 * width_in * max(extent[1], extent[2]) / max(extent[0], 1e-9) + 1.2, 2.5, 8.0))
    scene = _Scene(run, width_in, height_in)
    path.parent.mkdir(parents=True, exist_ok=True)
    violation_frames = 0
    scene.fig.canvas.draw()  # lay the figure out once; the frames keep that layout (no re-layout per frame)
    scene.fig.set_layout_engine("none")
    with writer.saving(scene.fig, str(path), dpi):
        for t in times:
            scene.show(float(t))
            violation_frames += int(bool(scene.alarm.get_text()))
            writer.grab_frame()
    log.info("wrote %s: %d frames of %.1f s of run time", path, len(times), t1 - t0)
    return {"path": str(path), "frames": len(times), "t_start_s": t0, "t_end_s": t1,
            "violation_frames": violation_frames}
