"""The systemd unit of the onboard process: it parses, restarts only start-up failures, asks for real-time
scheduling, logs each run into its own folder, and ``systemd-analyze verify`` accepts it (when available)."""

from __future__ import annotations

import configparser
import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from flightstack.cli import main
from flightstack.config import ConfigError, load_mission
from flightstack.lab.service import install_commands, onboard_unit, unit_name
from flightstack.lab.site import load_site

ROOT = Path(__file__).resolve().parents[2]
SITE = ROOT / "sites" / "example_lab.yaml"


@pytest.fixture(scope="module")
def site():
    return load_site(SITE)


@pytest.fixture(scope="module")
def mission():
    return load_mission(ROOT / "missions" / "two_swap.yaml")


def parse(text: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string(text)
    return parser


def test_unit_keys_restart_policy_and_realtime(site, mission):
    text = onboard_unit(site, 0, mission, user="pilot", flightstack="/opt/fs/.venv/bin/flightstack")
    unit = parse(text)
    assert unit.sections() == ["Unit", "Service"]  # no [Install]: never started at boot
    service = unit["Service"]
    assert service["User"] == "pilot"
    assert service["Restart"] == "on-failure"
    assert service["RestartPreventExitStatus"].split()[0] == "1"  # only exit 2 (start-up failure) restarts
    assert {"SIGKILL", "SIGSEGV"} <= set(service["RestartPreventExitStatus"].split())
    assert unit["Unit"]["StartLimitBurst"] == "3" and unit["Unit"]["StartLimitIntervalSec"] == "120"
    assert (service["CPUSchedulingPolicy"], service["CPUSchedulingPriority"], service["LimitRTPRIO"]) == \
        ("fifo", "50", "50")
    assert service["Nice"] == "-10" and service["KillSignal"] == "SIGTERM" and int(service["TimeoutStopSec"]) >= 60
    assert "SupplementaryGroups" not in service  # vehicle 0 talks to PX4 over UDP
    exec_start = service["ExecStart"]
    assert exec_start.startswith("/bin/sh -c 'exec \"$$0\" \"$$@\" --out \"%S/flightstack/runs/onboard-two_swap-v0-")
    assert "/opt/fs/.venv/bin/flightstack onboard --mission " + str((ROOT / "missions" / "two_swap.yaml").resolve()) \
        in exec_start
    assert "--neighbours mcast:239.255.145.51:14700,iface=192.168.10.20" in exec_start
    assert "--key-file " + str((ROOT / "sites" / "keys" / "v0.keys").resolve()) in exec_start
    assert "refuses to take control of a vehicle that is" in text and "already armed" in text
    assert "never enable it at boot" in text


def test_serial_link_template_unit_and_no_realtime(site):
    text = onboard_unit(site, 1, None, user="pilot", missions_dir=ROOT / "missions", realtime=False)
    service = parse(text)["Service"]
    assert service["SupplementaryGroups"] == "dialout"  # /dev/ttyS1 needs the dialout group
    assert "CPUSchedulingPolicy" not in service and "LimitRTPRIO" not in service
    assert f"--mission {(ROOT / 'missions').resolve()}/%i.yaml" in service["ExecStart"]
    assert "onboard-%i-v1-" in service["ExecStart"]
    assert unit_name(1) == "flightstack-onboard-v1@.service"
    assert "sudo systemctl start flightstack-onboard-v1@MISSION" in "\n".join(install_commands(unit_name(1), "u"))


def test_the_wrapper_gives_each_run_its_own_folder(tmp_path, site, mission):
    """Run the unit's ExecStart as systemd would (after its own unescaping) with a stand-in flightstack."""
    fake = tmp_path / "flightstack"
    record = tmp_path / "argv.txt"
    fake.write_text(f"#!/bin/sh\nprintf '%s\\n' \"$@\" > {record}\n")
    fake.chmod(0o755)
    exec_start = parse(onboard_unit(site, 0, mission, user="pilot", flightstack=fake))["Service"]["ExecStart"]
    specifiers = {"%": "%", "S": str(tmp_path)}  # systemd: %% is %, %S the state directory root
    command = re.sub(r"%(.)", lambda m: specifiers[m[1]], exec_start).replace("$$", "$")
    subprocess.run(shlex.split(command), check=True, timeout=10)
    argv = record.read_text().splitlines()
    assert argv[:4] == ["onboard", "--mission", str((ROOT / "missions" / "two_swap.yaml").resolve()), "--vehicle"]
    out = argv[argv.index("--out") + 1]
    assert out.startswith(f"{tmp_path}/flightstack/runs/onboard-two_swap-v0-")
    stamp = out.rsplit("-v0-", 1)[1]
    assert len(stamp) == len("20260101-120000") and stamp[8] == "-" and stamp.replace("-", "").isdigit()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_accepts_the_units(tmp_path, site, mission):
    user = os.environ.get("USER") or "root"
    concrete = tmp_path / unit_name(0, mission)
    concrete.write_text(onboard_unit(site, 0, mission, user=user))
    instance = tmp_path / "flightstack-onboard-v1@two_swap.service"
    instance.write_text(onboard_unit(site, 1, None, user=user, missions_dir=ROOT / "missions"))
    for path in (concrete, instance):
        result = subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True,
                                timeout=60, cwd=tmp_path)
        complaints = [line for line in (result.stdout + result.stderr).splitlines() if path.name in line]
        assert complaints == [], complaints


def test_cli_writes_the_unit_and_prints_the_commands(tmp_path, capsys):
    out = tmp_path / "fs.service"
    code = main(["install-service", "--site", str(SITE), "--vehicle", "0", "--mission",
                 str(ROOT / "missions" / "two_swap.yaml"), "--output", str(out), "--user", "pilot"])
    assert code == 0
    assert parse(out.read_text())["Service"]["User"] == "pilot"
    printed = capsys.readouterr().out
    assert "it is not installed" in printed and "sudo systemctl daemon-reload" in printed
    assert f"sudo cp {out} /etc/systemd/system/flightstack-onboard-two_swap-v0.service" in printed


def test_bad_options_are_config_errors(site, tmp_path):
    with pytest.raises(ConfigError, match="rt_priority: out of range"):
        onboard_unit(site, 0, None, rt_priority=0, missions_dir=tmp_path)
    with pytest.raises(ConfigError, match="needs the missions folder"):
        onboard_unit(site, 0, None, missions_dir=tmp_path / "nowhere")
    with pytest.raises(ConfigError, match="must be a plain path"):
        onboard_unit(site, 0, None, missions_dir=tmp_path, runs_dir=tmp_path / "my runs")
    with pytest.raises(ConfigError, match="has no vehicle 9"):
        onboard_unit(site, 9, None, missions_dir=tmp_path)
