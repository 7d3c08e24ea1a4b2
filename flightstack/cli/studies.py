"""Subcommands of studies and checks: ``bounds``, ``campaign``, ``campaign-compare``, ``experiment``, ``replay``,
``fuzz``, ``faults``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

__all__ = ["add_bounds", "add_campaign", "add_campaign_compare", "add_experiment", "add_faults", "add_fuzz",
           "add_replay"]

log = logging.getLogger("flightstack")


def _cmd_bounds(args: argparse.Namespace) -> int:
    from flightstack import bounds

    v_rel = args.v_max if args.static else 2.0 * args.v_max
    safety = args.safety_distance
    if safety is None:
        safety = 0.2 if args.static else 0.4
    result = bounds.detection_range_bounds(
        alpha1=args.alpha1,
        alpha2=args.alpha2,
        a_max_m_s2=args.a_max,
        v_rel_max_m_s=v_rel,
        required_distance_m=safety + args.radius_self + args.radius_other,
        dt_s=args.dt,
    )
    if args.json:
        print(json.dumps(result.as_dict()))
    else:
        print(bounds.format_table(result, static=args.static, v_rel_max_m_s=v_rel,
                                  required_distance_m=safety + args.radius_self + args.radius_other))
    return 0


def _worker_log_level(verbose: int) -> int:
    """Log level of campaign and experiment workers: errors only, -v warnings, -vv info."""
    return logging.ERROR - 10 * min(verbose, 2)


def _cmd_campaign(args: argparse.Namespace) -> int:
    import dataclasses

    from flightstack.sim.campaign import default_campaign_dir, run_campaign
    from flightstack.sim.campaign_report import write_report
    from flightstack.sim.campaign_runs import GRIDS, parse_overrides

    overrides = parse_overrides(args.set)
    out = args.out or default_campaign_dir(args.grid, overrides, through=args.through)
    workers = args.workers if args.workers is not None else (1 if args.through == "fly" else 2)
    try:
        if args.report_only:
            report = write_report(out)
        else:
            grid = GRIDS[args.grid]
            if args.max_time is not None:
                grid = dataclasses.replace(grid, max_time_s=args.max_time)
            for flag, name in (("--vehicles", "vehicle_counts"), ("--obstacles", "obstacle_counts"),
                               ("--detection", "detections")):
                chosen = getattr(args, name)
                if not chosen:
                    continue
                values = getattr(grid, name)
                unknown = sorted({str(value) for value in chosen} - {str(value) for value in values})
                if unknown:
                    print(f"flightstack campaign: {flag} {', '.join(unknown)} is not in the {grid.name} grid "
                          f"({', '.join(str(value) for value in values)})", file=sys.stderr)
                    return 2
                grid = dataclasses.replace(grid, **{name: tuple(value for value in values if value in chosen)})
            report = run_campaign(grid, out, workers=workers, executor=args.executor,
                                  scheduler=args.scheduler, resume=args.resume, overrides=overrides,
                                  keep_runs=args.keep_runs, progress=not args.no_progress,
                                  log_level=_worker_log_level(args.verbose), through=args.through)
    except KeyboardInterrupt:
        print(f"flightstack campaign: interrupted; finished runs are in {out}/runs.jsonl, continue with --resume",
              file=sys.stderr)
        return 130
    print(f"{report['ok']} runs ok, {report['errors']} errors; {report['violations']} barrier violations, "
          f"{report['collisions']} collisions; simulated {report['sim_s']:.0f} s in {report['wall_s']:.0f} s "
          "worker wall time")
    for claim in report["claims"]:
        print(f"  [{claim['verdict']}] {claim['claim']} ({claim['detail']})")
    print("\n".join(report["files"]))
    return 0 if report["errors"] == 0 else 1


def _cmd_campaign_compare(args: argparse.Namespace) -> int:
    from flightstack.sim.compare import compare_campaigns

    report = compare_campaigns(args.baseline, args.feature, args.out, bench_steps=args.bench_steps)
    print(f"{report['matched_runs']} runs matched; {report['baseline']['overrides']} -> "
          f"{report['feature']['overrides']}")
    for check in report["checks"]:
        print(f"  [{check['verdict']}] {check['claim']} ({check['detail']})")
    print("\n".join(report["files"]))
    return 0


def _cmd_experiment_detection_range(args: argparse.Namespace) -> int:
    from flightstack.sim.experiments import format_detection_table, run_detection_range_experiment

    out = args.out or Path("runs") / "detection-range"
    result = run_detection_range_experiment(out, resolution_m=args.resolution, workers=args.workers,
                                            progress=not args.no_progress,
                                            log_level=_worker_log_level(args.verbose))
    print("controller profile: paper (the paper's formulation)")
    print(format_detection_table(result["rows"]))
    print(f"{sum(r['runs'] for r in result['rows'])} runs in {result['wall_s']:.0f} s")
    for failure in result["failed"]:
        print(f"v_max {failure['v_max_m_s']:.2f} m/s FAILED: {failure['error']}")
    print("\n".join(result["files"]))
    return 1 if result["failed"] else 0


def _cmd_experiment_lab(args: argparse.Namespace) -> int:
    from flightstack.sim.experiments import LAB_MISSION, run_lab_experiment

    out = args.out or Path("runs") / "lab-experiment"
    result = run_lab_experiment(out, mission_path=args.mission or LAB_MISSION, setpoint_modes=args.setpoints,
                                lockstep=args.lockstep, seed=args.seed)
    for f in result["flights"]:
        print(f"{f['setpoint_mode']} (controller profile {f['controller'].get('profile')}): "
              f"{'ok' if f['ok'] else 'FAILED'}: violations {f['violations']}, collisions "
              f"{f['collisions']}, legs {f['legs_completed']} of {f['legs_total']}")
    print("\n".join(result["files"]))
    return 0 if all(f["ok"] for f in result["flights"]) else 1


def _cmd_replay(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission
    from flightstack.sim.replay import load_run, write_replay

    mission = load_mission(args.mission) if args.mission is not None else None
    result = write_replay(load_run(args.run_dir, mission), args.out or args.run_dir / "replay.gif",
                          fps=args.fps, speed=args.speed)
    print(f"wrote {result['path']}: {result['frames']} frames, {result['t_start_s']:.1f}..{result['t_end_s']:.1f} s"
          f" of run time, {result['violation_frames']} frames with pairs closer than required")
    return 0


def _cmd_fuzz(args: argparse.Namespace) -> int:
    try:
        from flightstack import fuzz
    except ImportError as exc:  # hypothesis is a test extra
        print(f"flightstack fuzz: {exc}; install the test extra (pip install 'flightstack[test]')", file=sys.stderr)
        return 2
    names = list(fuzz.TARGETS) if args.target == "all" else [args.target]
    if not set(names) <= set(fuzz.TARGETS):
        print(f"flightstack fuzz: unknown target {args.target!r}; targets: all, {', '.join(fuzz.TARGETS)}",
              file=sys.stderr)
        return 2
    reports = [fuzz.run_target(name, seconds=args.seconds / len(names), seed=args.seed) for name in names]
    print(fuzz.format_reports(reports))
    return 1 if any(r.findings for r in reports) else 0


def _cmd_faults(args: argparse.Namespace) -> int:
    from flightstack.faults import scenarios

    chosen = scenarios.select(args.only)
    if args.list:
        for scenario in chosen:
            clock = "lockstep" if scenario.lockstep_capable else "real time"
            print(f"{scenario.name:28s} {scenario.group:18s} {clock:9s} {'; '.join(scenario.faults) or '-'}")
        return 0

    def report(result: dict) -> None:
        runs = result.get("runs") or [{}]
        tally = f", {result['passed_runs']} of {len(runs)} runs" if len(runs) > 1 else ""
        clock = ", lockstep" if result.get("lockstep") else ""
        print(f"{result['name']}: {'pass' if result['passed'] else 'FAIL'} ({result['wall_s']:.0f} s{tally}{clock}): "
              f"{result['happened']}" + ("" if result["passed"] else f"\n    failures: {result['failures']}"),
              flush=True)

    if args.seeds < 1:
        print("flightstack faults: --seeds must be at least 1", file=sys.stderr)
        return 2
    if args.rejudge:
        results = [r for r in (scenarios.rejudge_scenario(s, args.out) for s in chosen) if r is not None]
        for result in results:
            report(result)
    else:
        results = scenarios.run_scenarios(chosen, args.out, lockstep=args.lockstep, seeds=args.seeds,
                                          on_result=report)
    if args.doc is not None:
        scenarios.write_report(args.doc, args.out)
        print(f"wrote {args.doc}")
    return 0 if all(r["passed"] for r in results) else 1


def add_bounds(sub: argparse._SubParsersAction) -> None:
    """The ``bounds`` subcommand's arguments."""
    p = sub.add_parser("bounds", help="minimum detection ranges of the paper's Propositions 1 and 2")
    p.add_argument("--alpha1", type=float, default=36.0, help="ECBF gain alpha1 (1/s^2)")
    p.add_argument("--alpha2", type=float, default=22.0, help="ECBF gain alpha2 (1/s)")
    p.add_argument("--a-max", type=float, default=2.0, help="acceleration limit of the ego (m/s^2)")
    p.add_argument("--v-max", type=float, default=1.5, help="speed limit of each quadrotor (m/s)")
    p.add_argument("--radius-self", type=float, default=0.2, help="radius of the ego quadrotor (m)")
    p.add_argument("--radius-other", type=float, default=0.2, help="radius of the other entity (m)")
    p.add_argument("--safety-distance", type=float, default=None,
                   help="safety distance d_s (m); default 0.4 between quadrotors, 0.2 to static obstacles")
    p.add_argument("--static", action="store_true", help="the other entity is a static obstacle")
    p.add_argument("--dt", type=float, default=0.1, help="NMPC discretization step for the discrete bounds (s)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_bounds)


def add_campaign(sub: argparse._SubParsersAction) -> None:
    """The ``campaign`` subcommand's arguments."""
    p = sub.add_parser("campaign", help="the paper's simulation campaign (Fig. 3): random scenes over N, N_o and "
                                        "detection ranges, in parallel, resumable")
    p.add_argument("--grid", choices=("paper", "smoke"), default="paper",
                   help="paper: 3 x 4 setups x 4 detection settings x 10 seeds (480 runs); smoke: 4 short runs")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel workers (default 2; --through fly flies one run at a time)")
    p.add_argument("--through", choices=("sim", "fly"), default="sim",
                   help="sim: the in-process simulator; fly: every run through flightstack fly --lockstep (the "
                        "emulator and one onboard process per vehicle over MAVLink), to compare the two paths on "
                        "the same scenes with campaign-compare")
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local worker processes, or a Dask distributed cluster")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="Dask scheduler address (default: a LocalCluster of --workers processes)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/campaign-<grid>[-<overrides>])")
    p.add_argument("--resume", action="store_true", help="continue the campaign in --out, skipping finished runs")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report from --out's runs.jsonl")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="controller override of every run, e.g. deadlock=right_hand (repeatable)")
    p.add_argument("--max-time", type=float, default=None, help="cap each run's simulated time (s)")
    p.add_argument("--vehicles", dest="vehicle_counts", type=int, action="append", default=[], metavar="N",
                   help="run only the setups with N quadrotors (repeatable; default all)")
    p.add_argument("--obstacles", dest="obstacle_counts", type=int, action="append", default=[], metavar="N_O",
                   help="run only the setups with N_O obstacles (repeatable; default all)")
    p.add_argument("--detection", dest="detections", action="append", default=[], metavar="SETTING",
                   help="run only this detection setting of the grid, e.g. bounds (repeatable; default all)")
    p.add_argument("--keep-runs", action="store_true", help="keep each run's folder (CSV files) under --out/runs/")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_campaign)


