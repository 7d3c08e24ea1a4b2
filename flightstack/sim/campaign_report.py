"""The report of a simulation campaign: per-setup summaries, the paper's claims checked, tables and a figure.

:func:`write_report` turns a campaign folder's ``runs.jsonl`` into ``summary.csv``, ``summary.md``,
``violations.png`` and ``report.md``, and can be rerun on its own.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import statistics
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from flightstack.sim.campaign_runs import (
    DETECTION_SETTINGS,
    MANIFEST_FILE,
    RUNS_FILE,
    STATUS_OK,
    CampaignError,
    override_tag,
    read_rows,
    run_key,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = [
    "check_claims",
    "detection_order",
    "summarise",
    "write_report",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

# --------------------------------------------------------------------------------------------------------------------
# Summary and report


def _median(values: Sequence[float]) -> float | None:
    return float(statistics.median(values)) if values else None


def detection_order(detections: Iterable[str]) -> list[str]:
    """The distinct detection settings, the paper's first in its order, then any others sorted."""
    seen = list(dict.fromkeys(detections))
    known = [d for d in DETECTION_SETTINGS if d in seen]
    return known + sorted(d for d in seen if d not in known)


def summarise(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per (N, N_o, detection setting) totals of a campaign's rows.

    Parameters
    ----------
    rows : iterable of dict
        Rows of ``runs.jsonl`` (see :func:`execute_run`).

    Returns
    -------
    list of dict
        Sorted by N, N_o and detection setting (paper order). Keys: ``n_vehicles``, ``n_obstacles``,
        ``detection``, ``detection_range_quad_m``, ``detection_range_obstacle_m`` (``None``: unlimited), ``runs``
        (ok rows), ``errors``, ``violations``, ``violations_quad``, ``violations_obstacle``, ``collisions``,
        ``runs_with_violations``, ``min_margin_m`` (the smallest distance minus required distance of any pair in
        any ok run, m), ``goal_reach_pct`` (vehicles at their goal, % of all vehicles of the ok runs),
        ``median_time_to_goal_s`` (over the vehicles that reached their goal), ``infeasible_steps``,
        ``infeasible_pct`` (of all control steps), ``solve_ms_median`` and ``solve_ms_p95`` (medians over the runs
        of each run's median and 95th percentile), ``solve_ms_max``, ``sim_s`` and ``wall_s`` (sums).
    """
    groups: dict[tuple[int, int, str], list[Mapping[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["n_vehicles"], row["n_obstacles"], row["detection"])].append(row)
    order = {d: k for k, d in enumerate(detection_order(d for _, _, d in groups))}
    out = []
    for (n, n_o, detection) in sorted(groups, key=lambda g: (g[0], g[1], order[g[2]])):
        members = groups[(n, n_o, detection)]
        ok = [r for r in members if r.get("status") == STATUS_OK]
        times = [t for r in ok for t in r["time_to_goal_s"] if t is not None]
        steps = sum(r["control_steps"] for r in ok)
        infeasible = sum(r["infeasible_steps"] for r in ok)
        solve = [r["solve_ms"] for r in ok if r["solve_ms"]["median"] is not None]
        ranges = ok[0] if ok else members[0]
        out.append({
            "n_vehicles": n, "n_obstacles": n_o, "detection": detection,
            "detection_range_quad_m": ranges.get("detection_range_quad_m"),
            "detection_range_obstacle_m": ranges.get("detection_range_obstacle_m"),
            "runs": len(ok), "errors": len(members) - len(ok),
            "violations": sum(r["violations"] for r in ok),
            "violations_quad": sum(r["violations_quad"] for r in ok),
            "violations_obstacle": sum(r["violations_obstacle"] for r in ok),
            "collisions": sum(r["collisions"] for r in ok),
            "runs_with_violations": sum(r["violations"] > 0 for r in ok),
            "min_margin_m": min((r["min_margin_m"] for r in ok if r.get("min_margin_m") is not None), default=None),
            "goal_reach_pct": (100.0 * sum(r["goals_reached"] for r in ok) / (n * len(ok))) if ok else None,
            "median_time_to_goal_s": _median(times),
            "infeasible_steps": infeasible,
            "infeasible_pct": 100.0 * infeasible / steps if steps else None,
            "solve_ms_median": _median([s["median"] for s in solve]),
            "solve_ms_p95": _median([s["p95"] for s in solve]),
            "solve_ms_max": max((s["max"] for s in solve), default=None),
            "sim_s": sum(r["sim_s"] for r in ok),
            "wall_s": sum(r["wall_s"] or 0.0 for r in members),
        })
    return out


_SUMMARY_COLUMNS = ("n_vehicles", "n_obstacles", "detection", "detection_range_quad_m", "detection_range_obstacle_m",
                    "runs", "errors", "violations", "violations_quad", "violations_obstacle", "collisions",
                    "runs_with_violations", "min_margin_m", "goal_reach_pct", "median_time_to_goal_s",
                    "infeasible_steps", "infeasible_pct", "solve_ms_median", "solve_ms_p95", "solve_ms_max", "sim_s",
                    "wall_s")


def _cell(value: Any, digits: int = 3) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def _range_cell(value: float | None) -> str:
    return "inf" if value is None else f"{value:.2f}"


def _write_summary_csv(path: Path, groups: Sequence[Mapping[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream)
        writer.writerow(_SUMMARY_COLUMNS)
        for g in groups:
            writer.writerow(["" if g[c] is None else (f"{g[c]:.6g}" if isinstance(g[c], float) else g[c])
                             for c in _SUMMARY_COLUMNS])


def _setup_tables(groups: Sequence[Mapping[str, Any]]) -> list[str]:
    """Markdown: one table per setup (N, N_o), one row per detection setting."""
    lines: list[str] = []
    by_setup: dict[tuple[int, int], list[Mapping[str, Any]]] = defaultdict(list)
    for g in groups:
        by_setup[(g["n_vehicles"], g["n_obstacles"])].append(g)
    header = ("| detection | R_dd / R_ddo (m) | runs | violations (quad/obst) | collisions | goal reach | "
              "median time to goal (s) | infeasible steps | solve ms median / p95 |")
    for (n, n_o), members in by_setup.items():
        lines += [f"### N = {n}, N_o = {n_o}", "", header, "|" + "---|" * 9]
        for g in members:
            errors = f" (+{g['errors']} errors)" if g["errors"] else ""
            reach = "" if g["goal_reach_pct"] is None else f"{g['goal_reach_pct']:.0f} %"
            lines.append(
                f"| {g['detection']} | {_range_cell(g['detection_range_quad_m'])} / "
                f"{_range_cell(g['detection_range_obstacle_m'])} | {g['runs']}{errors} | {g['violations']} "
                f"({g['violations_quad']}/{g['violations_obstacle']}) | {g['collisions']} | {reach} | "
                f"{_cell(g['median_time_to_goal_s'])} | {g['infeasible_steps']} ({_cell(g['infeasible_pct'], 2)} %) | "
                f"{_cell(g['solve_ms_median'])} / {_cell(g['solve_ms_p95'])} |")
        lines.append("")
    return lines


def _total(groups: Sequence[Mapping[str, Any]], detection: str,
           where: Callable[[Mapping[str, Any]], bool] = lambda g: True) -> tuple[int, int]:
    """(violations, setups) of the groups of a detection setting that pass ``where``."""
    chosen = [g for g in groups if g["detection"] == detection and where(g) and g["runs"]]
    return sum(g["violations"] for g in chosen), len(chosen)


def check_claims(groups: Sequence[Mapping[str, Any]]) -> list[dict[str, str]]:
    """Compare a campaign's summary with the paper's claims about Fig. 3.

    Parameters
    ----------
    groups : sequence of dict
        Output of :func:`summarise`.

    Returns
    -------
    list of dict
        ``claim``, ``rule`` (how it is checked), ``verdict`` (``holds``, ``does not hold`` or ``not covered`` when
        the campaign has no run for it) and ``detail`` (the numbers).
    """
    claims = []

    def add(claim: str, rule: str, covered: bool, ok: bool, detail: str) -> None:
        claims.append({"claim": claim, "rule": rule, "verdict": ("holds" if ok else "does not hold") if covered
                       else "not covered", "detail": detail})

    small, n_small = _total(groups, "bounds", lambda g: g["n_vehicles"] <= 5 and g["n_obstacles"] <= 5)
    add("With the bounds, all robots stay safe for N <= 5 and N_o <= 5.",
        "total violations at `bounds` over the setups with N <= 5, N_o <= 5 is 0", n_small > 0, small == 0,
        f"{small} violation(s) over {n_small} setup(s)")
    dense = [g for g in groups if g["detection"] == "bounds" and g["n_vehicles"] == 10 and g["n_obstacles"] >= 10
             and g["runs"]]
    add("With the bounds, N = 10 and N_o >= 10 give at most 4 violations.",
        "total violations at `bounds` is <= 4 in each setup with N = 10, N_o >= 10", bool(dense),
        all(g["violations"] <= 4 for g in dense),
        ", ".join(f"N_o = {g['n_obstacles']}: {g['violations']}" for g in dense) or "no such setup")
    b_total, b_setups = _total(groups, "bounds")
    u_total, u_setups = _total(groups, "unlimited")
    add("The bounds do not affect overall safety compared with an unlimited range.",
        "total violations at `bounds` <= total at `unlimited` + 2 (over all setups)", b_setups > 0 and u_setups > 0,
        b_total <= u_total + 2, f"bounds {b_total}, unlimited {u_total}")
    r_total, r_setups = _total(groups, "1.0/1.5")
    per_setup = {(g["n_vehicles"], g["n_obstacles"]): g["violations"] for g in groups
                 if g["detection"] == "bounds" and g["runs"]}
    restrictive = [g for g in groups if g["detection"] == "1.0/1.5" and g["runs"]
                   and (g["n_vehicles"], g["n_obstacles"]) in per_setup]
    add("At 1.0/1.5 m the number of violations increases dramatically.",
        "total at `1.0/1.5` >= 2 x max(total at `bounds`, 1), and `1.0/1.5` >= `bounds` in every setup",
        r_setups > 0 and b_setups > 0,
        r_total >= 2 * max(b_total, 1) and all(g["violations"] >= per_setup[(g["n_vehicles"], g["n_obstacles"])]
                                               for g in restrictive),
        f"1.0/1.5 {r_total}, bounds {b_total}")
    return claims


def _plot_violations(path: Path, groups: Sequence[Mapping[str, Any]], title: str) -> None:
    """Fig. 3 layout: one panel per N, total violations per N_o as bars grouped by detection setting."""
    from flightstack.sim.plots import _new_figure, _save

    counts = sorted({g["n_vehicles"] for g in groups})
    obstacles = sorted({g["n_obstacles"] for g in groups})
    detections = detection_order(g["detection"] for g in groups)
    fig = _new_figure(3.6 * max(len(counts), 1), 3.4)
    axes: list[Axes] = list(np.atleast_1d(fig.subplots(1, max(len(counts), 1), sharey=True)))
    width = 0.8 / max(len(detections), 1)
    value = {(g["n_vehicles"], g["n_obstacles"], g["detection"]): g["violations"] for g in groups if g["runs"]}
    labels = {d: d for d in detections}
    for g in groups:  # the bounds with their numbers
        if g["detection"] == "bounds" and g["detection_range_quad_m"] is not None:
            labels["bounds"] = f"bounds {g['detection_range_quad_m']:.2f}/{g['detection_range_obstacle_m']:.2f}"
    for ax, n in zip(axes, counts, strict=False):
        x = np.arange(len(obstacles), dtype=float)
        for k, detection in enumerate(detections):
            heights = [value.get((n, n_o, detection), np.nan) for n_o in obstacles]
            bars = ax.bar(x + (k - (len(detections) - 1) / 2) * width, heights, width, label=labels[detection])
            ax.bar_label(bars, labels=["" if math.isnan(h) else f"{h:.0f}" for h in heights], fontsize=7)
        ax.set_xticks(x, [str(n_o) for n_o in obstacles])
        ax.set_xlabel("number of obstacles $N_o$")
        ax.set_title(f"N = {n}")
        ax.grid(axis="y", alpha=0.3)
    from matplotlib.ticker import MaxNLocator

    top = max((v for v in value.values()), default=0)
    for ax in axes:
        ax.set_ylim(0.0, 1.15 * max(top, 1))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    axes[0].set_ylabel("total barrier violations")
    axes[0].legend(title="$R_{dd}$ / $R_{ddo}$ (m)", fontsize=7, title_fontsize=7)
    fig.suptitle(title)
    _save(fig, path, dpi=150)


def write_report(out_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Summarise a campaign folder's ``runs.jsonl``: ``summary.csv``, ``summary.md``, ``violations.png``, ``report.md``.

    Parameters
    ----------
    out_dir : str or Path
        Campaign folder with ``runs.jsonl`` (and ``campaign.json``, if written by :func:`run_campaign`).

    Returns
    -------
    dict
        ``out_dir``, ``rows``, ``ok``, ``errors``, ``violations``, ``collisions``, ``sim_s``, ``wall_s``,
        ``groups`` (:func:`summarise`), ``claims`` (:func:`check_claims`), ``files``.

    Raises
    ------
    CampaignError
        If the folder has no readable rows.
    """
    out = Path(out_dir)
    rows = read_rows(out / RUNS_FILE)
    if not rows:
        raise CampaignError(f"{out / RUNS_FILE}: no runs to report")
    manifest_path = out / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text(encoding="utf-8")) if manifest_path.exists() else {}
    grid = manifest.get("grid", {})
    if grid:
        valid = {run_key(n, n_o, d, s) for n in grid["vehicle_counts"] for n_o in grid["obstacle_counts"]
                 for d in grid["detections"] for s in grid["seeds"]}
        rows = [row for row in rows if row["key"] in valid]
    groups = summarise(rows)
    claims = check_claims(groups)
    ok = [r for r in rows if r.get("status") == STATUS_OK]
    errors = [r for r in rows if r.get("status") != STATUS_OK]
    overrides = manifest.get("overrides") or (rows[0].get("overrides") or {})
    tag = override_tag(overrides)
    name = grid.get("name") or rows[0].get("grid", "campaign")
    through = manifest.get("through", "sim")
    title = f"Campaign {name}" + (f" ({tag})" if tag else "") + (" through fly" if through == "fly" else "")
    totals = {"rows": len(rows), "ok": len(ok), "errors": len(errors),
              "violations": sum(r["violations"] for r in ok), "collisions": sum(r["collisions"] for r in ok),
              "sim_s": sum(r["sim_s"] for r in ok), "wall_s": sum(r["wall_s"] or 0.0 for r in rows)}
    expected = None
    if grid:
        expected = (len(grid["vehicle_counts"]) * len(grid["obstacle_counts"]) * len(grid["detections"])
                    * len(grid["seeds"]))

    _write_summary_csv(out / "summary.csv", groups)
    (out / "summary.md").write_text("\n".join([f"# {title}: summary", "", *_setup_tables(groups)]),
                                    encoding="utf-8")
    _plot_violations(out / "violations.png", groups, f"{title}: total barrier violations")

    reached = sum(r["goals_reached"] for r in ok)
    vehicles = sum(r["n_vehicles"] for r in ok)
    stops = Counter(r["stop_reason"] for r in ok)
    lines = [f"# {title}", ""]
    if grid:
        scene = grid["scene"]
        cap = f", capped at {grid['max_time_s']:g} s" if grid.get("max_time_s") else ""
        lines += [
            "## Grid", "",
            "- Path: " + ("every run flown through `flightstack fly --lockstep` (the emulator and one onboard process "
                          "per vehicle over MAVLink; takeoff from below the start and landing included in the "
                          "simulated time)." if through == "fly" else "the in-process simulator "
                                                                         "(`flightstack sim`)."),
            f"- Setups: N in {grid['vehicle_counts']}, N_o in {grid['obstacle_counts']}; detection settings "
            f"{', '.join(grid['detections'])}; seeds {grid['seeds'][0]}..{grid['seeds'][-1]} "
            f"({len(grid['seeds'])} per setting): {expected} runs.",
            f"- Scenes: starts, goals and obstacle centres uniform in {scene['box_min_m']} .. {scene['box_max_m']} m, "
            f"obstacle radii uniform in {scene['obstacle_radius_range_m']} m; starts (goals) at least "
            f"d_s + 2 r_q + {scene['clearance_margin_m']:g} m apart and r_o + r_q + d_so + "
            f"{scene['clearance_margin_m']:g} m from every obstacle; arena walls {scene['arena_margin_m']:g} m "
            f"outside the box, z in {scene['arena_z_m']} m.",
            f"- Controller: profile {overrides.get('profile', 'default')}, "
            f"{', '.join(f'{k} {v:g}' for k, v in manifest['controller'].items())}"
            + (f"; overrides: {tag}" if tag else "") + ".",
            f"- Time limit per run: the end of the slowest minimum-jerk reference + {grid['extra_time_s']:g} s{cap}; "
            + ("a run stops 1 s after every vehicle is at its goal." if grid["stop_at_goal"] else
               "runs do not stop at the goal."),
            "",
        ]
    lines += [
        "## Totals", "",
        f"- Runs: {len(ok)} ok, {len(errors)} errors" + (f", {expected - len(rows)} missing" if expected and
                                                         expected > len(rows) else "") + ".",
        f"- Barrier violations {totals['violations']}, collisions {totals['collisions']}; goals reached "
        f"{reached}/{vehicles}.",
        f"- Stop reasons: {', '.join(f'{k} {v}' for k, v in stops.most_common())}.",
        f"- Simulated {totals['sim_s']:.0f} s in {totals['wall_s']:.0f} s of worker wall time.",
        "",
        "## The paper's claims", "",
        "| claim | check | verdict | numbers |", "|---|---|---|---|",
        *[f"| {c['claim']} | {c['rule']} | **{c['verdict']}** | {c['detail']} |" for c in claims],
        "",
        "## Per setup", "", "![total barrier violations](violations.png)", "",
        *_setup_tables(groups),
    ]
    if errors:
        lines += ["## Errors", "", *[f"- `{r['key']}`: {r['error']}" for r in errors], ""]
    (out / "report.md").write_text("\n".join(lines), encoding="utf-8")
    files = [str(out / name) for name in ("summary.csv", "summary.md", "violations.png", "report.md")]
    return {"out_dir": str(out), **totals, "groups": groups, "claims": claims, "files": files}
