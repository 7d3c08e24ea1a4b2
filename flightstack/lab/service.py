"""``flightstack install-service``: a systemd unit that runs a vehicle's onboard process on its companion.

:func:`onboard_unit` writes the unit text; nothing is installed (the CLI prints the ``systemctl`` commands). The
unit

- runs ``flightstack onboard`` with the site's links for this vehicle (:func:`flightstack.lab.site.onboard_arguments`)
  from the virtual environment's ``flightstack`` script, as the given user;
- writes each run into its own folder ``<runs_dir>/onboard-<mission>-v<id>-<YYYYmmdd-HHMMSS>`` (a ``/bin/sh``
  wrapper adds the start time; the default runs folder is ``/var/lib/flightstack/runs``, the unit's
  ``StateDirectory``), and its console output goes to the journal;
- asks for real-time scheduling (``CPUSchedulingPolicy=fifo``, ``CPUSchedulingPriority``, ``LimitRTPRIO``) and a
  negative ``Nice`` (leave real time out with ``realtime=False`` where the kernel refuses it, e.g. in containers);
- never restarts into a flight: only start-up failures (exit status 2: a link, the mocap or the key could not be
  opened, nothing has flown) are restarted, at most ``StartLimitBurst`` times; a failure after that (exit 1, a crash,
  a kill) ends the unit. Besides, the onboard process refuses to take control of a vehicle that is already armed
  when it starts (its offboard state machine goes to ``released``);
- stops with SIGTERM, on which the onboard process lands the vehicle before it exits (``TimeoutStopSec`` leaves
  time for that), then SIGKILL.

Starting the unit starts a flight (the onboard process arms and takes off once its state estimate is healthy), so
the unit has no ``[Install]`` section: it is started by hand (``systemctl start``), never at boot. Without a
mission it is a template: ``systemctl start flightstack-onboard-v0@two_swap`` flies ``<missions_dir>/two_swap.yaml``.
"""

from __future__ import annotations

import getpass
import os
import re
import shutil
import sys
from pathlib import Path

from flightstack.config import ConfigError, MissionConfig
from flightstack.lab.site import SiteConfig, onboard_arguments, onboard_argv

__all__ = ["default_flightstack", "install_commands", "onboard_unit", "unit_name"]

#: ``flightstack onboard``'s exit status when it could not start (nothing has flown).
STARTUP_FAILURE_STATUS = 2
_DEFAULT_RUNS_DIR = "%S/flightstack/runs"
_SAFE_ARG = re.compile(r"[A-Za-z0-9_@%+=:,./-]+")
_PLAIN_PATH = re.compile(r"[A-Za-z0-9_@+=:,./-]+")


def default_flightstack() -> Path:
    """The ``flightstack`` script of the running interpreter's environment (a virtual environment's ``bin``)."""
    beside = Path(sys.executable).with_name("flightstack")
    if beside.exists():
        return beside
    found = shutil.which("flightstack")
    return Path(found) if found else beside


def unit_name(vehicle_id: int, mission: MissionConfig | None = None) -> str:
    """``flightstack-onboard-<mission>-v<id>.service``, or the template ``flightstack-onboard-v<id>@.service``."""
    if mission is None:
        return f"flightstack-onboard-v{vehicle_id}@.service"
    return f"flightstack-onboard-{_label(mission)}-v{vehicle_id}.service"


