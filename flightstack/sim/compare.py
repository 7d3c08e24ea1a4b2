"""Two campaigns of the same grid side by side: a controller feature off (baseline) and on.

``flightstack campaign-compare BASELINE FEATURE`` reads both campaign folders (:mod:`flightstack.sim.campaign`),
keeps the runs that finished in both (same setup, detection setting and seed, hence the same scene), and writes one
Markdown report with

- per setup and detection setting: violations, collisions, goal reach and infeasible steps of both;
- the checks of the "beyond the paper" issue, each with its rule and numbers: at the non-conservative bounds fewer
  violations than the baseline in every setup and none for ``N <= 5``; at least 98 % of the vehicles at their goals
  within the time limit over the whole grid at the bounds; at least ten times fewer infeasible steps;
- optionally the solve-time cost of the feature, from :func:`flightstack.control.bench.run_nmpc_benchmark` with
  both campaigns' controller overrides timed side by side in the same run.

Two campaigns with the same controller that took different paths (``campaign --through sim`` and
``--through fly``) compare the simulator with the HIL path instead: the per-setup tables only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from flightstack.sim.campaign_report import detection_order, summarise
from flightstack.sim.campaign_runs import MANIFEST_FILE, RUNS_FILE, STATUS_OK, CampaignError, override_tag, read_rows

__all__ = ["GOAL_REACH_TARGET_PCT", "INFEASIBLE_FACTOR", "compare_campaigns", "comparison_checks"]

#: Vehicles at their goals within the time limit, over the whole grid at the bounds (%).
GOAL_REACH_TARGET_PCT = 98.0
#: The feature must cut the infeasible steps by at least this factor.
INFEASIBLE_FACTOR = 10.0
#: The detection setting at which the checks are made.
BOUNDS = "bounds"

Group = Mapping[str, Any]


def _load(folder: Path) -> tuple[dict[str, dict[str, Any]], dict[str, Any], dict[str, Any]]:
    """Finished rows by key, the controller overrides and the manifest of a campaign folder."""
    rows = read_rows(folder / RUNS_FILE)
    if not rows:
        raise CampaignError(f"{folder / RUNS_FILE}: no runs")
    manifest_path = folder / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text(encoding="utf-8")) if manifest_path.exists() else {}
    overrides = manifest.get("overrides") or rows[0].get("overrides") or {}
    return {r["key"]: r for r in rows if r.get("status") == STATUS_OK}, overrides, manifest


def _pct(part: float, whole: float) -> float | None:
    return 100.0 * part / whole if whole else None


def comparison_checks(base: Sequence[Group], feature: Sequence[Group]) -> list[dict[str, str]]:
    """The issue's checks on two :func:`~flightstack.sim.campaign_report.summarise` outputs of the same runs.

    Parameters
    ----------
    base, feature : sequence of dict
        Per (N, N_o, detection) groups of the baseline and of the feature campaign.

    Returns
    -------
    list of dict
        ``claim``, ``rule``, ``verdict`` (``holds``, ``does not hold``, ``not covered``) and ``detail``.
    """
    key = lambda g: (g["n_vehicles"], g["n_obstacles"], g["detection"])  # noqa: E731
    b_by = {key(g): g for g in base if g["runs"]}
    f_by = {key(g): g for g in feature if g["runs"]}
    at_bounds = sorted(k for k in b_by.keys() & f_by.keys() if k[2] == BOUNDS)
    checks = []

    def add(claim: str, rule: str, covered: bool, ok: bool, detail: str) -> None:
        checks.append({"claim": claim, "rule": rule, "detail": detail,
                       "verdict": ("holds" if ok else "does not hold") if covered else "not covered"})

    worse = [k for k in at_bounds if not (f_by[k]["violations"] < b_by[k]["violations"]
                                          or f_by[k]["violations"] == b_by[k]["violations"] == 0)]
    add("Fewer violations than the paper's mode in every setup at the bounds.",
        "per setup at `bounds`: feature < baseline, or both 0", bool(at_bounds), not worse,
        "; ".join(f"N={k[0]} N_o={k[1]}: {b_by[k]['violations']} -> {f_by[k]['violations']}" for k in at_bounds)
        or "no setup at the bounds")
    small = [k for k in at_bounds if k[0] <= 5]
    small_total = sum(f_by[k]["violations"] for k in small)
    add("Zero violations for N <= 5 at the bounds.", "feature's total at `bounds` over the setups with N <= 5 is 0",
        bool(small), small_total == 0, f"{small_total} violation(s) over {len(small)} setup(s)")

    def reach(by: Mapping[Any, Group]) -> tuple[float | None, int]:
        vehicles = sum(by[k]["n_vehicles"] * by[k]["runs"] for k in at_bounds)
        reached = sum(by[k]["goal_reach_pct"] / 100.0 * by[k]["n_vehicles"] * by[k]["runs"] for k in at_bounds)
        return _pct(reached, vehicles), vehicles

    f_reach, vehicles = reach(f_by)
    b_reach, _ = reach(b_by)
    add(f"At least {GOAL_REACH_TARGET_PCT:g} % of the vehicles reach their goals within the time limit at the bounds.",
        f"feature's goal reach over every run at `bounds` >= {GOAL_REACH_TARGET_PCT:g} %", vehicles > 0,
        f_reach is not None and f_reach >= GOAL_REACH_TARGET_PCT,
        f"baseline {_fmt_pct(b_reach)}, feature {_fmt_pct(f_reach)} of {vehicles} vehicle runs")
    common = sorted(b_by.keys() & f_by.keys())
    b_inf = sum(b_by[k]["infeasible_steps"] for k in common)
    f_inf = sum(f_by[k]["infeasible_steps"] for k in common)
    add(f"At least {INFEASIBLE_FACTOR:g} times fewer infeasible steps.",
        f"feature's infeasible steps x {INFEASIBLE_FACTOR:g} <= baseline's, over every common run", bool(common),
        f_inf * INFEASIBLE_FACTOR <= b_inf,
        f"baseline {b_inf}, feature {f_inf}" + (f" ({b_inf / f_inf:.1f} x fewer)" if f_inf else ""))
    return checks


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _fmt_pct(value: float | None) -> str:
    return "-" if value is None else f"{_fmt(value, 1)} %"


def _table(base: Sequence[Group], feature: Sequence[Group]) -> list[str]:
    key = lambda g: (g["n_vehicles"], g["n_obstacles"], g["detection"])  # noqa: E731
    f_by = {key(g): g for g in feature}
    order = {d: i for i, d in enumerate(detection_order(g["detection"] for g in base))}
    lines = ["| N | N_o | detection | runs | violations | collisions | goal reach | infeasible steps | closest margin "
             "(m) |", "|---|---|---|---|---|---|---|---|---|"]
    for b in sorted(base, key=lambda g: (g["n_vehicles"], g["n_obstacles"], order[g["detection"]])):
        f = f_by.get(key(b))
        if f is None:
            continue
        lines.append(f"| {b['n_vehicles']} | {b['n_obstacles']} | {b['detection']} | {b['runs']} | "
                     f"{b['violations']} -> {f['violations']} | {b['collisions']} -> {f['collisions']} | "
                     f"{_fmt_pct(b['goal_reach_pct'])} -> {_fmt_pct(f['goal_reach_pct'])} | "
                     f"{b['infeasible_steps']} -> {f['infeasible_steps']} | "
                     f"{_fmt(b.get('min_margin_m'))} -> {_fmt(f.get('min_margin_m'))} |")
    return lines


def _tag(overrides: Mapping[str, Any], through: str) -> str:
    """A campaign's label: its controller overrides, and the path if it flew through ``fly``."""
    tag = override_tag(overrides) or "profile default (no overrides)"
    return f"{tag}, through fly" if through == "fly" else tag


