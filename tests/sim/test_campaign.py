"""Tests of the simulation campaigns: random scenes, run set-up, resumable campaigns, executors and the report."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.cli import main
from flightstack.config import ConfigError, load_mission
from flightstack.sim import campaign as cmp
from flightstack.sim import campaign_report, campaign_runs, executors, scenes
from flightstack.sim.compare import compare_campaigns
from flightstack.sim.run import build_references

PAPER = campaign_runs.GRIDS["paper"]
SMOKE = campaign_runs.GRIDS["smoke"]
#: The smoke grid with 1.5 s runs, for the resume and executor tests.
SHORT = dataclasses.replace(SMOKE, name="short", max_time_s=1.5)
#: Two runs in a 1 m x 1 m box: one vehicle fits, three cannot keep 1.3 m apart (the scene draw fails).
CRAMPED = campaign_runs.CampaignGrid(
    name="cramped", vehicle_counts=(1, 3), obstacle_counts=(0,), detections=("unlimited",), seeds=(0,),
    scene=scenes.SceneSpec(box_min_m=(-0.5, -0.5, 1.0), box_max_m=(0.5, 0.5, 1.0), max_draws=200), max_time_s=1.0)
SPACING_M = 0.4 + 2 * 0.2 + 0.5  # d_s + 2 r_q + margin
OBSTACLE_CLEARANCE_M = 0.2 + 0.2 + 0.5  # + r_o: r_q + d_so + margin


def _pairwise_min(points: np.ndarray) -> float:
    if len(points) < 2:
        return math.inf
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    return float(d[np.triu_indices(len(points), 1)].min())


def _spec(grid: campaign_runs.CampaignGrid, n: int, n_o: int, detection: str, seed: int,
          **overrides) -> campaign_runs.RunSpec:
    [spec] = [s for s in grid.runs(overrides) if (s.n_vehicles, s.n_obstacles, s.detection, s.seed)
              == (n, n_o, detection, seed)]
    return spec


# --------------------------------------------------------------------------------------------------------------------
# Scenes


@settings(derandomize=True, max_examples=40, deadline=None, database=None)
@given(n=st.integers(1, 10), n_o=st.sampled_from([0, 5, 10, 20]), seed=st.integers(0, 10_000))
def test_scenes_follow_the_rejection_rules(n, n_o, seed):
    scene = scenes.generate_scene(n, n_o, seed)
    lo, hi = np.array([-8.0, -8.0, 0.5]), np.array([8.0, 8.0, 2.0])
    for points in (scene.starts_m, scene.goals_m, scene.obstacle_pos_m):
        assert np.all((points >= lo) & (points <= hi))
    assert scene.starts_m.shape == scene.goals_m.shape == (n, 3)
    assert scene.obstacle_pos_m.shape == (n_o, 3)
    assert np.all((scene.obstacle_radius_m >= 0.1) & (scene.obstacle_radius_m <= 1.0))
    assert _pairwise_min(scene.starts_m) >= SPACING_M
    assert _pairwise_min(scene.goals_m) >= SPACING_M
    for points in (scene.starts_m, scene.goals_m):
        gaps = np.linalg.norm(points[:, None, :] - scene.obstacle_pos_m[None, :, :], axis=-1)
        assert np.all(gaps >= scene.obstacle_radius_m[None, :] + OBSTACLE_CLEARANCE_M)
    again = scenes.generate_scene(n, n_o, seed)
    for a, b in zip(dataclasses.astuple(scene), dataclasses.astuple(again), strict=True):
        np.testing.assert_array_equal(a, b)


def test_scenes_differ_between_seeds_and_setups_and_fail_clearly_when_crowded():
    a, b, c = scenes.generate_scene(3, 5, 0), scenes.generate_scene(3, 5, 1), scenes.generate_scene(3, 10, 0)
    assert not np.allclose(a.starts_m, b.starts_m)
    assert not np.allclose(a.obstacle_pos_m, c.obstacle_pos_m[:5])
    with pytest.raises(scenes.SceneError, match="could not place start"):
        scenes.generate_scene(3, 0, 0, CRAMPED.scene)
    with pytest.raises(ValueError):
        scenes.generate_scene(0, 0, 0)
    with pytest.raises(ConfigError, match="radius range"):
        scenes.SceneSpec(obstacle_radius_range_m=(0.5, 0.1))


# --------------------------------------------------------------------------------------------------------------------
# Runs


def test_every_detection_setting_of_a_seed_flies_the_same_scene():
    missions = {d: campaign_runs.build_run_mission(_spec(PAPER, 5, 10, d, 3)) for d in campaign_runs.DETECTION_SETTINGS}
    first = missions["unlimited"]
    for mission in missions.values():
        assert mission.vehicles == first.vehicles
        assert mission.obstacles == first.obstacles
        assert mission.duration_s == first.duration_s
    ranges = {d: (m.controller.detection_range_quad_m, m.controller.detection_range_obstacle_m)
              for d, m in missions.items()}
    assert ranges["unlimited"] == (math.inf, math.inf)
    assert ranges["bounds"] == pytest.approx((3.8945, 2.6264), abs=1e-4)  # the paper's 3.9 and 2.63 m
    assert ranges["2.0/2.0"] == (2.0, 2.0)
    assert ranges["1.0/1.5"] == (1.0, 1.5)
    ctrl = first.controller
    assert (ctrl.alpha1, ctrl.alpha2, ctrl.safety_distance_quad_m, ctrl.safety_distance_obstacle_m, ctrl.v_max_m_s,
            ctrl.a_max_m_s2) == (36.0, 22.0, 0.4, 0.2, 1.5, 2.0)
    assert first.n_vehicles == 5 and len(first.obstacles) == 10


def test_time_limit_is_the_slowest_reference_plus_the_extra_time_and_can_be_capped():
    mission = campaign_runs.build_run_mission(_spec(PAPER, 3, 0, "bounds", 0))
    end = max(ref.end_time_s for ref in build_references(mission))
    assert mission.duration_s == pytest.approx(end + 5.0)
    capped = campaign_runs.build_run_mission(_spec(dataclasses.replace(PAPER, max_time_s=4.0), 3, 0, "bounds", 0))
    assert capped.duration_s == 4.0


def test_overrides_reach_the_controller_and_keep_the_scene():
    plain = campaign_runs.build_run_mission(_spec(PAPER, 3, 5, "bounds", 2))
    changed = campaign_runs.build_run_mission(_spec(PAPER, 3, 5, "bounds", 2, deadlock="right_hand", v_max_m_s=1.0))
    assert changed.controller.deadlock == "right_hand"
    assert changed.vehicles == plain.vehicles and changed.obstacles == plain.obstacles
    assert changed.controller.detection_range_quad_m < plain.controller.detection_range_quad_m  # bounds follow v_max
    with pytest.raises(ConfigError, match="detection setting owns"):
        campaign_runs.build_run_mission(_spec(PAPER, 3, 0, "bounds", 0, detection_range_quad_m=3.0))
    with pytest.raises(ConfigError, match="unknown controller override"):
        campaign_runs.build_run_mission(_spec(PAPER, 3, 0, "bounds", 0, no_such_field=1))


def test_override_parsing_and_names():
    overrides = campaign_runs.parse_overrides(["deadlock=right_hand", "alpha1=30", "weights.thrust=0.2", "ecbf=false"])
    assert overrides == {"deadlock": "right_hand", "alpha1": 30, "weights": {"thrust": 0.2}, "ecbf": False}
    assert campaign_runs.override_tag({"deadlock": "right_hand"}) == "deadlock=right_hand"
    assert campaign_runs.override_tag(overrides) == "alpha1=30,deadlock=right_hand,ecbf=false,weights.thrust=0.2"
    assert cmp.default_campaign_dir("paper", {"deadlock": "right_hand"}) == Path("runs/campaign-paper-deadlock="
                                                                                 "right_hand")
    assert cmp.default_campaign_dir("smoke") == Path("runs/campaign-smoke")
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        campaign_runs.parse_overrides(["deadlock"])
    with pytest.raises(ConfigError, match="unknown detection setting"):
        campaign_runs.CampaignGrid(name="x", vehicle_counts=(3,), obstacle_counts=(0,), detections=("near",),
                                   seeds=(0,))


def test_the_paper_grid_has_480_runs_with_unique_keys():
    specs = PAPER.runs()
    assert len(specs) == 480
    assert len({s.key for s in specs}) == 480
    assert {(s.n_vehicles, s.n_obstacles) for s in specs} == {(n, o) for n in (3, 5, 10) for o in (0, 5, 10, 20)}


# --------------------------------------------------------------------------------------------------------------------
# runs.jsonl


def test_read_rows_tolerates_a_truncated_line_and_keeps_one_row_per_key(tmp_path):
    path = tmp_path / "runs.jsonl"
    rows = [{"key": "a", "status": "error"}, {"key": "b", "status": "ok", "x": 1}, {"key": "a", "status": "ok"},
            {"key": "a", "status": "error"}]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"key": "c", "sta', encoding="utf-8")
    assert campaign_runs.read_rows(path) == [{"key": "a", "status": "ok"}, {"key": "b", "status": "ok", "x": 1}]
    assert path.read_text(encoding="utf-8").endswith('"sta')  # untouched without repair
    campaign_runs.read_rows(path, repair=True)
    lines = path.read_text(encoding="utf-8").splitlines()
    assert [json.loads(line)["key"] for line in lines] == ["a", "b"]
    assert campaign_runs.read_rows(tmp_path / "missing.jsonl") == []


# --------------------------------------------------------------------------------------------------------------------
# Summary and claims (synthetic rows)


def _row(n, n_o, detection, seed, violations, *, goals=None, times=None, status="ok", infeasible=5):
    goals = n if goals is None else goals
    if status != "ok":
        return {"key": campaign_runs.run_key(n, n_o, detection, seed), "n_vehicles": n, "n_obstacles": n_o,
                "detection": detection, "seed": seed, "status": status, "error": "RuntimeError: boom", "wall_s": 1.0}
    return {"key": campaign_runs.run_key(n, n_o, detection, seed), "n_vehicles": n, "n_obstacles": n_o,
            "detection": detection, "seed": seed, "status": "ok", "violations": violations,
            "violations_quad": violations, "violations_obstacle": 0, "collisions": 0, "goals_reached": goals,
            "time_to_goal_s": times if times is not None else [10.0] * goals + [None] * (n - goals),
            "infeasible_steps": infeasible, "control_steps": 100, "solve_ms": {"median": 1.0, "p95": 2.0, "max": 3.0},
            "sim_s": 20.0, "wall_s": 30.0, "stop_reason": "goals reached", "detection_range_quad_m": None,
            "detection_range_obstacle_m": None}


def test_summarise_totals_per_setup_and_detection():
    rows = [_row(3, 0, "bounds", 0, 1, goals=2, times=[4.0, None, 8.0]), _row(3, 0, "bounds", 1, 2, times=[1.0] * 3),
            _row(3, 0, "unlimited", 0, 0), _row(3, 0, "unlimited", 1, 0, status="error")]
    groups = campaign_report.summarise(rows)
    assert [(g["detection"], g["runs"], g["errors"]) for g in groups] == [("unlimited", 1, 1), ("bounds", 2, 0)]
    bounds = groups[1]
    assert bounds["violations"] == 3 and bounds["runs_with_violations"] == 2
    assert bounds["goal_reach_pct"] == pytest.approx(100 * 5 / 6)
    assert bounds["median_time_to_goal_s"] == pytest.approx(1.0)  # of [4, 8, 1, 1, 1]
    assert bounds["infeasible_steps"] == 10 and bounds["infeasible_pct"] == pytest.approx(5.0)
    assert (bounds["solve_ms_median"], bounds["solve_ms_p95"], bounds["solve_ms_max"]) == (1.0, 2.0, 3.0)


def test_claims_follow_the_paper_statements():
    good = [_row(n, n_o, d, 0, v) for (n, n_o, d, v) in [
        (3, 5, "bounds", 0), (5, 5, "bounds", 0), (10, 10, "bounds", 3), (10, 20, "bounds", 4),
        (3, 5, "unlimited", 0), (5, 5, "unlimited", 0), (10, 10, "unlimited", 2), (10, 20, "unlimited", 4),
        (3, 5, "1.0/1.5", 5), (5, 5, "1.0/1.5", 9), (10, 10, "1.0/1.5", 20), (10, 20, "1.0/1.5", 30)]]
    verdicts = [c["verdict"] for c in campaign_report.check_claims(campaign_report.summarise(good))]
    assert verdicts == ["holds"] * 4
    bad = [dict(r, violations=r["violations"] + (10 if r["detection"] == "bounds" else 0)) for r in good]
    verdicts = [c["verdict"] for c in campaign_report.check_claims(campaign_report.summarise(bad))]
    assert verdicts == ["does not hold"] * 4
    verdicts = [c["verdict"] for c in campaign_report.check_claims(campaign_report.summarise(good[:1]))]
    assert verdicts == ["holds", "not covered", "not covered", "not covered"]


# --------------------------------------------------------------------------------------------------------------------
# Campaigns end to end


@pytest.fixture(scope="module")
def smoke_dir(tmp_path_factory) -> Path:
    """The smoke grid run through the command line with 2 local workers."""
    out = tmp_path_factory.mktemp("smoke") / "campaign"
    assert main(["campaign", "--grid", "smoke", "--workers", "2", "--out", str(out), "--no-progress"]) == 0
    return out


def test_smoke_campaign_with_two_local_workers(smoke_dir):
    rows = campaign_runs.read_rows(smoke_dir / "runs.jsonl")
    assert sorted(r["key"] for r in rows) == sorted(s.key for s in SMOKE.runs())
    assert len((smoke_dir / "runs.jsonl").read_text().splitlines()) == 4
    for row in rows:
        assert row["status"] == "ok", row
        assert row["grid"] == "smoke" and row["overrides"] == {}
        assert row["worker"]["omp_num_threads"] == "1"
        assert row["sim_s"] <= row["time_limit_s"] + 0.01 + 1e-9  # whole control periods
        assert len(row["time_to_goal_s"]) == row["n_vehicles"] == 3
        for key in ("violations", "collisions", "goals_reached", "infeasible_steps", "solve_ms", "wall_s",
                    "stop_reason"):
            assert key in row
    by_seed = {}
    for row in rows:  # the same scene for both detection settings: the same time limit
        by_seed.setdefault(row["n_obstacles"], set()).add(round(row["time_limit_s"], 9))
    assert all(len(limits) == 1 for limits in by_seed.values())
    summary = (smoke_dir / "summary.csv").read_text().splitlines()
    assert len(summary) == 1 + 4 and summary[0].startswith("n_vehicles,n_obstacles,detection,")
    assert (smoke_dir / "violations.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (smoke_dir / "report.md").read_text()
    assert "## The paper's claims" in report and "+ 3 s" in report
    assert "### N = 3, N_o = 5" in (smoke_dir / "summary.md").read_text()


def test_setup_and_detection_options_run_only_that_cell_of_the_grid(tmp_path, capsys):
    out = tmp_path / "cell"
    assert main(["campaign", "--grid", "smoke", "--obstacles", "5", "--detection", "bounds", "--out", str(out),
                 "--no-progress"]) == 0
    rows = campaign_runs.read_rows(out / "runs.jsonl")
    assert [r["key"] for r in rows] == [s.key for s in SMOKE.runs() if s.detection == "bounds" and s.n_obstacles == 5]
    assert main(["campaign", "--grid", "smoke", "--detection", "2.0/2.0", "--out", str(tmp_path / "x")]) == 2
    assert "--detection 2.0/2.0 is not in the smoke grid" in capsys.readouterr().err
    assert main(["campaign", "--grid", "smoke", "--vehicles", "5", "--out", str(tmp_path / "y")]) == 2
    assert "--vehicles 5 is not in the smoke grid (3)" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_report_is_regenerated_from_runs_jsonl(smoke_dir, tmp_path):
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("runs.jsonl", "campaign.json"):
        shutil.copy(smoke_dir / name, copy / name)
    assert main(["campaign", "--report-only", "--out", str(copy)]) == 0
    for name in ("summary.csv", "summary.md", "report.md"):
        assert (copy / name).read_text() == (smoke_dir / name).read_text()
    assert (copy / "violations.png").stat().st_size > 0
    assert main(["campaign", "--report-only", "--out", str(tmp_path / "empty")]) == 2


def test_resume_after_an_interruption_runs_only_the_missing_runs(tmp_path):
    out = tmp_path / "short"
    first = cmp.run_campaign(SHORT, out, workers=1, progress=False)
    assert first["ran"] == 4 and first["ok"] == 4
    first_lines = (out / "runs.jsonl").read_text().splitlines()
    kept = first_lines[:2]
    (out / "runs.jsonl").write_text("\n".join(kept) + "\n" + first_lines[2][:40])  # killed writing the third row
    with pytest.raises(campaign_runs.CampaignError, match="--resume"):
        cmp.run_campaign(SHORT, out, workers=1, progress=False)
    with pytest.raises(campaign_runs.CampaignError, match="overrides"):
        cmp.run_campaign(SHORT, out, workers=1, progress=False, resume=True, overrides={"deadlock": "right_hand"})
    second = cmp.run_campaign(SHORT, out, workers=2, progress=False, resume=True)
    assert (second["ran"], second["skipped"]) == (2, 2)
    lines = (out / "runs.jsonl").read_text().splitlines()
    keys = [json.loads(line)["key"] for line in lines]
    assert sorted(keys) == sorted(s.key for s in SHORT.runs())  # no duplicate, none lost
    assert lines[:2] == kept  # the finished rows are kept as they were
    original = {json.loads(line)["key"]: json.loads(line) for line in first_lines}
    for row in map(json.loads, lines[2:]):  # the rerun runs reproduce the interrupted campaign's results
        for key in ("violations", "collisions", "min_margin_m", "goals_reached", "time_to_goal_s",
                    "infeasible_steps", "sim_s", "status_counts"):
            assert row[key] == original[row["key"]][key], key
    again = cmp.run_campaign(SHORT, out, workers=1, progress=False, resume=True)
    assert (again["ran"], again["skipped"], again["ok"]) == (0, 4, 4)


def test_executor_settings_are_checked_before_anything_is_written(tmp_path):
    with pytest.raises(campaign_runs.CampaignError, match="needs --executor dask"):
        cmp.run_campaign(SHORT, tmp_path / "a", scheduler="tcp://127.0.0.1:1", progress=False)
    with pytest.raises(campaign_runs.CampaignError, match="workers"):
        cmp.run_campaign(SHORT, tmp_path / "b", workers=0, progress=False)
    with pytest.raises(campaign_runs.CampaignError, match="unknown executor"):
        list(executors.execute_runs(SHORT.runs(), executor="slurm"))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_failing_run_is_an_error_row_and_is_retried_on_resume(tmp_path):
    out = tmp_path / "cramped"
    report = cmp.run_campaign(CRAMPED, out, workers=1, progress=False)
    rows = {r["key"]: r for r in campaign_runs.read_rows(out / "runs.jsonl")}
    assert rows["N1-No0-unlimited-s0"]["status"] == "ok"
    error = rows["N3-No0-unlimited-s0"]
    assert error["status"] == "error" and error["error"].startswith("SceneError: could not place start")
    assert "in build_run_mission" in error["traceback"]
    assert (report["ok"], report["errors"]) == (1, 1)
    assert "## Errors" in (out / "report.md").read_text()
    again = cmp.run_campaign(CRAMPED, out, workers=1, progress=False, resume=True)
    assert (again["ran"], again["skipped"]) == (1, 1)
    assert len((out / "runs.jsonl").read_text().splitlines()) == 2


def test_dask_executor_on_a_local_cluster_records_overrides(tmp_path):
    distributed = pytest.importorskip("distributed")
    grid = dataclasses.replace(SHORT, obstacle_counts=(0,))
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        report = cmp.run_campaign(grid, tmp_path / "dask", executor="dask", scheduler=cluster.scheduler_address,
                                  overrides={"deadlock": "right_hand"}, progress=False)
    rows = campaign_runs.read_rows(tmp_path / "dask" / "runs.jsonl")
    assert (report["ok"], report["errors"]) == (2, 0)
    assert sorted(r["key"] for r in rows) == ["N3-No0-bounds-s0", "N3-No0-unlimited-s0"]
    assert all(r["overrides"] == {"deadlock": "right_hand"} and r["status"] == "ok" for r in rows)
    assert all(r["worker"]["omp_num_threads"] == "1" for r in rows)
    assert "deadlock=right_hand" in (tmp_path / "dask" / "report.md").read_text()


def test_throughput_benchmark_counts_vehicle_seconds():
    report = cmp.benchmark_campaign(workers=2, seconds=0.3, n_obstacles=0)
    assert [p["workers"] for p in report["passes"]] == [1, 2]
    for p in report["passes"]:
        assert p["errors"] == 0
        assert p["vehicle_s"] == pytest.approx(2 * 10 * 0.3)
        assert p["vehicle_s_per_wall_s_per_core"] == pytest.approx(p["vehicle_s"] / p["wall_s"] / p["workers"])
    assert "per core" in cmp.format_benchmark(report)


# --------------------------------------------------------------------------------------------------------------------
# Two campaigns side by side (flightstack campaign-compare)


def _campaign_folder(path, rows, overrides):
    path.mkdir()
    with (path / "runs.jsonl").open("w") as stream:
        for row in rows:
            stream.write(json.dumps({**row, "overrides": overrides}) + "\n")
    return path


def test_comparison_matches_runs_by_key_and_checks_the_feature(tmp_path):
    setups = [(3, 0), (5, 5), (10, 20)]
    base = [_row(n, n_o, d, s, v, goals=n - 1, infeasible=400) for n, n_o in setups for s in (0, 1)
            for d, v in (("bounds", 2 if n == 10 else 1), ("unlimited", 1))]
    good = [_row(n, n_o, d, s, 1 if n == 10 and s == 0 and d == "bounds" else 0, infeasible=30)
            for n, n_o in setups for s in (0, 1) for d in ("bounds", "unlimited")]
    good.append(_row(3, 0, "bounds", 7, 9))  # only in the feature campaign: not compared
    good[0]["detour_steps"] = 12  # rows of campaigns from before the deadlock rule have no such field
    a = _campaign_folder(tmp_path / "paper", base, {})
    b = _campaign_folder(tmp_path / "feature", good, {"relative_velocity": "exact"})
    report = compare_campaigns(a, b, tmp_path / "cmp.md")
    assert report["matched_runs"] == len(base) and report["unmatched_runs"] == 1
    assert [c["verdict"] for c in report["checks"]] == ["holds"] * 4
    text = (tmp_path / "cmp.md").read_text()
    assert "profile default (no overrides) vs relative_velocity=exact" in text
    assert "| 10 | 20 | bounds | 2 | 4 -> 1 |" in text
    assert "baseline 0 in 0 run(s); feature 12 in 1 run(s)" in text
    assert json.loads((tmp_path / "cmp.json").read_text())["matched_runs"] == len(base)

    # A setup where the feature is not better, unreached goals and too many infeasible steps all fail.
    bad = [_row(n, n_o, d, s, 1, goals=n - 2, infeasible=100) for n, n_o in setups for s in (0, 1)
           for d in ("bounds", "unlimited")]
    c = _campaign_folder(tmp_path / "bad", bad, {"deadlock": "right_hand"})
    verdicts = {ch["claim"]: ch["verdict"] for ch in compare_campaigns(a, c)["checks"]}
    assert set(verdicts.values()) == {"does not hold"}, verdicts
    assert (c / "comparison.md").exists()


def test_comparison_needs_common_runs(tmp_path):
    a = _campaign_folder(tmp_path / "a", [_row(3, 0, "bounds", 0, 0)], {})
    b = _campaign_folder(tmp_path / "b", [_row(3, 0, "bounds", 1, 0)], {})
    with pytest.raises(campaign_runs.CampaignError, match="share no finished run"):
        compare_campaigns(a, b)


# --------------------------------------------------------------------------------------------------------------------
# Through the HIL path

#: One scene of two vehicles and an obstacle in a 4 m box, for the runs through ``fly --lockstep``.
HIL = campaign_runs.CampaignGrid(
    name="hil", vehicle_counts=(2,), obstacle_counts=(1,), detections=("bounds",), seeds=(0,),
    scene=scenes.SceneSpec(box_min_m=(-2.0, -2.0, 1.0), box_max_m=(2.0, 2.0, 1.5), obstacle_radius_range_m=(0.1, 0.2)),
    extra_time_s=2.0)


def test_a_campaign_run_flies_through_the_hil_path_and_compares_with_the_simulator(tmp_path):
    sim_dir, fly_dir = tmp_path / "sim", tmp_path / "fly"
    cmp.run_campaign(HIL, sim_dir, progress=False)
    report = cmp.run_campaign(HIL, fly_dir, progress=False, through="fly", keep_runs=True)
    assert report["ok"] == 1, report
    [simulated] = campaign_runs.read_rows(sim_dir / "runs.jsonl")
    [flown] = campaign_runs.read_rows(fly_dir / "runs.jsonl")
    assert (simulated["through"], flown["through"]) == ("sim", "fly") and flown["key"] == simulated["key"]
    for key in ("detection_range_quad_m", "detection_range_obstacle_m"):  # the same scene and controller
        assert flown[key] == simulated[key]
    assert flown["violations"] == flown["collisions"] == 0 and flown["min_margin_m"] > 0.0
    assert flown["legs_completed"] == {"v0": 1, "v1": 1} and flown["goals_reached"] == 2
    assert flown["processes"] == {"v0": 0, "v1": 0, "emulator": 0}
    assert flown["control_steps"] > 0 and flown["solve_ms"]["median"] > 0.0
    run = fly_dir / "runs" / flown["key"]
    written = campaign_runs.build_run_mission(HIL.runs(through="fly")[0])
    assert load_mission(run / "mission.yaml").vehicles[0].start_m == written.vehicles[0].start_m
    assert (run / "fly" / "emulator" / "ground_truth.csv").exists()
    assert "through `flightstack fly --lockstep`" in (fly_dir / "report.md").read_text()

    comparison = compare_campaigns(sim_dir, fly_dir, tmp_path / "paths.md")
    assert comparison["matched_runs"] == 1 and comparison["checks"] == [] and comparison["bench"] is None
    text = (tmp_path / "paths.md").read_text()
    assert "vs profile default (no overrides), through fly" in text and "no feature checks" in text
    assert "| 2 | 1 | bounds | 1 | 0 -> 0 |" in text

    with pytest.raises(campaign_runs.CampaignError, match="through"):  # one folder, one path
        cmp.run_campaign(HIL, fly_dir, progress=False, resume=True)
    with pytest.raises(campaign_runs.CampaignError, match="one run at a time"):  # flights would share UDP ports
        cmp.run_campaign(HIL, tmp_path / "parallel", workers=2, progress=False, through="fly")
    assert not (tmp_path / "parallel").exists()
    assert cmp.default_campaign_dir("smoke", through="fly") == Path("runs") / "campaign-smoke-fly"
