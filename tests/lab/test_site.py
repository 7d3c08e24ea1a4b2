"""Site files: the shipped example, validation errors that name the key, and site + mission -> onboard arguments."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from flightstack.cli import build_parser
from flightstack.config import ConfigError, load_mission
from flightstack.lab.site import (
    load_site,
    mocap_source_spec,
    neighbour_spec,
    onboard_arguments,
    onboard_settings,
    site_from_dict,
)
from flightstack.onboard import OnboardConfig

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "sites" / "example_lab.yaml"

BASE = {
    "name": "lab",
    "ground": {"address": "10.0.0.2"},
    "mocap": {"kind": "relay", "system": "vicon", "host": "10.0.0.3"},
    "neighbours": {"transport": "peers", "key_dir": "keys", "port": 14700},
    "vehicles": [
        {"id": 0, "body": "quad0", "companion": "10.0.0.20", "px4": "udpin:0.0.0.0:14540"},
        {"id": 1, "body": "quad1", "companion": "10.0.0.21", "px4": "/dev/ttyS1,921600", "neighbour_port": 14701},
    ],
}


def site(**changes):
    data = copy.deepcopy(BASE)
    for path, value in changes.items():
        node = data
        *parents, last = path.split("__")
        for key in parents:
            node = node[int(key)] if isinstance(node, list) else node[key]
        if value is KeyError:
            del node[last]
        else:
            node[last] = value
    return data


@pytest.fixture(scope="module")
def two_swap():
    return load_mission(ROOT / "missions" / "two_swap.yaml")


def test_the_example_site_loads_with_every_section(two_swap):
    s = load_site(EXAMPLE)
    assert s.name == "example_lab" and s.source == EXAMPLE
    assert (s.mocap.kind, s.mocap.system, s.mocap.up_axis, s.mocap.reader_spec) == ("relay", "vicon", "z",
                                                                                       "vicon:192.168.10.3")
    assert s.clock.max_offset_s == pytest.approx(0.005)
    assert s.neighbours is not None and s.neighbours.key_dir == EXAMPLE.parent / "keys"
    assert [v.px4 for v in s.vehicles] == ["udpout:127.0.0.1:14550", "/dev/ttyS1,921600"]
    assert s.preflight.offboard_loss_actions == ("land", "hold")
    text = EXAMPLE.read_text()
    for key in ("kind:", "system:", "up_axis:", "latency_s:", "max_offset_s:", "key_dir:", "companion:", "px4:",
                "mocap_port:", "address:"):  # every key is documented on the lines before it
        line = next(i for i, row in enumerate(text.splitlines()) if row.strip().startswith(key))
        assert text.splitlines()[line - 1].strip().startswith("#"), key
    settings = onboard_settings(s, two_swap, 1, out_dir="runs/x")
    assert settings["neighbours"] == "mcast:239.255.145.51:14700,iface=192.168.10.21"


def test_onboard_arguments_are_what_flightstack_onboard_accepts(two_swap):
    s = site_from_dict(site(), base_dir="/lab")
    args = onboard_arguments(s, two_swap, 0, out_dir="runs/v0")
    assert args == ["onboard", "--mission", str(two_swap.source), "--vehicle", "0", "--px4", "udpin:0.0.0.0:14540",
                    "--mocap", "udp:0.0.0.0:14640", "--mocap-body", "quad0",
                    "--neighbours", "peers:bind=10.0.0.20:14700,10.0.0.21:14701", "--key-file", "/lab/keys/v0.keys",
                    "--out", "runs/v0"]
    parsed = build_parser().parse_args(args)
    assert (parsed.vehicle, parsed.px4, parsed.mocap_body, parsed.key_file) == (0, "udpin:0.0.0.0:14540", "quad0",
                                                                                Path("/lab/keys/v0.keys"))
    config = OnboardConfig(**onboard_settings(s, two_swap, 1, out_dir="runs/v1"))
    assert (config.px4, config.mocap, config.mocap_body) == ("/dev/ttyS1,921600", "udp:0.0.0.0:14640", "quad1")
    assert config.neighbours == "peers:bind=10.0.0.21:14701,10.0.0.20:14700"


def test_direct_mocap_and_lone_vehicles():
    s = site_from_dict(site(mocap={"kind": "optitrack", "host": "10.0.0.5"}))
    assert mocap_source_spec(s, 0) == "optitrack:10.0.0.5"
    assert neighbour_spec(s, 0, [0]) is None
    y_up = site_from_dict(site(mocap={"kind": "optitrack", "host": "10.0.0.5", "up_axis": "y"}))
    with pytest.raises(ConfigError, match=r"mocap\.up_axis: flightstack onboard reads Z-up mocap worlds only"):
        mocap_source_spec(y_up, 0)
    alone = site_from_dict(site(neighbours=KeyError))
    assert neighbour_spec(alone, 0, [0]) is None
    with pytest.raises(ConfigError, match="needs a neighbours section"):
        neighbour_spec(alone, 0, [0, 1])


@pytest.mark.parametrize(("changes", "message"), [
    ({"bogus": 1}, "bogus: unknown key"),
    ({"mocap__knd": "relay"}, "mocap.knd: unknown key; did you mean 'kind'?"),
    ({"mocap__kind": "vicn"}, "mocap.kind: not an allowed value (did you mean 'vicon'?)"),
    ({"mocap__kind": "vicon"}, "mocap.system: mocap.system is for kind 'relay' only"),
    ({"mocap__host": ""}, "mocap.host: missing the mocap host"),
    ({"mocap__up_axis": "x"}, "mocap.up_axis: not an allowed value"),
    ({"mocap__latency_s": -0.1}, "mocap.latency_s: out of range"),
    ({"mocap__options": {"port": 22223}}, "mocap.options.port: option names and values must be text"),
    ({"ground__address": "groundpc"}, "ground.address: not an IPv4 address"),
    ({"neighbours__transport": "mcast", "neighbours__group": "10.0.0.1"}, "neighbours.group: not a multicast"),
    ({"neighbours__key_dir": KeyError}, "neighbours.key_dir: missing required key"),
    ({"vehicles__1__id": 0}, "vehicles[1].id: same id as vehicles[0]"),
    ({"vehicles__1__body": "quad0"}, "vehicles[1].body: same body as vehicles[0]"),
    ({"vehicles__1__companion": "10.0.0.20", "vehicles__1__neighbour_port": KeyError},
     "vehicles[1].mocap_port: same companion address and port as vehicles[0]"),
    ({"vehicles__0__px4": "udp://:14540"}, "vehicles[0].px4: not a PX4 connection"),
    ({"vehicles__0__px4": "udpout:host:99999"}, "vehicles[0].px4: not a PX4 connection"),
    ({"vehicles__1__px4": "/dev/ttyS1,fast"}, "vehicles[1].px4: not a serial device"),
    ({"vehicles__0__mocap_port": 0}, "vehicles[0].mocap_port: out of range"),
    ({"vehicles": []}, "vehicles: 0 entries, too few"),
    ({"preflight": {"offboard_loss_actions": ["land", "flip"]}},
     "preflight.offboard_loss_actions[1]: not an allowed value"),
    ({"preflight": {"cpu_max_fraction": 1.5}}, "preflight.cpu_max_fraction: out of range"),
])
def test_invalid_sites_name_the_key(changes, message):
    with pytest.raises(ConfigError) as info:
        site_from_dict(site(**changes), source="lab.yaml")
    assert str(info.value).startswith("lab.yaml: ")
    assert message in str(info.value)


def test_site_files_are_read_safely(tmp_path):
    path = tmp_path / "lab.yaml"
    path.write_text("name: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError, match="YAML tag not allowed"):
        load_site(path)
    path.write_text(yaml.safe_dump(BASE) + "name: again\n")
    with pytest.raises(ConfigError, match="duplicate key"):
        load_site(path)
    with pytest.raises(ConfigError, match="file not found"):
        load_site(tmp_path / "missing.yaml")


def test_vehicles_missing_from_the_site_or_the_mission(two_swap):
    s = site_from_dict(site())
    with pytest.raises(ConfigError, match="site 'lab' has no vehicle 5"):
        s.vehicle(5)
    with pytest.raises(ConfigError, match="mission 'two_swap' has no vehicle 3"):
        onboard_settings(s, two_swap, 3, out_dir="x")
    one = site_from_dict(site(vehicles=[BASE["vehicles"][0]]))
    with pytest.raises(ConfigError, match="has no vehicle 1"):
        onboard_arguments(one, two_swap, 0)
