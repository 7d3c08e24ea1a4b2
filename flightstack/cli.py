"""Command line: ``flightstack SUBCOMMAND ...``.

Subcommands only parse arguments and call the modules below; errors a user can fix (a bad mission file, a missing
vehicle file) are printed as one clear message with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
from pathlib import Path

from flightstack.config import CONTROLLER_PROFILES
from flightstack.errors import FlightstackError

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


def _cmd_sim(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission
    from flightstack.sim.run import run_simulation

    mission = load_mission(args.mission)
    summary = run_simulation(mission, out_dir=args.out, seed=args.seed, duration_s=args.duration,
                             progress=not args.no_progress)
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission
    from flightstack.control.bench import DEFAULT_MISSION, run_nmpc_benchmark
    from flightstack.sim.campaign_runs import override_tag, parse_overrides
    from flightstack.sim.run import apply_controller_overrides

    mission = load_mission(args.mission or DEFAULT_MISSION)
    base = "mission"
    if args.profile is not None:
        base = f"profile={args.profile}"
        mission = apply_controller_overrides(mission, {"profile": args.profile})
    variants = {base: mission}
    if args.set:
        overrides = parse_overrides(args.set)
        variants[override_tag(overrides)] = apply_controller_overrides(mission, overrides)
    report = run_nmpc_benchmark(steps=args.steps, constraint_counts=tuple(args.constraints), variants=variants)
    if args.json:
        print(json.dumps(report))
    else:
        from flightstack.control.bench import format_report

        print(format_report(report))
    return 0


def _cmd_emulate(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission, load_vehicle
    from flightstack.emulator.config import EmulatorConfig, line_mission
    from flightstack.emulator.emulator import Emulator, default_run_dir
    from flightstack.emulator.mocap import MocapConfig
    from flightstack.faults.spec import parse_faults

    if (args.mission is None) == (args.count is None):
        print("flightstack emulate: give a MISSION file or --count N (not both)", file=sys.stderr)
        return 2
    if args.mission is not None:
        mission = load_mission(args.mission)
    else:
        vehicle_file = args.vehicle or Path(__file__).resolve().parents[1] / "vehicles" / "voxl2_quad.yaml"
        mission = line_mission(args.count, load_vehicle(vehicle_file))
    overrides = {}
    for item in args.param:
        name, _, value = item.partition("=")
        try:
            overrides[name.strip()] = float(value)
        except ValueError:
            print(f"flightstack emulate: --param {item!r}: expected NAME=NUMBER", file=sys.stderr)
            return 2
    config = EmulatorConfig(
        host=args.host, api_remote_base_port=args.api_port, gcs_remote_port=args.gcs_port,
        api_local_base_port=args.api_local_port, gcs_local_base_port=args.gcs_local_port,
        mocap_base_port=args.mocap_port, speedup=args.speedup, require_vision=args.require_vision,
        legacy_actuator=args.legacy_actuator, seed=args.seed, param_overrides=overrides,
        faults=parse_faults(args.fault), lockstep=args.lockstep,
        mocap=MocapConfig(rate_hz=args.mocap_rate, latency_s=args.mocap_latency, pos_noise_m=args.mocap_noise,
                          dropout=args.mocap_dropout))
    run_dir = args.out or default_run_dir(mission)
    emulator = Emulator(mission, config, run_dir=run_dir)
    log.warning("emulating %d vehicle(s) of %s; run folder %s; Ctrl-C stops", len(emulator.vehicles), mission.name,
                run_dir)

    def on_stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # SIGINT and SIGTERM stop the loop: the run folder is written

    # Both explicitly: a process started in the background by a non-interactive shell inherits SIGINT ignored,
    # and Python then installs no Ctrl-C handler of its own (such an emulator could only be killed, unwritten).
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_stop)
    try:
        summary = emulator.run(duration_s=args.duration)
    except KeyboardInterrupt:
        summary = emulator.close()
    print(json.dumps({key: summary[key] for key in ("mission", "vehicles", "world_time_s", "violations",
                                                    "collisions", "min_margin_m", "loop")}, indent=2))
    return 0


def _cmd_onboard(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission
    from flightstack.faults.onboard import OnboardFaults
    from flightstack.faults.spec import parse_faults
    from flightstack.onboard import Onboard, OnboardConfig, default_links

    mission = load_mission(args.mission)
    index = [e.id for e in mission.vehicles].index(args.vehicle) if args.vehicle in [e.id for e in mission.vehicles] \
        else 0
    px4_default, mocap_default = default_links(index)
    out = args.out or Path("runs") / f"onboard-{mission.name}-vehicle{args.vehicle}"
    config = OnboardConfig(mission=mission, vehicle_id=args.vehicle, px4=args.px4 or px4_default,
                           mocap=args.mocap or mocap_default, mocap_body=args.mocap_body or "",
                           neighbours=args.neighbours, key_file=args.key_file, out_dir=out,
                           setpoint_mode=args.setpoints, start_at_unix_s=args.start_at, start=args.start,
                           start_wait_s=args.start_wait,
                           mocap_lost_action=args.mocap_lost, time_limit_s=args.time_limit,
                           lockstep=args.lockstep)
    faults = parse_faults(args.fault)
    injector = OnboardFaults(faults, args.vehicle) if faults else None
    out.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(out / "onboard.log")
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(min(root.level, logging.INFO))
    for h in root.handlers:
        if h is not handler and isinstance(h, logging.StreamHandler):
            h.setLevel(logging.WARNING - 10 * min(args.verbose, 2))
    return Onboard(config, faults=injector).run()


def _cmd_fly(args: argparse.Namespace) -> int:
    from flightstack.faults.spec import parse_faults
    from flightstack.fly import FlyConfig, fly

    kills = []
    for item in args.kill:
        vid, _, t = item.partition("@")
        try:
            kills.append((int(vid), float(t)))
        except ValueError:
            print(f"flightstack fly: --kill {item!r}: expected VEHICLE_ID@SECONDS", file=sys.stderr)
            return 2
    summary = fly(FlyConfig(mission_path=args.mission, out_dir=args.out, setpoint_mode=args.setpoints,
                            time_limit_s=args.time_limit, seed=args.seed, kill=tuple(kills),
                            faults=parse_faults(args.fault), emulator_args=tuple(args.emulator_arg),
                            onboard_args=tuple(args.onboard_arg), lockstep=args.lockstep))
    keys = ("mission", "setpoint_mode", "violations", "collisions", "min_margin_m", "goals_reached", "legs_total",
            "legs_completed", "all_legs_completed", "infeasible_steps", "solve_ms", "processes", "run_dir")
    print(json.dumps({k: summary.get(k) for k in keys}, indent=2))
    for name, o in summary["onboard"].items():
        dt, lat = o.get("loop_dt_ms") or {}, o.get("latency_ms") or {}
        print(f"{name}: {o.get('exit_reason')}, loop {o.get('achieved_rate_hz') or 0:.1f} Hz "
              f"(interval p99 {dt.get('p99') or math.nan:.1f} ms), mocap-to-setpoint latency "
              f"p50 {lat.get('median') or math.nan:.1f} ms p99 {lat.get('p99') or math.nan:.1f} ms, CPU "
              f"{o.get('cpu_share') or math.nan:.2f} of a core")
    loop = summary.get("emulator_loop") or {}
    print(f"emulator: real-time factor {loop.get('real_time_factor') or math.nan:.3f}, slipped "
          f"{loop.get('slipped_s') or 0.0:.3f} s, CPU {loop.get('cpu_share') or math.nan:.2f} of a core")
    ok = summary["violations"] == 0 and summary["collisions"] == 0 and summary["all_legs_completed"]
    return 0 if ok else 1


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


def _cmd_bench_campaign(args: argparse.Namespace) -> int:
    from flightstack.sim.campaign import benchmark_campaign, format_benchmark

    report = benchmark_campaign(workers=args.workers, seconds=args.seconds, n_obstacles=args.obstacles,
                                scenes=args.scenes, progress=args.verbose > 0)
    print(json.dumps(report) if args.json else format_benchmark(report))
    return 0


def _cmd_bench_hil(args: argparse.Namespace) -> int:
    from flightstack.hil import DEFAULT_HIL_MISSION, bench_hil, format_hil_report

    report = bench_hil(args.mission or DEFAULT_HIL_MISSION, background=args.background_load,
                       setpoint_mode=args.setpoints, out_dir=args.out, seed=args.seed)
    print(json.dumps(report) if args.json else format_hil_report(report))
    ok = report["violations"] == 0 and report["collisions"] == 0 and report["all_legs_completed"] \
        and report["all_exit_zero"]
    return 0 if ok else 1


# ---------------------------------------------------------------- lab tools (site, relay, preflight, service, replay)
def _cmd_mocap_relay(args: argparse.Namespace) -> int:
    import datetime

    from flightstack.lab.relay import MocapRelay
    from flightstack.lab.site import load_site

    site = load_site(args.site)
    logging.getLogger("flightstack.lab.relay").setLevel(logging.INFO)
    relay = MocapRelay(site, vehicle_ids=args.vehicles, report_every_s=args.report_every)
    previous = {sig: signal.signal(sig, lambda signum, frame: relay.stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = relay.run(duration_s=args.duration)
    finally:
        relay.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    path = args.summary or Path("runs") / f"mocap-relay-{site.name}-{stamp}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2) + "\n")
    for body, b in summary["bodies"].items():
        lat = b["latency_ms"]
        print(f"{body} -> {b['destination']}: {b['sent']} poses, {b['rate_hz'] or 0:.1f} Hz, latency median "
              f"{lat['median'] or math.nan:.1f} ms, p95 {lat['p95'] or math.nan:.1f} ms")
    print(f"summary: {path}")
    if summary["error"]:
        print(f"flightstack mocap-relay: {summary['error']}", file=sys.stderr)
        return 1
    return 0


def _cmd_preflight(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission
    from flightstack.lab.preflight import format_report, run_preflight
    from flightstack.lab.site import load_site

    site = load_site(args.site)
    mission = load_mission(args.mission) if args.mission is not None else None
    report = run_preflight(site, args.vehicle, mission, skip=tuple(args.skip), duration_s=args.duration)
    print(json.dumps(report.as_dict(), indent=2) if args.json else format_report(report))
    return 0 if report.ok else 1


def _cmd_install_service(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission
    from flightstack.lab.service import install_commands, onboard_unit, unit_name
    from flightstack.lab.site import load_site

    site = load_site(args.site)
    mission = load_mission(args.mission) if args.mission is not None else None
    text = onboard_unit(site, args.vehicle, mission, user=args.user, flightstack=args.flightstack,
                        runs_dir=args.runs_dir, missions_dir=args.missions_dir, realtime=not args.no_realtime,
                        rt_priority=args.rt_priority)
    name = unit_name(args.vehicle, mission)
    if args.output is None:
        print(text, end="")
        print("\n".join(["# save it as " + name + ", then:", *install_commands(name, name)]), file=sys.stderr)
        return 0
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text)
    print(f"wrote {args.output}; it is not installed. To install and use it:")
    print("\n".join(f"  {c}" for c in install_commands(name, args.output)))
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission
    from flightstack.sim.replay import load_run, write_replay

    mission = load_mission(args.mission) if args.mission is not None else None
    result = write_replay(load_run(args.run_dir, mission), args.out or args.run_dir / "replay.gif",
                          fps=args.fps, speed=args.speed)
    print(f"wrote {result['path']}: {result['frames']} frames, {result['t_start_s']:.1f}..{result['t_end_s']:.1f} s"
          f" of run time, {result['violation_frames']} frames with pairs closer than required")
    return 0
def _cmd_fleet(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission
    from flightstack.lab.fleet import Fleet, FleetConfig, format_reports, format_table, run_console
    from flightstack.lab.site import load_site

    site = load_site(args.site)
    d_s = load_mission(args.mission).controller.safety_distance_quad_m if args.mission is not None else 0.4
    config = FleetConfig.from_site(site, gcs_port=args.gcs_port, listen_host=args.listen, safety_distance_m=d_s)
    with Fleet(config) as fleet:
        missing = fleet.wait_for_vehicles(args.wait, settle_s=1.2)
        if missing:
            print(f"flightstack fleet: no heartbeat from vehicle(s) {missing} within {args.wait:g} s",
                  file=sys.stderr)
        if args.command is not None:
            reports = fleet.command(args.command)
            print(format_reports(reports))
            return 1 if missing or any(r.sent and not r.accepted for r in reports) else 0
        if args.once:
            print(format_table(fleet.rows()))
            return 1 if missing else 0
        return run_console(fleet, sys.stdout, keys=sys.stdin)


# ---------------------------------------------------------------- end of lab tools


# ---------------------------------------------------------------- fault injection and fuzzing (netem, fuzz)
def _cmd_netem(args: argparse.Namespace) -> int:
    import threading

    from flightstack.comms.netem import ImpairmentConfig, ImpairmentProxy, parse_address

    config = ImpairmentConfig(loss=args.loss, delay_s=args.delay * 1e-3, jitter_s=args.jitter * 1e-3,
                              duplicate=args.duplicate, reorder=args.reorder, corrupt=args.corrupt, seed=args.seed)
    listen, forward = parse_address(args.listen, "--listen"), parse_address(args.forward, "--forward")
    logging.getLogger("flightstack.comms.netem").setLevel(logging.INFO)
    proxy = ImpairmentProxy(listen, forward, config, stats_every_s=args.stats_every)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda signum, frame: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        proxy.run(stop)
    finally:
        proxy.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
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


# ---------------------------------------------------------------- end of fault injection and fuzzing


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


def _add_bounds(sub: argparse._SubParsersAction) -> None:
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


def _add_sim(sub: argparse._SubParsersAction) -> None:
    """The ``sim`` subcommand's arguments."""
    p = sub.add_parser("sim", help="in-process team simulation of a mission on simulated time")
    p.add_argument("mission", type=Path, help="mission YAML file")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/sim-<mission>-<time>)")
    p.add_argument("--seed", type=int, default=0, help="random seed (sensor noise, initial perturbations)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the mission's limit)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sim)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    """The ``bench`` subcommand's arguments."""
    p = sub.add_parser("bench", help="benchmarks")
    bench_sub = p.add_subparsers(dest="bench", required=True)
    b = bench_sub.add_parser("nmpc", help="closed-loop NMPC step time with 0, 3, 10 and 30 active constraints")
    b.add_argument("--steps", type=int, default=400, help="timed control steps per constraint count")
    b.add_argument("--constraints", type=int, nargs="+", default=[0, 3, 10, 30], help="constraint counts")
    b.add_argument("--mission", type=Path, default=None, help="take controller settings from this mission")
    b.add_argument("--profile", choices=tuple(CONTROLLER_PROFILES), default=None,
                   help="time the mission's controller under this profile (paper: the paper's formulation); "
                        "default: as the mission says (the default profile unless it names one)")
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="also time the controller with this override, side by side in the same run (repeatable; "
                        "e.g. relative_velocity=exact)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_cmd_bench)
    b = bench_sub.add_parser("campaign", help="campaign throughput at N = 10: simulated vehicle-seconds per "
                                              "wall-second per core, 1 worker and --workers")
    b.add_argument("--workers", type=int, default=2, help="worker processes of the parallel pass")
    b.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run")
    b.add_argument("--obstacles", type=int, default=10, help="static obstacles per scene")
    b.add_argument("--scenes", type=int, default=None, help="runs per pass (default max(2, workers))")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_cmd_bench_campaign)
    b = bench_sub.add_parser("hil", help="one fly run: CPU share of one core per process, the emulator's real-time "
                                         "factor, loop rates and latencies, the verdict")
    b.add_argument("mission", type=Path, nargs="?", default=None, help="mission file (default missions/lab_demo.yaml)")
    b.add_argument("--background-load", type=int, default=0, metavar="N",
                   help="run N busy processes beside the flight (overload on purpose)")
    b.add_argument("--setpoints", choices=("rate", "actuator"), default="rate", help="setpoint mode")
    b.add_argument("--out", type=Path, default=None, help="run folder (default a new temporary folder)")
    b.add_argument("--seed", type=int, default=0, help="emulator noise seed")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_cmd_bench_hil)


