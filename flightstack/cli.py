"""Command line: ``flightstack SUBCOMMAND ...``.

Subcommands only parse arguments and call the modules below; errors a user can fix (a bad mission file, a missing
vehicle file) are printed as one clear message with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from flightstack.config import ConfigError

log = logging.getLogger("flightstack")


def _cmd_bounds(args: argparse.Namespace) -> int:
    from flightstack.control import bounds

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
    from flightstack.control.bench import run_nmpc_benchmark

    report = run_nmpc_benchmark(steps=args.steps, constraint_counts=tuple(args.constraints),
                                mission_path=args.mission)
    if args.json:
        print(json.dumps(report))
    else:
        from flightstack.control.bench import format_report

        print(format_report(report))
    return 0


def _cmd_emulate(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission, load_vehicle
    from flightstack.emulator.emulator import Emulator, EmulatorConfig, EmulatorError, default_run_dir, line_mission
    from flightstack.emulator.mocap import MocapConfig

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
        mocap=MocapConfig(rate_hz=args.mocap_rate, latency_s=args.mocap_latency, pos_noise_m=args.mocap_noise,
                          dropout=args.mocap_dropout))
    run_dir = args.out or default_run_dir(mission)
    try:
        emulator = Emulator(mission, config, run_dir=run_dir)
    except EmulatorError as exc:
        print(f"flightstack emulate: {exc}", file=sys.stderr)
        return 2
    log.warning("emulating %d vehicle(s) of %s; run folder %s; Ctrl-C stops", len(emulator.vehicles), mission.name,
                run_dir)
    try:
        summary = emulator.run(duration_s=args.duration)
    except KeyboardInterrupt:
        summary = emulator.close()
    print(json.dumps({key: summary[key] for key in ("mission", "vehicles", "world_time_s", "violations",
                                                    "collisions", "min_margin_m", "loop")}, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``flightstack`` argument parser with all subcommands."""
    parser = argparse.ArgumentParser(prog="flightstack", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", required=True)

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

    p = sub.add_parser("sim", help="in-process team simulation of a mission on simulated time")
    p.add_argument("mission", type=Path, help="mission YAML file")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/sim-<mission>-<time>)")
    p.add_argument("--seed", type=int, default=0, help="random seed (sensor noise, initial perturbations)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the mission's limit)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("bench", help="benchmarks")
    bench_sub = p.add_subparsers(dest="bench", required=True)
    b = bench_sub.add_parser("nmpc", help="closed-loop NMPC step time with 0, 3, 10 and 30 active constraints")
    b.add_argument("--steps", type=int, default=400, help="timed control steps per constraint count")
    b.add_argument("--constraints", type=int, nargs="+", default=[0, 3, 10, 30], help="constraint counts")
    b.add_argument("--mission", type=Path, default=None, help="take controller settings from this mission")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_cmd_bench)

    p = sub.add_parser("emulate", help="PX4-like MAVLink emulator hosting every vehicle of a mission in real time")
    p.add_argument("mission", type=Path, nargs="?", default=None, help="mission YAML file (or use --count)")
    p.add_argument("--count", type=int, default=None, help="N vehicles on the floor on a line, 1.5 m apart")
    p.add_argument("--vehicle", type=Path, default=None, help="vehicle file for --count (default voxl2_quad)")
    p.add_argument("--speedup", type=float, default=1.0, help="world seconds per wall-clock second")
    p.add_argument("--require-vision", action="store_true",
                   help="mocap-lab setup: a position estimate only while fused vision input arrives")
    p.add_argument("--legacy-actuator", action="store_true",
                   help="honour SET_ACTUATOR_CONTROL_TARGET like PX4 <= v1.13 (current PX4 ignores it)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="initial value of an emulated PX4 parameter, e.g. COM_OBL_RC_ACT=4 (repeatable)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind and send to")
    p.add_argument("--api-port", type=int, default=14540, help="vehicle k's API link sends to this port + k")
    p.add_argument("--gcs-port", type=int, default=14550, help="ground-station links send to this port")
    p.add_argument("--api-local-port", type=int, default=14580, help="local API port + k (0: any)")
    p.add_argument("--gcs-local-port", type=int, default=18570, help="local GCS port + k (0: any)")
    p.add_argument("--mocap-port", type=int, default=14640, help="vehicle k's mocap frames go to this port + k "
                                                                 "(0: no mocap)")
    p.add_argument("--mocap-rate", type=float, default=100.0, help="mocap frames per second")
    p.add_argument("--mocap-latency", type=float, default=0.005, help="mocap latency (s)")
    p.add_argument("--mocap-noise", type=float, default=0.0005, help="mocap position noise (m, std)")
    p.add_argument("--mocap-dropout", type=float, default=0.0, help="probability that a mocap frame is lost")
    p.add_argument("--duration", type=float, default=None, help="stop after this many world seconds")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor and mocap noise")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/emulate-<mission>-<time>)")
    p.set_defaults(func=_cmd_emulate)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``flightstack`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"flightstack: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flightstack: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

