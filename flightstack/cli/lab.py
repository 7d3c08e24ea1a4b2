"""Subcommands of a real lab: ``mocap-relay``, ``preflight``, ``install-service``, ``fleet``, ``netem``, ``keys``."""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
from pathlib import Path

__all__ = ["add_fleet", "add_install_service", "add_keys", "add_mocap_relay", "add_netem", "add_preflight"]

log = logging.getLogger("flightstack")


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


def _cmd_fleet(args: argparse.Namespace) -> int:
    from flightstack.config import load_mission
    from flightstack.lab.console import format_reports, format_table, run_console
    from flightstack.lab.fleet import Fleet, FleetConfig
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


def _cmd_keys_make(args: argparse.Namespace) -> int:
    from flightstack.comms.keys import make_team, write_team
    from flightstack.config import ConfigError
    from flightstack.lab.site import load_site

    if (args.site is None) == (args.vehicles is None):
        raise ConfigError("name the team once", key_path="keys make", allowed="--site SITE or --vehicles ID ...")
    out = args.out
    vehicle_ids = args.vehicles
    if args.site is not None:
        site = load_site(args.site)
        if site.neighbours is None:
            raise ConfigError("the site has no neighbour channel, so no keys", key_path="neighbours", file=args.site)
        out = out or site.neighbours.key_dir
        vehicle_ids = [v.id for v in site.vehicles]
    if out is None:
        raise ConfigError("where to write the keyrings", key_path="keys make", allowed="--out FOLDER")
    out.mkdir(parents=True, exist_ok=True)
    team = make_team(vehicle_ids, console_system_id=args.console_system_id)
    for path, keyring in zip(write_team(out, team), team.values(), strict=True):
        print(f"{path}: system id {keyring.system_id}, pair keys with {list(keyring.peers)}")
    print("copy each vehicle's file, and only that one, to its companion; console.keys stays on the ground PC")
    return 0


def _cmd_keys_show(args: argparse.Namespace) -> int:
    from flightstack.comms.keys import key_fingerprint, load_keyring

    for path in args.files:
        keyring = load_keyring(path)
        pairs = ", ".join(f"{peer}:{key_fingerprint(key)}" for peer, key in keyring.pair_keys.items())
        print(f"{path}: system id {keyring.system_id} (console {keyring.console_system_id}), link key "
              f"{key_fingerprint(keyring.link_key)}, pair keys {pairs}")
    return 0


def add_keys(sub: argparse._SubParsersAction) -> None:
    """The ``keys`` subcommand's arguments (``make``, ``show``)."""
    p = sub.add_parser("keys", help="make or show the team's keyrings for the signed neighbour channel")
    actions = p.add_subparsers(dest="action", required=True)
    make = actions.add_parser("make", help="fresh keyrings: one per vehicle (v<id>.keys) and the console's")
    make.add_argument("--site", type=Path, default=None, help="site file: its vehicles, into its neighbours.key_dir")
    make.add_argument("--vehicles", type=int, nargs="+", default=None, help="vehicle ids (without a site)")
    make.add_argument("--out", type=Path, default=None, help="folder to write (default: the site's key_dir)")
    make.add_argument("--console-system-id", type=int, default=250, help="the ground console's MAVLink system id")
    make.set_defaults(func=_cmd_keys_make)
    show = actions.add_parser("show", help="who a keyring speaks as and with whom (key fingerprints, never keys)")
    show.add_argument("files", type=Path, nargs="+", help="keyring files")
    show.set_defaults(func=_cmd_keys_show)


def add_mocap_relay(sub: argparse._SubParsersAction) -> None:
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


def add_preflight(sub: argparse._SubParsersAction) -> None:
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


def add_install_service(sub: argparse._SubParsersAction) -> None:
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


def add_fleet(sub: argparse._SubParsersAction) -> None:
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


def add_netem(sub: argparse._SubParsersAction) -> None:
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
