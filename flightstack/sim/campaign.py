"""Simulation campaigns: the paper's grid of random scenes (section V, Fig. 3), run in parallel, resumable, reported.

A campaign is a grid of runs: for every setup (``N`` quadrotors, ``N_o`` static obstacles), every detection setting
and every seed one random scene, simulated by :func:`flightstack.sim.run.run_simulation` or, with
``through="fly"``, flown through the full MAVLink path in lockstep (:func:`flightstack.fly.fly`). Each finished run is
appended as one JSON object per line to ``runs.jsonl`` (flushed line by line), so an interrupted campaign resumes
where it stopped (:func:`run_campaign` with ``resume=True``); the report turns ``runs.jsonl`` into
``summary.csv``, ``summary.md``, ``violations.png`` and ``report.md`` and can be rerun on its own.

The parts: the scenes (:mod:`flightstack.sim.scenes`), the grid, the runs and their rows
(:mod:`flightstack.sim.campaign_runs`), the executors (:mod:`flightstack.sim.executors`) and the report
(:mod:`flightstack.sim.campaign_report`); this module runs a campaign into its folder and measures the throughput.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import platform
import re
import time
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from flightstack.sim.campaign_report import write_report
from flightstack.sim.campaign_runs import (
    MANIFEST_FILE,
    PAPER_CONTROLLER,
    RUNS_FILE,
    STATUS_ERROR,
    STATUS_OK,
    CampaignError,
    CampaignGrid,
    build_run_mission,
    override_tag,
    read_rows,
    write_rows,
)
from flightstack.sim.executors import check_executor, execute_runs

if TYPE_CHECKING:
    pass

__all__ = [
    "benchmark_campaign",
    "default_campaign_dir",
    "format_benchmark",
    "run_campaign",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

# --------------------------------------------------------------------------------------------------------------------
# Campaign


def default_campaign_dir(grid: str, overrides: Mapping[str, Any] | None = None, *,
                         root: str | os.PathLike[str] = "runs", through: str = "sim") -> Path:
    """``runs/campaign-<grid>[-<overrides>][-fly]`` (relative to the working directory; the same folder for a
    resume).

    Parameters
    ----------
    grid : str
        Grid name.
    overrides : mapping, optional
        Controller overrides, put into the name (see :func:`override_tag`).
    root : str or Path
        Parent folder.
    through : str
        The runs' path (:data:`~flightstack.sim.campaign_runs.THROUGH`); ``fly`` adds ``-fly``.

    Returns
    -------
    Path
    """
    tag = override_tag(overrides or {})
    name = f"campaign-{grid}" + (f"-{tag}" if tag else "") + ("-fly" if through == "fly" else "")
    return Path(root) / re.sub(r"[^A-Za-z0-9._=,+-]", "_", name)


def _manifest(grid: CampaignGrid, overrides: Mapping[str, Any], through: str) -> dict[str, Any]:
    from flightstack import __version__

    return {"grid": grid.as_dict(), "overrides": dict(overrides), "through": through,
            "controller": dict(PAPER_CONTROLLER), "flightstack_version": __version__,
            "python": platform.python_version()}


def run_campaign(grid: CampaignGrid, out_dir: str | os.PathLike[str], *, workers: int = 1, executor: str = "local",
                 scheduler: str | None = None, resume: bool = False, overrides: Mapping[str, Any] | None = None,
                 keep_runs: bool = False, progress: bool = True, log_level: int = logging.ERROR,
                 through: str = "sim") -> dict[str, Any]:
    """Run (or resume) a campaign and write its report.

    Parameters
    ----------
    grid : CampaignGrid
    out_dir : str or Path
        Output folder (created): ``campaign.json`` (the grid and overrides), ``runs.jsonl``, then the report files
        of :func:`write_report`.
    workers : int
        Parallel workers, >= 1.
    executor : str
        ``local`` (worker processes) or ``dask``.
    scheduler : str, optional
        Dask scheduler address (``dask`` only); default a ``LocalCluster`` of ``workers`` processes.
    resume : bool
        Continue the campaign in ``out_dir``: runs with an ``ok`` row are skipped, error rows are retried, a
        truncated last line is dropped. Without it an ``out_dir`` that already has rows is refused.
    overrides : mapping, optional
        Controller overrides of every run, recorded in every row.
    keep_runs : bool
        Keep each run's folder (``summary.json`` and CSV files, no plots) under ``out_dir/runs/<key>``.
    progress : bool
        Show a progress bar with an ETA.
    log_level : int
        Level of the ``flightstack`` loggers in the workers.
    through : str
        ``sim`` (the in-process simulator) or ``fly`` (``flightstack fly --lockstep``: the emulator and one onboard
        process per vehicle, one flight at a time: local executor, one worker).

    Returns
    -------
    dict
        What :func:`write_report` returns, plus ``ran`` (runs executed now) and ``skipped`` (already done).

    Raises
    ------
    CampaignError
        If ``out_dir`` has rows and ``resume`` is false, or its ``campaign.json`` is for another grid, other
        overrides or the other path, on an unknown executor or path, or for parallel runs through ``fly``.
    ConfigError
        On invalid overrides.
    """
    check_executor(executor, workers, scheduler)
    if through == "fly" and (workers > 1 or executor != "local"):
        # Each flight's orchestrator takes the first free block of UDP ports when it starts; flights started side
        # by side on one machine would take the same block.
        raise CampaignError("--through fly flies one run at a time on this machine: use the local executor with "
                            f"--workers 1 (got {executor} with {workers})")
    overrides = dict(overrides or {})
    out = Path(out_dir)
    runs_path = out / RUNS_FILE
    manifest = _manifest(grid, overrides, through)
    manifest_path = out / MANIFEST_FILE
    if runs_path.exists() and runs_path.stat().st_size > 0 and not resume:
        raise CampaignError(f"{runs_path} already has runs: pass --resume to continue that campaign, or choose "
                            "another --out")
    if resume and manifest_path.exists():
        old = {"through": "sim", **json.loads(manifest_path.read_text(encoding="utf-8"))}
        for key in ("grid", "overrides", "through"):
            if old.get(key) != json.loads(json.dumps(manifest[key])):
                raise CampaignError(f"{manifest_path}: the campaign there has another {key} ({old.get(key)!r}); "
                                    "resume it with the same settings, or choose another --out")
    specs = grid.runs(overrides, through=through)
    build_run_mission(specs[0])  # invalid overrides fail here, not in every worker
    out.mkdir(parents=True, exist_ok=True)
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    previous = read_rows(runs_path, repair=True)
    kept = [row for row in previous if row.get("status") == STATUS_OK]
    if len(kept) < len(previous):  # error rows are retried: drop them so that no key appears twice
        log.info("%s: retrying %d failed run(s)", runs_path, len(previous) - len(kept))
        write_rows(runs_path, kept)
    done = {row["key"] for row in kept}
    valid = {spec.key for spec in specs}
    extra = done - valid
    if extra:
        log.warning("%s has %d row(s) outside the grid (kept, not reported): %s", runs_path, len(extra),
                    ", ".join(sorted(extra)[:5]))
    # Largest scenes first: the progress bar's ETA does not start optimistic, and no long run is left for the end.
    pending = sorted((spec for spec in specs if spec.key not in done),
                     key=lambda spec: (-spec.n_vehicles, -spec.n_obstacles))
    if keep_runs:
        pending = [dataclasses.replace(spec, run_dir=str(out / "runs" / spec.key.replace("/", "_")))
                   for spec in pending]
    log.info("campaign %s through %s: %d runs, %d done, %d to run with %d %s worker(s)", grid.name, through,
             len(specs), len(specs) - len(pending), len(pending), workers, executor)
    from tqdm.auto import tqdm

    ran = 0
    totals: Counter[str] = Counter()
    with runs_path.open("a", encoding="utf-8") as stream, \
            tqdm(total=len(pending), desc=f"campaign {grid.name}", unit="run", disable=not progress) as bar:
        for row in execute_runs(pending, workers=workers, executor=executor, scheduler=scheduler,
                                log_level=log_level):
            stream.write(json.dumps(row, allow_nan=False) + "\n")
            stream.flush()
            ran += 1
            totals["violations"] += row.get("violations") or 0
            totals["errors"] += row["status"] == STATUS_ERROR
            bar.set_postfix(violations=totals["violations"], errors=totals["errors"], refresh=False)
            bar.update(1)
            if row["status"] == STATUS_ERROR:
                log.warning("run %s failed: %s", row["key"], row["error"])
    report = write_report(out)
    report.update(ran=ran, skipped=len(specs) - len(pending))
    return report


# --------------------------------------------------------------------------------------------------------------------
# Throughput benchmark


def benchmark_campaign(*, workers: int = 2, seconds: float = 10.0, n_vehicles: int = 10, n_obstacles: int = 10,
                       scenes: int | None = None, progress: bool = False) -> dict[str, Any]:
    """Campaign throughput in simulated vehicle-seconds per wall-second, with 1 worker and with ``workers``.

    The same ``scenes`` random scenes (seeds 0, 1, ...; detection setting ``bounds``; no stop at the goal) are run
    for ``seconds`` simulated seconds each, first by one worker process, then by ``workers`` processes.

    Parameters
    ----------
    workers : int
        Workers of the parallel pass, >= 1 (1: only the serial pass).
    seconds : float
        Simulated seconds per run, > 0.
    n_vehicles, n_obstacles : int
        Scene size.
    scenes : int, optional
        Runs per pass; default ``max(2, workers)``.
    progress : bool
        Log each finished run.

    Returns
    -------
    dict
        ``n_vehicles``, ``n_obstacles``, ``seconds``, ``scenes``, ``passes`` (list of ``{workers, wall_s,
        vehicle_s, vehicle_s_per_wall_s, vehicle_s_per_wall_s_per_core, sim_s_per_wall_s_per_run, errors}``) and
        ``parallel_efficiency`` (per-core throughput of the last pass / the first).
    """
    if not (math.isfinite(seconds) and seconds > 0.0):
        raise ValueError(f"seconds must be > 0, got {seconds!r}")
    scenes = max(2, workers) if scenes is None else scenes
    grid = CampaignGrid(name="bench", vehicle_counts=(n_vehicles,), obstacle_counts=(n_obstacles,),
                        detections=("bounds",), seeds=tuple(range(scenes)), max_time_s=float(seconds),
                        stop_at_goal=False)
    specs = grid.runs()
    passes = []
    for count in dict.fromkeys((1, workers)):
        start = time.perf_counter()
        rows = []
        for row in execute_runs(specs, workers=count):
            rows.append(row)
            if progress:
                log.warning("bench: %d worker(s): %s done in %.1f s", count, row["key"], row["wall_s"] or 0.0)
        wall = time.perf_counter() - start
        ok = [r for r in rows if r["status"] == STATUS_OK]
        vehicle_s = sum(r["n_vehicles"] * r["sim_s"] for r in ok)
        passes.append({"workers": count, "wall_s": wall, "vehicle_s": vehicle_s,
                       "vehicle_s_per_wall_s": vehicle_s / wall,
                       "vehicle_s_per_wall_s_per_core": vehicle_s / wall / count,
                       "sim_s_per_wall_s_per_run": (sum(r["sim_s"] for r in ok) / sum(r["wall_s"] for r in ok)
                                                    if ok else None),
                       "errors": len(rows) - len(ok)})
    return {"n_vehicles": n_vehicles, "n_obstacles": n_obstacles, "seconds": float(seconds), "scenes": scenes,
            "cpu_count": os.cpu_count(), "passes": passes,
            "parallel_efficiency": passes[-1]["vehicle_s_per_wall_s_per_core"]
            / passes[0]["vehicle_s_per_wall_s_per_core"]}


def format_benchmark(report: Mapping[str, Any]) -> str:
    """The benchmark of :func:`benchmark_campaign` as a small table (no trailing newline)."""
    lines = [f"Campaign throughput: N = {report['n_vehicles']}, N_o = {report['n_obstacles']}, "
             f"{report['scenes']} scenes x {report['seconds']:g} s simulated (cpu count {report['cpu_count']})", "",
             f"  {'workers':>7}{'wall s':>9}{'vehicle-s':>11}{'veh-s/wall-s':>14}{'per core':>10}{'errors':>8}"]
    for p in report["passes"]:
        lines.append(f"  {p['workers']:>7}{p['wall_s']:>9.1f}{p['vehicle_s']:>11.0f}{p['vehicle_s_per_wall_s']:>14.2f}"
                     f"{p['vehicle_s_per_wall_s_per_core']:>10.2f}{p['errors']:>8}")
    lines += ["", f"  parallel efficiency (per-core throughput, last pass / 1 worker): "
                  f"{report['parallel_efficiency']:.2f}"]
    return "\n".join(lines)
