"""The ground mocap relay end to end: the motioncapture mock backend -> MocapRelay -> real UDP -> each vehicle's
ATT_POS_MOCAP receiver (the onboard process's ``udp:`` mocap source), and the CLI's JSON summary."""

from __future__ import annotations

import json
import select
import threading
import time

import numpy as np
import pytest

from flightstack import frames
from flightstack.cli import main
from flightstack.config import ConfigError
from flightstack.emulator.testing import free_udp_port
from flightstack.estimation.mocap import MocapSample, open_mocap_source
from flightstack.lab.relay import MocapRelay
from flightstack.lab.site import site_from_dict

#: Two tracked bodies of the mock backend: quad0 level, quad1 turned 90 degrees about the vertical axis.
BODIES = "quad0(1,2,3,1,0,0,0);quad1(4,5,6,0.70710678,0,0.70710678,0)"
LATENCY_S = 0.004


def lab(ports: list[int], bodies: list[str], *, up_axis: str = "z", system: str = "mock") -> dict:
    return {
        "name": "relay_lab",
        "ground": {"address": "127.0.0.1"},
        "mocap": {"kind": "relay", "system": system, "host": BODIES, "up_axis": up_axis, "latency_s": LATENCY_S},
        "vehicles": [{"id": k, "body": body, "companion": "127.0.0.1", "px4": f"udpin:0.0.0.0:{14540 + k}",
                      "mocap_port": port} for k, (body, port) in enumerate(zip(bodies, ports, strict=True))],
    }


def drain(receivers, seconds: float) -> list[list[MocapSample]]:
    """Poll every receiver for ``seconds`` (a bound on waiting)."""
    got: list[list[MocapSample]] = [[] for _ in receivers]
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        select.select([r.fileno() for r in receivers], [], [], 0.05)
        for k, receiver in enumerate(receivers):
            got[k].extend(receiver.poll())
    return got


def test_every_vehicle_gets_its_own_body_in_enu_with_capture_stamps():
    """A Y-up mocap world: the relay converts to ENU; a body that is not tracked is reported, not fatal."""
    ports = [free_udp_port() for _ in range(3)]
    site = site_from_dict(lab(ports, ["quad0", "quad1", "ghost"], up_axis="y"))
    receivers = [open_mocap_source(f"udp:127.0.0.1:{port}", body=f"v{k}") for k, port in enumerate(ports)]
    summary: dict = {}
    started = time.time()
    relay = MocapRelay(site, report_every_s=0.5)
    try:
        worker = threading.Thread(target=lambda: summary.update(relay.run(duration_s=1.5)))
        worker.start()
        got = drain(receivers, 1.5)
        worker.join(10.0)
        got = [g + more for g, more in zip(got, drain(receivers, 0.2), strict=True)]
        ended = time.time()
    finally:
        relay.close()
        for receiver in receivers:
            receiver.close()
    quad0, quad1, ghost = got
    assert quad0 and quad1 and not ghost
    truth = (((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0)), ((4.0, 5.0, 6.0), (0.70710678, 0.0, 0.70710678, 0.0)))
    for samples, (pos, q) in zip((quad0, quad1), truth, strict=True):
        want_pos, want_q = frames.mocap_y_up_to_enu(np.array(pos), np.array(q))
        for s in samples:
            np.testing.assert_allclose(s.pos_enu_m, want_pos, atol=1e-5)  # Y-up (x, y, z) -> ENU (x, -z, y)
            np.testing.assert_allclose(s.q_enu_flu_wxyz, want_q, atol=1e-5)
            assert started - LATENCY_S <= s.t_capture_s <= s.t_arrival_s <= ended
        stamps = [s.t_capture_s for s in samples]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    np.testing.assert_allclose(quad0[0].pos_enu_m, [1.0, -3.0, 2.0], atol=1e-5)
    assert summary["error"] is None and summary["send_errors"] == 0
    bodies = summary["bodies"]
    assert bodies["quad0"]["sent"] == len(quad0) and bodies["quad1"]["sent"] == len(quad1)
    assert bodies["quad0"]["destination"] == f"127.0.0.1:{ports[0]}"
    assert bodies["ghost"]["sent"] == 0 and bodies["ghost"]["counters"]["frames_without_body"] > 0
    assert bodies["quad0"]["latency_ms"]["median"] >= LATENCY_S * 1e3  # capture is arrival minus the latency


def test_cli_relays_for_a_duration_and_writes_the_summary(tmp_path, capsys):
    import yaml

    port = free_udp_port()
    site_file = tmp_path / "lab.yaml"
    site_file.write_text(yaml.safe_dump(lab([port], ["quad1"])))
    receiver = open_mocap_source(f"udp:127.0.0.1:{port}", body="quad1")
    summary_file = tmp_path / "relay.json"
    try:
        code = main(["mocap-relay", "--site", str(site_file), "--duration", "1.0", "--summary", str(summary_file),
                     "--report-every", "0.5"])
        samples = drain([receiver], 0.2)[0]  # queued in the socket while the relay ran in this thread
    finally:
        receiver.close()
    assert code == 0
    summary = json.loads(summary_file.read_text())
    assert summary["site"] == "relay_lab" and summary["spec"] == f"mock:{BODIES}"
    assert summary["bodies"]["quad1"]["sent"] == len(samples) > 0
    np.testing.assert_allclose(samples[-1].pos_enu_m, [4.0, 5.0, 6.0], atol=1e-5)
    out = capsys.readouterr().out
    assert f"quad1 -> 127.0.0.1:{port}" in out and str(summary_file) in out


@pytest.mark.parametrize("mocap", [{"kind": "relay", "system": "external"}, {"kind": "vicon", "host": "10.0.0.3"}])
def test_a_site_without_a_system_to_relay_is_refused(mocap):
    data = lab([free_udp_port()], ["quad0"])
    data["mocap"] = mocap
    with pytest.raises(ConfigError, match="nothing for the relay to read"):
        MocapRelay(site_from_dict(data))
