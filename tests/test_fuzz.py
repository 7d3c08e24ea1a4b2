"""The fuzz targets with a fixed, small budget (deterministic hypothesis runs), proof that their checks catch the
faults they are there for (a pymavlink-style signing lock-out, a handler that raises), and the command."""

import pytest

from flightstack.cli import main
from flightstack.comms import signing
from flightstack.fuzz import TARGETS, format_reports, run_target

EXAMPLES = 80


@pytest.mark.parametrize("name", list(TARGETS))
def test_fuzz_target_finds_nothing(name):
    report = run_target(name, max_examples=EXAMPLES)
    assert report.findings == [], "\n".join(report.findings)
    assert report.examples == EXAMPLES
    assert report.markers > EXAMPLES // 2 and report.datagrams > report.markers


def test_neighbour_checks_catch_a_verifier_that_stores_timestamps_before_the_signature(monkeypatch):
    """The pymavlink 2.4.50 order: a stream's timestamp stored before its signature is checked. The forged
    far-future packets of the fuzzer must then lock the marker stream out, and be reported."""
    verify = signing.SignatureVerifier.verify

    def pymavlink_order(self, packet, now_s, commit=True):
        verdict = verify(self, packet, now_s, commit=commit)
        if verdict is signing.Verdict.BAD_SIGNATURE:
            block = len(packet) - signing.SIGNATURE_BLOCK_LEN
            stream = (packet[block], packet[5], packet[6])
            self._streams[stream] = max(self._streams.get(stream, -1),
                                        int.from_bytes(packet[block + 1:block + 7], "little"))
        return verdict

    monkeypatch.setattr(signing.SignatureVerifier, "verify", pymavlink_order)
    report = run_target("neighbours", max_examples=200, shrink=False)
    assert report.findings and "marker states sent" in report.findings[0]


def test_px4_checks_catch_a_handler_that_raises(monkeypatch):
    from flightstack.bridge import px4

    def broken(self, msg):
        raise ValueError("broken acknowledgement handler")

    monkeypatch.setattr(px4.Px4Link, "_on_ack", broken)
    report = run_target("px4", max_examples=200, shrink=False)
    assert report.findings and "handler errors" in report.findings[0]


def test_fuzz_command_prints_a_line_per_target(capsys):
    assert main(["fuzz", "--target", "mocap", "--seconds", "0.5", "--seed", "3"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["target", "examples", "datagrams", "markers", "seconds", "findings"]
    assert lines[1].split()[0] == "mocap" and int(lines[1].split()[1]) >= 50 and lines[1].split()[-1] == "0"
    assert main(["fuzz", "--target", "nothing"]) == 2
    assert "unknown target 'nothing'" in capsys.readouterr().err


def test_format_reports_lists_findings():
    from flightstack.fuzz import FuzzReport

    text = format_reports([FuzzReport("px4", 10, 40, 5, 1.0, ["FuzzCheckError: 1 handler errors"])])
    assert text.splitlines()[1].split() == ["px4", "10", "40", "5", "1.0", "1"]
    assert text.endswith("px4: FuzzCheckError: 1 handler errors")
