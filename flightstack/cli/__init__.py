"""Command line: ``flightstack SUBCOMMAND ...``.

Subcommands only parse arguments and call the modules below (grouped: :mod:`flightstack.cli.flight`,
:mod:`flightstack.cli.studies`, :mod:`flightstack.cli.lab`); errors a user can fix (a bad mission file, a missing
vehicle file) are printed as one clear message with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys

from flightstack.cli.flight import add_bench, add_emulate, add_fly, add_onboard, add_sim
from flightstack.cli.lab import add_fleet, add_install_service, add_keys, add_mocap_relay, add_netem, add_preflight
from flightstack.cli.studies import (
    add_bounds,
    add_campaign,
    add_campaign_compare,
    add_experiment,
    add_faults,
    add_fuzz,
    add_replay,
)
from flightstack.errors import FlightstackError

__all__ = ["build_parser", "main"]

#: Every subcommand's argument builder, in the order of ``flightstack --help``.
_SUBCOMMANDS = (
    add_bounds, add_sim, add_bench, add_emulate, add_onboard, add_fly, add_campaign, add_campaign_compare,
    add_experiment, add_mocap_relay, add_preflight, add_install_service, add_replay, add_fleet, add_keys, add_netem,
    add_fuzz, add_faults,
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