def _label(mission: MissionConfig) -> str:
    """The mission's name as it may appear in unit and folder names."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", mission.name)


def install_commands(name: str, path: str | os.PathLike[str]) -> list[str]:
    """The shell commands that install and run the unit file ``path`` named ``name``."""
    instance = name.removesuffix(".service").replace("@", "@MISSION") if "@" in name else name.removesuffix(".service")
    return [f"sudo cp {path} /etc/systemd/system/{name}", "sudo systemctl daemon-reload",
            f"sudo systemctl start {instance}    # starts the flight", f"journalctl -u {instance} -f",
            f"sudo systemctl stop {instance}     # lands, then stops"]


def _word(text: str, *, specifiers: bool = False) -> str:
    """One word of a systemd command line: variables (and, unless ``specifiers``, ``%``) escaped, quoted when
    needed."""
    if not specifiers:
        text = text.replace("%", "%%")
    text = text.replace("$", "$$")
    if _SAFE_ARG.fullmatch(text):
        return text
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _exec_command(site: SiteConfig, vehicle_id: int, mission: MissionConfig | None, script: Path,
                  missions_dir: str | os.PathLike[str] | None) -> tuple[str, str, str]:
    """The unit's ``flightstack onboard`` command line, its run-folder label and what it flies.

    With a mission the command names its file; without one it names ``MISSIONS/%i.yaml``, the mission of the
    template's instance. Raises :class:`ConfigError` on a mission without a file or a missing missions folder.
    """
    if mission is not None:
        if mission.source is None:
            raise ConfigError("the mission must come from a file", key_path="mission")
        args = onboard_arguments(site, mission, vehicle_id)
        mission_word = _word(str(Path(mission.source).resolve()))
        label = _label(mission)
        what = f"mission {mission.name}"
    else:
        folder = Path(missions_dir) if missions_dir is not None else Path(__file__).resolve().parents[2] / "missions"
        if not folder.is_dir():
            raise ConfigError("a template unit needs the missions folder", key_path="missions_dir",
                              value=str(folder), allowed="an existing folder of mission files (--missions-dir)")
        args = onboard_argv(site, vehicle_id, mission_path="", team_ids=[v.id for v in site.vehicles])
        mission_word = _word(str(folder.resolve()).replace("%", "%%") + "/%i.yaml", specifiers=True)
        label = "%i"
        what = f"the mission named by the instance (flightstack-onboard-v{vehicle_id}@MISSION)"
    if "--key-file" in args:
        index = args.index("--key-file") + 1
        args[index] = str(Path(args[index]).resolve())
    words = [_word(a) for a in [str(script), *args]]
    words[1 + args.index("--mission") + 1] = mission_word
    return " ".join(words), label, what


def onboard_unit(site: SiteConfig, vehicle_id: int, mission: MissionConfig | None = None, *,
                 user: str | None = None, flightstack: str | os.PathLike[str] | None = None,
                 runs_dir: str | os.PathLike[str] | None = None, missions_dir: str | os.PathLike[str] | None = None,
                 realtime: bool = True, rt_priority: int = 50, nice: int = -10, start_limit_burst: int = 3
                 ) -> str:
    """The systemd unit text of a vehicle's onboard process.

    Parameters
    ----------
    site : SiteConfig
    vehicle_id : int
    mission : MissionConfig, optional
        Loaded from a file (its path is made absolute); without one the unit is a template whose instance name is
        the mission's file name in ``missions_dir``.
    user : str, optional
        The account the process runs as (default: the current user).
    flightstack : str or Path, optional
        The ``flightstack`` script (default :func:`default_flightstack`).
    runs_dir : str or Path, optional
        Where the run folders go (default ``/var/lib/flightstack/runs``, written as ``%S/flightstack/runs``).
    missions_dir : str or Path, optional
        The missions folder of a template unit (default: ``missions`` beside the package, if it exists).
    realtime : bool
        Ask for ``SCHED_FIFO`` at ``rt_priority``.
    rt_priority : int
        Real-time priority, 1..99.
    nice : int
        Nice value, -20..19.
    start_limit_burst : int
        Start-up failures restarted within two minutes, >= 1.

    Returns
    -------
    str

    Raises
    ------
    ConfigError
        On an impossible option, a vehicle the site (or mission) does not have, or a template without a missions
        folder.
    """
    for key, value, low, high in (("rt_priority", rt_priority, 1, 99), ("nice", nice, -20, 19),
                                  ("start_limit_burst", start_limit_burst, 1, 100)):
        if not isinstance(value, int) or not low <= value <= high:
            raise ConfigError("out of range", key_path=key, value=value, allowed=f"an integer {low}..{high}")
    vehicle = site.vehicle(vehicle_id)
    user = user or getpass.getuser()
    script = Path(flightstack) if flightstack is not None else default_flightstack()
    runs = _DEFAULT_RUNS_DIR if runs_dir is None else str(Path(runs_dir).resolve())
    if runs_dir is not None and not _PLAIN_PATH.fullmatch(runs):
        raise ConfigError("the runs folder must be a plain path (it goes into a shell command)", key_path="runs_dir",
                          value=runs, allowed="letters, digits and _ @ + = : , . / -")
    command, label, what = _exec_command(site, vehicle_id, mission, script, missions_dir)
    name = unit_name(vehicle_id, mission)
    out = f"{runs}/onboard-{label}-v{vehicle_id}-$$(date +%%Y%%m%%d-%%H%%M%%S)"
    lines = [
        f"# flightstack onboard process of vehicle {vehicle_id} in site {site.name}, flying {what}.",
        "# Written by `flightstack install-service`; install and use it with:",
        *(f"#   {c}" for c in install_commands(name, name)),
        "#",
        "# Starting this unit starts a flight: the onboard process arms the vehicle and takes off as soon as its",
        "# state estimate is healthy. So there is no [Install] section: start it by hand, never enable it at boot.",
        "#",
        "# It never restarts into a flight. The onboard process refuses to take control of a vehicle that is",
        "# already armed when it starts (it goes to 'released' and leaves the vehicle to PX4), and only start-up",
        f"# failures are restarted: exit status {STARTUP_FAILURE_STATUS} (a link, the mocap or the key could not be "
        "opened; nothing has",
        f"# flown), at most {start_limit_burst} times in two minutes. Any other end (a landing, exit 1, a crash, a "
        "kill) ends the unit.",
        "# systemctl stop sends SIGTERM: the onboard process lands the vehicle, then exits; SIGKILL follows after",
        "# TimeoutStopSec.",
        "[Unit]",
        f"Description=flightstack onboard process, vehicle {vehicle_id} ({site.name})",
        "Wants=network-online.target",
        "# With chrony, enable chrony-wait.service so that time-sync.target waits for a synchronized clock.",
        "After=network-online.target time-sync.target",
        "StartLimitIntervalSec=120",
        f"StartLimitBurst={start_limit_burst}",
        "",
        "[Service]",
        "Type=simple",
        f"User={user}",
        *(["SupplementaryGroups=dialout"] if vehicle.px4.startswith("/") else []),
        "StateDirectory=flightstack",
        "WorkingDirectory=%S/flightstack",
        "Environment=PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1",
        "# Each run gets its own folder named after its start time (the shell adds the date).",
        f"ExecStart=/bin/sh -c 'exec \"$$0\" \"$$@\" --out \"{out}\"' {command}",
        "Restart=on-failure",
        "RestartSec=5",
        "RestartPreventExitStatus=1 SIGKILL SIGSEGV SIGABRT SIGBUS SIGILL SIGFPE",
        "KillMode=mixed",
        "KillSignal=SIGTERM",
        "TimeoutStopSec=90",
        "StandardOutput=journal",
        "StandardError=journal",
        f"Nice={nice}",
    ]
    if realtime:
        lines += [
            "# Real-time scheduling for the control loop. If the unit fails with 'Failed to set up CPU scheduling'",
            "# (no real-time budget for the service's cgroup, or a container), write it with --no-realtime.",
            "CPUSchedulingPolicy=fifo",
            f"CPUSchedulingPriority={rt_priority}",
            f"LimitRTPRIO={rt_priority}",
        ]
    return "\n".join(lines) + "\n"