def add_campaign_compare(sub: argparse._SubParsersAction) -> None:
    """The ``campaign-compare`` subcommand's arguments."""
    p = sub.add_parser("campaign-compare", help="two campaigns of the same grid side by side (a controller feature "
                                                "off and on): violations, goal reach, infeasible steps, solve time")
    p.add_argument("baseline", type=Path, help="campaign folder of the baseline (e.g. the paper's controller)")
    p.add_argument("feature", type=Path, help="campaign folder of the same grid with the feature on")
    p.add_argument("--out", type=Path, default=None, help="Markdown report (default FEATURE/comparison.md)")
    p.add_argument("--bench-steps", type=int, default=400,
                   help="steps per constraint count of the side-by-side solve-time benchmark (0: none)")
    p.set_defaults(func=_cmd_campaign_compare)


def add_experiment(sub: argparse._SubParsersAction) -> None:
    """The ``experiment`` subcommand's arguments."""
    p = sub.add_parser("experiment", help="the paper's experiments")
    experiment_sub = p.add_subparsers(dest="experiment", required=True)
    e = experiment_sub.add_parser("detection-range", help="Fig. 2: smallest violation-free detection range of a "
                                                          "head-on swap per v_max, against the bounds")
    e.add_argument("--out", type=Path, default=None, help="output folder (default runs/detection-range)")
    e.add_argument("--resolution", type=float, default=0.05, help="bisection resolution (m)")
    e.add_argument("--workers", type=int, default=1, help="worker processes (one speed each)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.set_defaults(func=_cmd_experiment_detection_range)
    e = experiment_sub.add_parser("lab", help="Fig. 4: the paper's lab mission flown through flightstack fly (rate and "
                                              "actuator setpoints), closest approaches and distance plots")
    e.add_argument("--mission", type=Path, default=None, help="mission (default missions/paper_real_world.yaml)")
    e.add_argument("--setpoints", nargs="+", choices=("rate", "actuator"), default=["rate", "actuator"],
                   help="setpoint modes to fly, one flight each")
    e.add_argument("--lockstep", action="store_true", help="fly in lockstep (the emulator owns time)")
    e.add_argument("--seed", type=int, default=0, help="the emulator's noise seed")
    e.add_argument("--out", type=Path, default=None, help="output folder (default runs/lab-experiment)")
    e.set_defaults(func=_cmd_experiment_lab)


def add_replay(sub: argparse._SubParsersAction) -> None:
    """The ``replay`` subcommand's arguments."""
    p = sub.add_parser("replay", help="animation of a sim or fly run folder (GIF, or MP4 with ffmpeg)")
    p.add_argument("run_dir", type=Path, help="run folder of flightstack sim or flightstack fly")
    p.add_argument("--out", type=Path, default=None, help="FILE.gif or FILE.mp4 (default RUN_DIR/replay.gif)")
    p.add_argument("--fps", type=float, default=10.0, help="frames per second")
    p.add_argument("--speed", type=float, default=1.0, help="run seconds per animation second")
    p.add_argument("--mission", type=Path, default=None, help="the run's mission file (exact sizes and ranges)")
    p.set_defaults(func=_cmd_replay)


def add_fuzz(sub: argparse._SubParsersAction) -> None:
    """The ``fuzz`` subcommand's arguments."""
    p = sub.add_parser("fuzz", help="fuzz every parser of network input (emulator, PX4 link, neighbour channel, "
                                    "mocap) with hypothesis; prints examples and findings per target")
    p.add_argument("--target", default="all", metavar="NAME|all",
                   help="emulator, px4, neighbours, mocap or all (default)")
    p.add_argument("--seconds", type=float, default=60.0, metavar="S",
                   help="total fuzzing time, shared equally by the targets")
    p.add_argument("--seed", type=int, default=0, help="first hypothesis seed (each run of 50 examples takes the next)")
    p.set_defaults(func=_cmd_fuzz)


def add_faults(sub: argparse._SubParsersAction) -> None:
    """The ``faults`` subcommand's arguments."""
    p = sub.add_parser("faults", help="the fault scenarios of docs/reliability.md: one real fly run each, judged on "
                                      "its run folder")
    p.add_argument("--out", type=Path, default=Path("runs") / "faults", help="run folders (default runs/faults)")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run only these scenarios")
    p.add_argument("--doc", type=Path, default=None,
                   help="write the markdown table of every verdict in --out here, e.g. docs/reliability.md")
    p.add_argument("--lockstep", action="store_true",
                   help="fly the rows whose faults act on simulated time in lockstep (the others in real time)")
    p.add_argument("--seeds", type=int, default=1, metavar="K", help="fly every row K times, seeds 0..K-1")
    p.add_argument("--rejudge", action="store_true",
                   help="fly nothing: judge the runs already in --out again with the current checks")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.set_defaults(func=_cmd_faults)