def _add_emulate(sub: argparse._SubParsersAction) -> None:
    """The ``emulate`` subcommand's arguments."""
    from flightstack.comms import mavlink as ports

    p = sub.add_parser("emulate", help="PX4-like MAVLink emulator hosting every vehicle of a mission in real time")
    p.add_argument("mission", type=Path, nargs="?", default=None, help="mission YAML file (or use --count)")
    p.add_argument("--count", type=int, default=None, help="N vehicles on the floor on a line, 1.5 m apart")
    p.add_argument("--vehicle", type=Path, default=None, help="vehicle file for --count (default voxl2_quad)")
    p.add_argument("--speedup", type=float, default=1.0, help="world seconds per wall-clock second")
    p.add_argument("--lockstep", action="store_true",
                   help="the world advances one control period at a time, once every companion has answered the "
                        "period's tick (TIMESYNC) request: as fast as the processes allow, the same on any machine")
    p.add_argument("--require-vision", action="store_true",
                   help="mocap-lab setup: a position estimate only while fused vision input arrives")
    p.add_argument("--legacy-actuator", action="store_true",
                   help="honour SET_ACTUATOR_CONTROL_TARGET like PX4 <= v1.13 (current PX4 ignores it)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="initial value of an emulated PX4 parameter, e.g. COM_OBL_RC_ACT=4 (repeatable)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind and send to")
    p.add_argument("--api-port", type=int, default=ports.PORT_API_REMOTE,
                   help="vehicle k's API link sends to this port + k")
    p.add_argument("--gcs-port", type=int, default=ports.PORT_GCS, help="ground-station links send to this port")
    p.add_argument("--api-local-port", type=int, default=ports.PORT_API_LOCAL, help="local API port + k (0: any)")
    p.add_argument("--gcs-local-port", type=int, default=ports.PORT_GCS_LOCAL, help="local GCS port + k (0: any)")
    p.add_argument("--mocap-port", type=int, default=ports.PORT_MOCAP,
                   help="vehicle k's mocap frames go to this port + k (0: no mocap)")
    p.add_argument("--mocap-rate", type=float, default=100.0, help="mocap frames per second")
    p.add_argument("--mocap-latency", type=float, default=0.005, help="mocap latency (s)")
    p.add_argument("--mocap-noise", type=float, default=0.0005, help="mocap position noise (m, std)")
    p.add_argument("--mocap-dropout", type=float, default=0.0, help="probability that a mocap frame is lost")
    p.add_argument("--duration", type=float, default=None, help="stop after this many world seconds")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor and mocap noise")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="debug: inject a fault, e.g. mocap-dropout:vehicle=0,at_s=9,for_s=1 (repeatable; see "
                        "flightstack.faults.spec)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/emulate-<mission>-<time>)")
    p.set_defaults(func=_cmd_emulate)


def _add_onboard(sub: argparse._SubParsersAction) -> None:
    """The ``onboard`` subcommand's arguments."""
    p = sub.add_parser("onboard", help="one vehicle's flight stack: EKF, neighbour sharing, ECBF-NMPC, PX4 bridge")
    p.add_argument("--mission", type=Path, required=True, help="mission YAML file")
    p.add_argument("--vehicle", type=int, required=True, help="this vehicle's id in the mission")
    p.add_argument("--px4", default=None, help="pymavlink connection to PX4 (default udpin:0.0.0.0:14540+index; "
                                               "udpout:HOST:PORT, /dev/ttyS1,921600, tcp:HOST:PORT)")
    p.add_argument("--mocap", default=None, help="mocap source (default udp:0.0.0.0:14640+index: ATT_POS_MOCAP; "
                                                 "vicon:HOST, optitrack:HOST, qualisys:HOST, vrpn:HOST)")
    p.add_argument("--mocap-body", default=None, help="rigid-body name in the mocap system (default quad<id>)")
    p.add_argument("--neighbours", default=None, help="neighbour channel: mcast:GROUP:PORT or "
                                                      "peers:bind=HOST:PORT,HOST:PORT,...")
    p.add_argument("--key-file", type=Path, default=None, help="the team's 32-byte signing key (hex)")
    p.add_argument("--setpoints", choices=("rate", "actuator"), default="rate",
                   help="attitude rate + thrust (current PX4) or per-motor actuator setpoints (PX4 <= 1.13)")
    p.add_argument("--start-at", type=float, default=None, help="Unix time the mission starts (default: when the "
                                                                "whole team hovers at its starts)")
    p.add_argument("--start", choices=("auto", "operator"), default="auto",
                   help="who starts the mission once the team hovers at its starts: auto (by itself) or operator "
                        "(the signed team start of `flightstack fleet`, key s)")
    p.add_argument("--start-wait", type=float, default=120.0,
                   help="with --start operator: seconds a ready vehicle waits for the team start before it lands")
    p.add_argument("--mocap-lost", choices=("land", "hold"), default="land",
                   help="what PX4 is asked to do when the state estimate is lost in flight")
    p.add_argument("--time-limit", type=float, default=None,
                   help="time limit of the process (s, on its clock: the emulator's in lockstep)")
    p.add_argument("--lockstep", action="store_true",
                   help="take the clock from the emulator's tick requests and answer each (flightstack emulate "
                        "--lockstep)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="debug: inject a fault on the mission clock, e.g. qp-fail:vehicle=0,at_s=5 (repeatable; see "
                        "flightstack.faults.spec)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/onboard-<mission>-vehicle<id>)")
    p.set_defaults(func=_cmd_onboard)


def _add_fly(sub: argparse._SubParsersAction) -> None:
    """The ``fly`` subcommand's arguments."""
    p = sub.add_parser("fly", help="emulator + one onboard process per vehicle, end to end over real sockets")
    p.add_argument("mission", type=Path, help="mission YAML file")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/fly-<mission>-<time>)")
    p.add_argument("--setpoints", choices=("rate", "actuator"), default="rate", help="setpoint kind")
    p.add_argument("--time-limit", type=float, default=None, help="wall-clock limit (s; default duration + 90)")
    p.add_argument("--seed", type=int, default=0, help="seed of the emulator's sensor noise")
    p.add_argument("--lockstep", action="store_true",
                   help="the emulator owns time: every process steps with it, as fast as they allow; two runs of "
                        "the same mission and seed give the same ground truth on any machine")
    p.add_argument("--kill", action="append", default=[], metavar="ID@SECONDS",
                   help="fault injection: SIGKILL vehicle ID's onboard process this long into its mission (the same "
                        "as --fault kill:vehicle=ID,at_s=SECONDS)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="fault injection, e.g. neighbours:loss=0.3,delay_s=0.1 or mocap-dropout:vehicle=0,at_s=9,"
                        "for_s=1 (repeatable; kinds and options: flightstack.faults.spec)")
    p.add_argument("--emulator-arg", action="append", default=[], help="extra argument for the emulator")
    p.add_argument("--onboard-arg", action="append", default=[], help="extra argument for every onboard process")
    p.set_defaults(func=_cmd_fly)


def _add_campaign(sub: argparse._SubParsersAction) -> None:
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


def _add_campaign_compare(sub: argparse._SubParsersAction) -> None:
    """The ``campaign-compare`` subcommand's arguments."""
    p = sub.add_parser("campaign-compare", help="two campaigns of the same grid side by side (a controller feature "
                                                "off and on): violations, goal reach, infeasible steps, solve time")
    p.add_argument("baseline", type=Path, help="campaign folder of the baseline (e.g. the paper's controller)")
    p.add_argument("feature", type=Path, help="campaign folder of the same grid with the feature on")
    p.add_argument("--out", type=Path, default=None, help="Markdown report (default FEATURE/comparison.md)")
    p.add_argument("--bench-steps", type=int, default=400,
                   help="steps per constraint count of the side-by-side solve-time benchmark (0: none)")
    p.set_defaults(func=_cmd_campaign_compare)


def _add_experiment(sub: argparse._SubParsersAction) -> None:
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


def _add_mocap_relay(sub: argparse._SubParsersAction) -> None:
    """The ``mocap-relay`` subcommand's arguments."""
    p = sub.add_parser("mocap-relay", help="ground PC: read the site's mocap system and send each vehicle its pose "
                                           "(ATT_POS_MOCAP over UDP)")
    p.add_argument("--site", type=Path, required=True, help="site YAML file (sites/*.yaml)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--vehicles", type=int, nargs="+", default=None, help="vehicle ids to serve (default: all)")
    p.add_argument("--report-every", type=float, default=5.0, help="seconds between rate/latency log lines")
    p.add_argument("--summary", type=Path, default=None,
                   help="JSON summary file (default runs/mocap-relay-<site>-<time>.json)")
    p.set_defaults(func=_cmd_mocap_relay)


def _add_preflight(sub: argparse._SubParsersAction) -> None:
    """The ``preflight`` subcommand's arguments."""
    p = sub.add_parser("preflight", help="check a vehicle's PX4, mocap, vision fusion, neighbour channel, clock and "
                                         "CPU headroom before flying in a site")
    p.add_argument("--site", type=Path, required=True, help="site YAML file")
    p.add_argument("--vehicle", type=int, required=True, help="the vehicle's id")
    p.add_argument("--mission", type=Path, default=None, help="mission file (thrust curve, controller, team)")
    p.add_argument("--duration", type=float, default=None, help="observation window (s; default from the site)")
    p.add_argument("--skip", action="append", default=[], choices=("cpu", "neighbours"),
                   help="leave a check out (repeatable)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_cmd_preflight)


def _add_install_service(sub: argparse._SubParsersAction) -> None:
    """The ``install-service`` subcommand's arguments."""
    p = sub.add_parser("install-service", help="write a systemd unit for a vehicle's onboard process (not installed)")
    p.add_argument("--site", type=Path, required=True, help="site YAML file")
    p.add_argument("--vehicle", type=int, required=True, help="the vehicle's id")
    p.add_argument("--mission", type=Path, default=None,
                   help="mission file (default: a template unit, the mission named by the instance)")
    p.add_argument("--output", type=Path, default=None, help="unit file to write (default: standard output)")
    p.add_argument("--user", default=None, help="account the onboard process runs as (default: you)")
    p.add_argument("--flightstack", type=Path, default=None,
                   help="the flightstack script (default: this virtual environment's)")
    p.add_argument("--runs-dir", type=Path, default=None, help="run folders (default /var/lib/flightstack/runs)")
    p.add_argument("--missions-dir", type=Path, default=None, help="missions folder of a template unit")
    p.add_argument("--rt-priority", type=int, default=50, help="SCHED_FIFO priority (1..99)")
    p.add_argument("--no-realtime", action="store_true", help="no real-time scheduling (containers)")
    p.set_defaults(func=_cmd_install_service)


def _add_replay(sub: argparse._SubParsersAction) -> None:
    """The ``replay`` subcommand's arguments."""
    p = sub.add_parser("replay", help="animation of a sim or fly run folder (GIF, or MP4 with ffmpeg)")
    p.add_argument("run_dir", type=Path, help="run folder of flightstack sim or flightstack fly")
    p.add_argument("--out", type=Path, default=None, help="FILE.gif or FILE.mp4 (default RUN_DIR/replay.gif)")
    p.add_argument("--fps", type=float, default=10.0, help="frames per second")
    p.add_argument("--speed", type=float, default=1.0, help="run seconds per animation second")
    p.add_argument("--mission", type=Path, default=None, help="the run's mission file (exact sizes and ranges)")
    p.set_defaults(func=_cmd_replay)


def _add_fleet(sub: argparse._SubParsersAction) -> None:
    """The ``fleet`` subcommand's arguments."""
    from flightstack.comms import mavlink as ports

    p = sub.add_parser("fleet", help="ground PC: live status of every vehicle over its ground-station MAVLink link, "
                                     "start/hold/land/disarm all (q or Ctrl-C lands every vehicle)")
    p.add_argument("--site", type=Path, required=True, help="site YAML file")
    p.add_argument("--mission", type=Path, default=None, help="mission file (its d_s for the barrier margin; "
                                                              "default 0.4 m)")
    p.add_argument("--once", action="store_true", help="print the table once and exit")
    p.add_argument("--command", choices=("hold", "land", "disarm", "start"), default=None,
                   help="send one team command, print each vehicle's result and exit (disarm: landed vehicles only; "
                        "start: the team start of vehicles flown with --start operator)")
    p.add_argument("--gcs-port", type=int, default=ports.PORT_GCS, help="UDP port the vehicles' GCS links send to")
    p.add_argument("--listen", default=None, help="local address to bind (default: the site's ground address)")
    p.add_argument("--wait", type=float, default=5.0, help="seconds to wait for every vehicle's heartbeat")
    p.set_defaults(func=_cmd_fleet)


def _add_netem(sub: argparse._SubParsersAction) -> None:
    """The ``netem`` subcommand's arguments."""
    p = sub.add_parser("netem", help="UDP relay that loses, delays, duplicates, reorders and corrupts datagrams in "
                                     "both directions (a portable stand-in for the kernel's netem)")
    p.add_argument("--listen", required=True, metavar="HOST:PORT", help="address the clients send to")
    p.add_argument("--forward", required=True, metavar="HOST:PORT", help="where their datagrams go; replies go "
                                                                          "back to the last client")
    p.add_argument("--loss", type=float, default=0.0, metavar="P", help="probability a datagram is dropped")
    p.add_argument("--delay", type=float, default=0.0, metavar="MS", help="delay (ms)")
    p.add_argument("--jitter", type=float, default=0.0, metavar="MS",
                   help="uniform jitter around the delay, +- this (ms); never reorders")
    p.add_argument("--duplicate", type=float, default=0.0, metavar="P", help="probability a datagram is sent twice")
    p.add_argument("--reorder", type=float, default=0.0, metavar="P",
                   help="probability a datagram swaps places with the next one")
    p.add_argument("--corrupt", type=float, default=0.0, metavar="P", help="probability one byte is changed")
    p.add_argument("--seed", type=int, default=0, help="seed of the random fates")
    p.add_argument("--stats-every", type=float, default=10.0, metavar="S", help="seconds between counter lines")
    p.set_defaults(func=_cmd_netem)


def _add_fuzz(sub: argparse._SubParsersAction) -> None:
    """The ``fuzz`` subcommand's arguments."""
    p = sub.add_parser("fuzz", help="fuzz every parser of network input (emulator, PX4 link, neighbour channel, "
                                    "mocap) with hypothesis; prints examples and findings per target")
    p.add_argument("--target", default="all", metavar="NAME|all",
                   help="emulator, px4, neighbours, mocap or all (default)")
    p.add_argument("--seconds", type=float, default=60.0, metavar="S",
                   help="total fuzzing time, shared equally by the targets")
    p.add_argument("--seed", type=int, default=0, help="first hypothesis seed (each run of 50 examples takes the next)")
    p.set_defaults(func=_cmd_fuzz)


def _add_faults(sub: argparse._SubParsersAction) -> None:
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


#: Every subcommand's argument builder, in the order of ``flightstack --help``.
_SUBCOMMANDS = (
    _add_bounds, _add_sim, _add_bench, _add_emulate, _add_onboard, _add_fly, _add_campaign, _add_campaign_compare,
    _add_experiment, _add_mocap_relay, _add_preflight, _add_install_service, _add_replay, _add_fleet, _add_netem,
    _add_fuzz, _add_faults,
)


def build_parser() -> argparse.ArgumentParser:
    """The ``flightstack`` argument parser with all subcommands."""
    parser = argparse.ArgumentParser(prog="flightstack", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def _command_name(args: argparse.Namespace) -> str:
    """The subcommand as typed: ``fly``, ``bench nmpc``, ``experiment lab``."""
    nested = getattr(args, args.command.replace("-", "_"), None) if args.command in ("bench", "experiment") else None
    return f"{args.command} {nested}" if isinstance(nested, str) else args.command


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``flightstack`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except FlightstackError as exc:
        # Every deliberate error ends here, once: bad input, a missing file, a peer that cannot be reached.
        print(f"flightstack {_command_name(args)}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flightstack: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

