"""The run summary shared by simulations and flights."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flightstack.config import load_mission
from flightstack.summary import RunSummary, write_summary

MISSION = load_mission(Path(__file__).resolve().parents[1] / "missions" / "two_swap.yaml")


def _summary(**extra: object) -> RunSummary:
    return RunSummary.of_mission(
        "sim", MISSION, solve_ms=[1.0, 2.0, 3.0], statuses={"relaxed": 1, "ok": 2}, infeasible_steps=1,
        controller={"profile": "default"}, duration_s=12.5, stop_reason="goals reached", violations=0,
        collisions=0, min_margin_m=0.3, goals_reached=2, time_to_goal_s=[10.0, None], goal_distance_m=[0.1, 2.0],
        events=[], pairs={}, wall_s=3.0, **extra)


def test_the_common_keys_come_first_and_a_kinds_own_keys_follow(tmp_path: Path) -> None:
    data = write_summary(tmp_path / "summary.json", _summary(seed=4, realtime_factor=4.2))
    assert json.loads((tmp_path / "summary.json").read_text()) == data
    keys = list(data)
    assert keys[:3] == ["kind", "mission", "mission_file"] and keys[-2:] == ["seed", "realtime_factor"]
    assert data["vehicles"] == 2 and data["vehicle_ids"] == [0, 1]
    assert data["control_steps"] == 3 and data["solve_ms"]["median"] == pytest.approx(2.0)
    assert list(data["status_counts"]) == ["ok", "relaxed"]  # sorted


def test_an_own_key_may_not_shadow_a_common_one_and_the_kind_is_checked() -> None:
    with pytest.raises(ValueError, match="kind must be one of"):
        RunSummary.of_mission("replay", MISSION, solve_ms=[], statuses={}, infeasible_steps=0, controller={},
                              duration_s=None, stop_reason="", violations=None, collisions=None, min_margin_m=None,
                              goals_reached=0, time_to_goal_s=[], goal_distance_m=[], events=[], pairs={},
                              wall_s=None)
    summary = _summary()
    with pytest.raises(ValueError, match="common keys"):
        RunSummary(**{**{k: getattr(summary, k) for k in summary.__dataclass_fields__}, "extra": {"violations": 3}})


def test_a_strict_summary_refuses_what_json_cannot_hold_and_a_lenient_one_writes_it(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        write_summary(tmp_path / "a.json", _summary(realtime_factor=float("inf")))
    data = write_summary(tmp_path / "b.json", _summary(note=object(), realtime_factor=float("nan")), lenient=True)
    on_disk = json.loads((tmp_path / "b.json").read_text())
    assert on_disk["note"] is None and on_disk["realtime_factor"] != on_disk["realtime_factor"]  # NaN
    assert "note" in data
