"""Subcommands that fly or time the stack: ``sim``, ``bench``, ``emulate``, ``onboard``, ``fly``."""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
from pathlib import Path

from flightstack.config import CONTROLLER_PROFILES

__all__ = ["add_bench", "add_emulate", "add_fly", "add_onboard", "add_sim"]

log = logging.getLogger("flightstack")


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
        vehicle_file = args.vehicle or Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml"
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


def _cmd_bench_auth(args: argparse.Namespace) -> int:
    from flightstack.comms.auth_bench import bench_auth, format_auth_report

    report = bench_auth(args.neighbours, args.rate, args.datagrams)
    print(json.dumps(report) if args.json else format_auth_report(report))
    return 0


def add_sim(sub: argparse._SubParsersAction) -> None:
    """The ``sim`` subcommand's arguments."""
    p = sub.add_parser("sim", help="in-process team simulation of a mission on simulated time")
    p.add_argument("mission", type=Path, help="mission YAML file")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/sim-<mission>-<time>)")
    p.add_argument("--seed", type=int, default=0, help="random seed (sensor noise, initial perturbations)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the mission's limit)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sim)


def add_bench(sub: argparse._SubParsersAction) -> None:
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
    b = bench_sub.add_parser("auth", help="the neighbour channel's signing and pair tags per datagram and their "
                                          "share of a core, beside Ed25519 signatures")
    b.add_argument("--neighbours", type=int, default=9, help="other vehicles each one hears")
    b.add_argument("--rate", type=float, default=100.0, help="broadcast rate of each vehicle, Hz")
    b.add_argument("--datagrams", type=int, default=2000, help="datagrams timed per figure")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_cmd_bench_auth)


def add_emulate(sub: argparse._SubParsersAction) -> None:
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


def add_onboard(sub: argparse._SubParsersAction) -> None:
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
    p.add_argument("--key-file", type=Path, default=None, help="this vehicle's keyring (`flightstack keys make`)")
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


def add_fly(sub: argparse._SubParsersAction) -> None:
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