def compare_campaigns(baseline_dir: str | os.PathLike[str], feature_dir: str | os.PathLike[str],
                      out_path: str | os.PathLike[str] | None = None, *, bench_steps: int = 0) -> dict[str, Any]:
    """Compare two campaign folders run on the same grid and write the Markdown report.

    Parameters
    ----------
    baseline_dir, feature_dir : str or Path
        Campaign folders (``runs.jsonl``); their runs are matched by key (setup, detection setting, seed).
    out_path : str or Path, optional
        Markdown file to write (default ``FEATURE/comparison.md``); a JSON twin is written beside it.
    bench_steps : int
        When positive, time both campaigns' controllers with ``flightstack bench nmpc``'s scene, this many steps
        per constraint count, side by side in the same run, and add the table.

    Returns
    -------
    dict
        ``baseline``, ``feature`` (folders and override tags), ``matched_runs``, ``unmatched_runs``, ``checks``,
        ``bench`` (or ``None``), ``files``.

    Raises
    ------
    CampaignError
        If a folder has no runs or the two share no finished run.
    """
    base_dir, feat_dir = Path(baseline_dir), Path(feature_dir)
    base_rows, base_over, base_manifest = _load(base_dir)
    feat_rows, feat_over, feat_manifest = _load(feat_dir)
    common = sorted(base_rows.keys() & feat_rows.keys())
    if not common:
        raise CampaignError(f"{base_dir} and {feat_dir} share no finished run (not the same grid?)")
    base_groups = summarise(base_rows[k] for k in common)
    feat_groups = summarise(feat_rows[k] for k in common)
    paths = (base_manifest.get("through", "sim"), feat_manifest.get("through", "sim"))
    same_controller = base_over == feat_over
    # Two paths with one controller: the feature checks would judge the path, not a feature; the tables say it all.
    checks = [] if same_controller and paths[0] != paths[1] else comparison_checks(base_groups, feat_groups)
    base_tag = _tag(base_over, paths[0])
    feat_tag = _tag(feat_over, paths[1])
    bench = _bench(base_over, feat_over, bench_steps) if bench_steps > 0 and not same_controller else None
    manifest = base_manifest
    grid = manifest.get("grid", {})
    lines = [
        f"# Campaign comparison: {base_tag} vs {feat_tag}", "",
        f"- Baseline: `{base_dir.name}` ({base_tag}); feature: `{feat_dir.name}` ({feat_tag}).",
        f"- Runs matched by setup, detection setting and seed: {len(common)} "
        f"(unmatched: {len(base_rows) - len(common)} baseline, {len(feat_rows) - len(common)} feature).",
    ]
    detours = {name: (sum(rows[k].get("detour_steps", 0) for k in common),
                      sum(1 for k in common if rows[k].get("detour_steps", 0)))
               for name, rows in (("baseline", base_rows), ("feature", feat_rows))}
    lines.append("- Control steps with the deadlock rule's reference detour (`controller.deadlock`): "
                 + "; ".join(f"{name} {steps} in {runs} run(s)" for name, (steps, runs) in detours.items()) + ".")
    if grid:
        lines.append(f"- Time limit per run: the end of the slowest minimum-jerk reference + "
                     f"{grid['extra_time_s']:g} s" + (f", capped at {grid['max_time_s']:g} s" if grid.get("max_time_s")
                                                     else "") + ".")
    if checks:
        lines += ["", "## Checks", "", "| claim | check | verdict | numbers |", "|---|---|---|---|",
                  *[f"| {c['claim']} | {c['rule']} | **{c['verdict']}** | {c['detail']} |" for c in checks], ""]
    else:
        lines += [f"- The same controller through two paths ({paths[0]} -> {paths[1]}): the tables below compare "
                  "the paths on the same scenes; no feature checks.", ""]
    if bench is not None:
        from flightstack.control.bench import format_report

        lines += ["## Solve time (flightstack bench nmpc, both controllers in the same run)", "", "```",
                  format_report(bench), "```", ""]
    lines += ["## Per setup (baseline -> feature)", "", *_table(base_groups, feat_groups), ""]
    out = Path(out_path) if out_path is not None else feat_dir / "comparison.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines), encoding="utf-8")
    result = {"baseline": {"dir": str(base_dir), "overrides": base_tag, "detour_steps": detours["baseline"][0]},
              "feature": {"dir": str(feat_dir), "overrides": feat_tag, "detour_steps": detours["feature"][0]},
              "matched_runs": len(common), "unmatched_runs": len(base_rows) + len(feat_rows) - 2 * len(common),
              "checks": checks, "bench": bench, "groups": {"baseline": base_groups, "feature": feat_groups}}
    json_path = out.with_suffix(".json")
    json_path.write_text(json.dumps(result, indent=2, default=str) + "\n", encoding="utf-8")
    result["files"] = [str(out), str(json_path)]
    return result


def _bench(base_over: Mapping[str, Any], feat_over: Mapping[str, Any], steps: int) -> dict[str, Any]:
    """Both controllers in the NMPC benchmark's scene, timed side by side."""
    from flightstack.config import load_mission
    from flightstack.control.bench import DEFAULT_MISSION, run_nmpc_benchmark
    from flightstack.sim.run import apply_controller_overrides

    mission = load_mission(DEFAULT_MISSION)
    variants = {(override_tag(o) or "default"): apply_controller_overrides(mission, o) for o in (base_over, feat_over)}
    return run_nmpc_benchmark(steps=steps, variants=variants)
