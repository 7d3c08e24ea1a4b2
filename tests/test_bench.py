"""``flightstack bench nmpc``: the squeeze-scene benchmark, with a variant timed side by side."""

from __future__ import annotations

import json

from flightstack.cli import main


def test_bench_nmpc_times_an_override_beside_the_mission_controller(capsys):
    code = main(["bench", "nmpc", "--steps", "5", "--constraints", "0", "3", "--set", "relative_velocity=exact",
                 "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["variants"] == ["mission", "relative_velocity=exact"]
    rows = [(r["variant"], r["constraints"]) for r in report["results"]]
    # Interleaved per constraint count, so both see the same machine state.
    assert rows == [("mission", 0), ("relative_velocity=exact", 0), ("mission", 3), ("relative_velocity=exact", 3)]
    assert all(r["steps"] == 5 and r["median_ms"] > 0.0 for r in report["results"])
    assert all(r["min_margin_m"] is not None for r in report["results"] if r["constraints"] == 3)


def test_bench_nmpc_table_has_a_variant_column_only_with_variants(capsys):
    assert main(["bench", "nmpc", "--steps", "3", "--constraints", "0"]) == 0
    single = capsys.readouterr().out
    assert "variant" not in single and "constraints" in single
    assert main(["bench", "nmpc", "--steps", "3", "--constraints", "0", "--set", "deadlock=right_hand"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].startswith("variant") and any(line.startswith("deadlock=right_hand") for line in lines)


def test_bench_nmpc_rejects_an_unknown_override(capsys):
    assert main(["bench", "nmpc", "--steps", "3", "--constraints", "0", "--set", "relative_velocity=sideways"]) != 0
    assert "relative_velocity" in capsys.readouterr().err
